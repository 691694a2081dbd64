//! Per-forward graph state shared by every layer: the graph under construction, the device,
//! the storage dtype, where to record inner activations for parity checks, and the channel
//! chunk policy of the layers whose activations may outgrow one binding ([`super::chunk`]).

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use crate::tensor::{DType, Tensor, TensorDesc};

use super::Chunking;

pub(crate) struct Ctx<'a> {
    pub g: &'a mut Graph,
    /// For constants a layer makes on the fly (none of the IDM's layers do).
    pub gpu: Option<&'a Gpu>,
    pub dtype: DType,
    /// Inner activations by module path (parity fixtures), when asked for.
    pub taps: Option<&'a mut Vec<(String, ValueId)>>,
    /// Channel chunking of [`super::Act`] activations (the chunked forwards need one).
    pub chunk: Option<Chunking<'a>>,
}

impl<'a> Ctx<'a> {
    pub fn new(g: &'a mut Graph, gpu: Option<&'a Gpu>, dtype: DType) -> Self {
        Ctx {
            g,
            gpu,
            dtype,
            taps: None,
            chunk: None,
        }
    }

    /// A context for chunked layers: activations split on channels under `chunk`.
    pub fn chunked(g: &'a mut Graph, gpu: &'a Gpu, dtype: DType, chunk: Chunking<'a>) -> Self {
        Ctx {
            chunk: Some(chunk),
            ..Ctx::new(g, Some(gpu), dtype)
        }
    }

    pub fn tap(&mut self, name: &str, v: ValueId) {
        if let Some(t) = self.taps.as_mut() {
            t.push((name.to_string(), v));
        }
    }

    pub fn shape(&self, v: ValueId) -> Vec<usize> {
        self.g.desc(v).shape.clone()
    }

    pub fn constant(&mut self, name: &str, t: &Tensor) -> ValueId {
        self.g.constant(name, t.clone())
    }

    pub fn add(&mut self, name: &str, a: ValueId, b: ValueId) -> Result<ValueId> {
        self.g.op(name, Binary(BinaryKind::Add), &[a, b])
    }

    pub fn silu(&mut self, name: &str, x: ValueId) -> Result<ValueId> {
        self.g.op(name, Unary(UnaryKind::Silu), &[x])
    }

    /// Per-frame view [B*F, C, H, W] of a clip [B, F, C, H, W].
    pub fn frames_view(&mut self, x: ValueId) -> Result<ValueId> {
        let s = self.shape(x);
        self.g.reshape(x, [s[0] * s[1], s[2], s[3], s[4]])
    }

    /// The clip [B, F, C, H, W] of a per-frame view with `b` clips.
    pub fn clip_view(&mut self, x: ValueId, b: usize) -> Result<ValueId> {
        let s = self.shape(x);
        self.g.reshape(x, [b, s[0] / b, s[1], s[2], s[3]])
    }

    /// `v` [B, ...] repeated over the frames of a clip: [B, F, ...]. A broadcast add of zeros
    /// is exact and needs no dedicated repeat kernel.
    pub fn repeat_frames(&mut self, name: &str, v: ValueId, frames: usize) -> Result<ValueId> {
        let s = self.shape(v);
        let mut one = vec![s[0], 1];
        one.extend(&s[1..]);
        let v1 = self.g.reshape(v, one.clone())?;
        let mut zshape = vec![1, frames];
        zshape.extend(std::iter::repeat_n(1, s.len() - 1));
        let gpu = self
            .gpu
            .ok_or_else(|| Error::Graph(format!("{name}: a constant needs the device")))?;
        let zeros = Tensor::zeros(gpu, TensorDesc::new(zshape, self.dtype))?;
        let z = self.g.constant(&format!("{name}.zeros"), zeros);
        self.add(name, v1, z)
    }
}
