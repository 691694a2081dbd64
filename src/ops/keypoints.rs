//! Keypoints from feature maps ([`SpatialSoftArgmax`]): the softmax-weighted mean position of
//! each map, so a network reads positions finer than its feature grid (Levine et al.'s spatial
//! soft-argmax; `spatial_soft_argmax` in `python/ardup_ref/idm.py`).

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "keypoints";
/// Threads per map (the kernel's tree reduction needs a power of two, at most 256).
const WG: u32 = 64;

uniform_struct! {
    struct Params {
        rows: u32,
        h: u32,
        w: u32,
        _pad0: u32,
    }
}

/// x, y.
const SOFT_ARGMAX: Kernel<Params> = Kernel::new(SHADER, "soft_argmax", &[ReadOnly, ReadWrite]);

pub const KERNELS: &[KernelContract] = &[SOFT_ARGMAX.contract()];

/// x [B, K, H, W] -> [B, 2K]: for each map, softmax over its H*W positions, then the expected
/// pixel centre `(x, y)`, each in [-1, 1] (x along W: column j sits at (2j + 1) / W - 1),
/// interleaved `[x_0, y_0, x_1, y_1, ...]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SpatialSoftArgmax;

impl SpatialSoftArgmax {
    /// (maps, H, W) of a valid input shape.
    fn dims(x: &[usize]) -> (usize, usize, usize) {
        (x[0] * x[1], x[2], x[3])
    }
}

impl Op for SpatialSoftArgmax {
    fn name(&self) -> &'static str {
        "spatial_soft_argmax"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let x = &inputs[0];
        if !matches!(dtype, DType::F32 | DType::F16) {
            return Err(Error::shape(
                self.name(),
                format!("x: expected f32 or f16 storage, found {x}"),
            ));
        }
        if x.rank() != 4 || x.shape.contains(&0) {
            return Err(Error::shape(
                self.name(),
                format!("x: expected non-empty maps [B, K, H, W], found {x}"),
            ));
        }
        if u32::try_from(x.numel()).is_err() {
            return Err(Error::shape(
                self.name(),
                format!("x: {} elements exceed the kernel's u32 indices", x.numel()),
            ));
        }
        Ok(vec![TensorDesc::new([x.shape[0], 2 * x.shape[1]], dtype)])
    }

    fn plan(
        &self,
        gpu: &Gpu,
        inputs: &[TensorDesc],
        _outputs: &[TensorDesc],
    ) -> Result<KernelPlan> {
        let x = &inputs[0];
        let (rows, h, w) = Self::dims(&x.shape);
        let params = Params {
            rows: rows as u32,
            h: h as u32,
            w: w as u32,
            _pad0: 0,
        };
        let wg = WG.min(gpu.limits.max_compute_invocations_per_workgroup.max(1));
        // The largest power of two the device allows, for the tree reduction.
        let wg = 1u32 << (31 - wg.leading_zeros());
        Ok(KernelPlan::single(
            SOFT_ARGMAX
                .dispatch(x.dtype, &params)
                .constant("WG", wg as f64)
                .workgroups(grid(gpu, rows as u64))
                .bind(Bind::input(0))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let (rows, h, w) = Self::dims(&x.shape);
        let mut out = Vec::with_capacity(2 * rows);
        for map in x.data.chunks_exact(h * w) {
            let top = map.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let (mut s, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
            for (i, &v) in map.iter().enumerate() {
                let e = (v - top).exp();
                s += e;
                sx += e * ((2 * (i % w) + 1) as f32 / w as f32 - 1.0);
                sy += e * ((2 * (i / w) + 1) as f32 / h as f32 - 1.0);
            }
            out.push(sx / s);
            out.push(sy / s);
        }
        Ok(vec![HostTensor::new([x.shape[0], 2 * x.shape[1]], out)?])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: 8.0 * inputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}
