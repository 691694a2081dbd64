//! Graph building for the image conv nets (KL-VAE, TAESD): activations held as channel chunks so
//! that no tensor outgrows one storage binding, and weights sliced, packed and uploaded to match.
//!
//! Why channel chunks: a 512x512 SD-VAE decode has 256-channel activations at full resolution
//! (256 MiB in f32, exactly the 128 MiB limit in f16), and the batch split Conv2d does on its own
//! cannot help a single image. Splitting on channels keeps the network exact: a conv sums over
//! input chunks (the `residual` epilogue accumulates, the virtual concat takes two at a time),
//! group norm stays per group as long as chunk boundaries fall on group boundaries, and
//! upsampling and activations are per channel. Row tiling would need halos and would break the
//! group norm statistics.

use std::collections::{BTreeMap, HashMap};
use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::ops::attention::{Attention, QkvOrder, MAX_HEAD_DIM};
use crate::ops::conv::{pack_conv_weight, Conv2d, Padding, WeightLayout};
use crate::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use crate::ops::matmul::Matmul;
use crate::ops::norm::GroupNorm;
use crate::ops::tensor::{Concat, Permute, Slice, Upsample2x};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

/// Host weights by (canonical) key, f32.
pub type Tensors = BTreeMap<String, HostTensor>;

/// Uploaded weight slices, reused by every graph built from one model.
pub(crate) type UploadCache = Mutex<HashMap<String, Tensor>>;

/// An [N, C, H, W] activation as channel chunks, in channel order.
#[derive(Debug, Clone)]
pub struct Act {
    pub parts: Vec<ValueId>,
    pub chans: Vec<usize>,
    pub n: usize,
    pub h: usize,
    pub w: usize,
}

impl Act {
    pub fn channels(&self) -> usize {
        self.chans.iter().sum()
    }

    /// The single tensor, or an error for a chunked activation (attention, graph outputs).
    pub fn single(&self, what: &str) -> Result<ValueId> {
        match self.parts.as_slice() {
            [one] => Ok(*one),
            _ => Err(Error::Invalid(format!(
                "{what}: the [{}, {}, {}, {}] activation is split into {} channel chunks to fit \
                 the binding limit; use a smaller image or batch",
                self.n,
                self.channels(),
                self.h,
                self.w,
                self.parts.len()
            ))),
        }
    }

    /// Channel ranges of the chunks.
    fn ranges(&self) -> Vec<(usize, usize)> {
        let mut start = 0;
        self.chans
            .iter()
            .map(|&c| {
                start += c;
                (start - c, start)
            })
            .collect()
    }
}

/// How a layer's weights become graph values.
#[derive(Clone, Copy)]
pub enum WeightMode<'a> {
    /// Uploaded once (cached by slice) and bound as constants.
    Upload(&'a UploadCache),
    /// Graph inputs with the right shapes and no data: for checking that a large configuration
    /// plans within the device limits without materialising its weights.
    Dry,
}

/// A graph under construction with the chunking rule and the weights of one model.
pub struct Net<'a> {
    pub g: Graph,
    gpu: &'a Gpu,
    pub dtype: DType,
    /// Largest bytes one activation tensor may take.
    limit: u64,
    /// Chunk counts must divide this (the group-norm group count), so chunks hold whole groups.
    split_divisor: usize,
    weights: &'a Tensors,
    mode: WeightMode<'a>,
}

/// A conv layer's host weights: PyTorch [Cout, Cin, k, k] and optional bias [Cout].
pub struct ConvW {
    pub key: String,
    pub w: HostTensor,
    pub b: Option<HostTensor>,
}

impl ConvW {
    fn cout(&self) -> usize {
        self.w.shape[0]
    }

    fn k(&self) -> usize {
        self.w.shape[2]
    }
}

/// Conv settings beyond the weights.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub stride: usize,
    pub padding: Padding,
    pub act: UnaryKind,
}

impl ConvSpec {
    /// 3x3 (padding 1) or 1x1 (padding 0), stride 1, no activation.
    pub fn same(k: usize) -> Self {
        ConvSpec {
            stride: 1,
            padding: Padding::Pad(k / 2),
            act: UnaryKind::Identity,
        }
    }

    pub fn act(mut self, act: UnaryKind) -> Self {
        self.act = act;
        self
    }
}

impl<'a> Net<'a> {
    /// `max_binding_bytes` lowers the adapter's limit (tests of the chunked path).
    pub fn new(
        gpu: &'a Gpu,
        dtype: DType,
        weights: &'a Tensors,
        mode: WeightMode<'a>,
        split_divisor: usize,
        max_binding_bytes: Option<u64>,
    ) -> Self {
        let device = gpu
            .limits
            .max_storage_buffer_binding_size
            .min(gpu.limits.max_buffer_size);
        Net {
            g: Graph::new(),
            gpu,
            dtype,
            limit: max_binding_bytes.map_or(device, |m| m.min(device)),
            split_divisor: split_divisor.max(1),
            weights,
            mode,
        }
    }

    pub fn input(&mut self, name: &str, n: usize, c: usize, h: usize, w: usize) -> Result<Act> {
        let desc = TensorDesc::new([n, c, h, w], self.dtype);
        if desc.buffer_bytes() > self.limit {
            return Err(Error::BindingLimit {
                tensor: format!("input `{name}` {desc}"),
                bytes: desc.buffer_bytes(),
                limit_name: "max_storage_buffer_binding_size",
                limit: self.limit,
            });
        }
        let v = self.g.input(name, desc);
        Ok(Act {
            parts: vec![v],
            chans: vec![c],
            n,
            h,
            w,
        })
    }

    /// Host tensor `key`, or an error naming it.
    pub fn host(&self, key: &str) -> Result<&'a HostTensor> {
        self.weights
            .get(key)
            .ok_or_else(|| Error::Invalid(format!("weight `{key}` missing")))
    }

    /// `prefix.weight` and `prefix.bias` (if `bias`), as stored.
    pub fn conv_w(&self, prefix: &str, bias: bool) -> Result<ConvW> {
        Ok(ConvW {
            key: prefix.to_string(),
            w: self.host(&format!("{prefix}.weight"))?.clone(),
            b: if bias {
                Some(self.host(&format!("{prefix}.bias"))?.clone())
            } else {
                None
            },
        })
    }

    /// Channel chunk sizes for an [n, c, h, w] tensor: the fewest chunks that divide both `c` and
    /// the split divisor and fit the limit.
    fn chunking(&self, what: &str, n: usize, c: usize, h: usize, w: usize) -> Result<Vec<usize>> {
        self.chunking_multiple(what, n, c, h, w, 1)
    }

    /// [`Net::chunking`] with a chunk count that is a multiple of `base` (a refinement of a
    /// `base`-chunk split).
    fn chunking_multiple(
        &self,
        what: &str,
        n: usize,
        c: usize,
        h: usize,
        w: usize,
        base: usize,
    ) -> Result<Vec<usize>> {
        let es = self.dtype.size() as u64;
        for k in (base..=self.split_divisor.min(c)).step_by(base.max(1)) {
            if !self.split_divisor.is_multiple_of(k) || !c.is_multiple_of(k) {
                continue;
            }
            let desc = TensorDesc::new([n, c / k, h, w], self.dtype);
            if desc.buffer_bytes() <= self.limit {
                return Ok(vec![c / k; k]);
            }
        }
        Err(Error::BindingLimit {
            tensor: format!("`{what}` [{n}, {c}, {h}, {w}] even split into channel chunks"),
            bytes: (n * c * h * w) as u64 * es,
            limit_name: "max_storage_buffer_binding_size",
            limit: self.limit,
        })
    }

    /// A weight as a graph value: uploaded (cached under `key`) or a dry input.
    fn weight_value(
        &mut self,
        key: &str,
        make: impl FnOnce() -> Result<HostTensor>,
    ) -> Result<ValueId> {
        let WeightMode::Upload(cache) = self.mode else {
            let desc = make()?.desc(self.dtype);
            return Ok(self.g.input(key, desc));
        };
        let hit = cache.lock().expect("upload cache").get(key).cloned();
        let t = match hit {
            Some(t) => t,
            None => {
                let host = make()?;
                let what = format!("weight `{key}`");
                self.gpu
                    .check_buffer_size(&what, host.desc(self.dtype).buffer_bytes())?;
                let t = Tensor::upload(self.gpu, &host, self.dtype)?;
                cache
                    .lock()
                    .expect("upload cache")
                    .insert(key.to_string(), t.clone());
                t
            }
        };
        Ok(self.g.constant(key, t))
    }

    /// Conv over a chunked activation: every output chunk sums its input chunks two at a time
    /// (virtual concat), chaining partial sums through the residual epilogue; `residual` (chunked
    /// like the output) is added by the first conv of each chain.
    pub fn conv(
        &mut self,
        name: &str,
        x: &Act,
        cw: &ConvW,
        spec: ConvSpec,
        residual: Option<&Act>,
    ) -> Result<Act> {
        let cin = x.channels();
        if cw.w.shape.len() != 4 || cw.w.shape[1] != cin {
            return Err(Error::shape(
                name,
                format!(
                    "weight `{}.weight` expected [Cout, {cin}, k, k], found {:?}",
                    cw.key, cw.w.shape
                ),
            ));
        }
        let (k, cout) = (cw.k(), cw.cout());
        let (pt, pb) = match spec.padding {
            Padding::Pad(p) => (p, p),
            Padding::DownAsym => (0, 1),
        };
        let ho = (x.h + pt + pb).saturating_sub(k) / spec.stride + 1;
        let wo = (x.w + pt + pb).saturating_sub(k) / spec.stride + 1;
        let chans = self.chunking(name, x.n, cout, ho, wo)?;
        if let Some(r) = residual {
            if r.chans != chans || (r.h, r.w, r.n) != (ho, wo, x.n) {
                return Err(Error::shape(
                    name,
                    format!(
                        "residual chunks {:?} at {}x{} expected {chans:?} at {ho}x{wo}",
                        r.chans, r.h, r.w
                    ),
                ));
            }
        }
        let in_ranges = x.ranges();
        let np = x.parts.len();
        let pairs: Vec<Vec<usize>> = (0..np)
            .step_by(2)
            .map(|i| (i..(i + 2).min(np)).collect())
            .collect();
        let single_op = pairs.len() == 1;
        let mut parts = Vec::with_capacity(chans.len());
        let mut o0 = 0;
        for (j, &oc) in chans.iter().enumerate() {
            let o1 = o0 + oc;
            let mut acc: Option<ValueId> = residual.map(|r| r.parts[j]);
            for (pi, pair) in pairs.iter().enumerate() {
                let (i0, i1) = (
                    in_ranges[pair[0]].0,
                    in_ranges[*pair.last().expect("pair")].1,
                );
                let first = pi == 0;
                let wkey = format!("{}.w[{o0}..{o1}][{i0}..{i1}]", cw.key);
                let wv = self.weight_value(&wkey, || {
                    pack_conv_weight(&slice_conv_weight(&cw.w, o0, o1, i0, i1))
                })?;
                let mut op = Conv2d::new(spec.stride, spec.padding);
                op.weight = WeightLayout::Packed { cout: oc };
                op.concat = pair.len() == 2;
                let mut ins = vec![x.parts[pair[0]]];
                if op.concat {
                    ins.push(x.parts[pair[1]]);
                }
                ins.push(wv);
                if let (true, Some(b)) = (first, &cw.b) {
                    let bkey = format!("{}.b[{o0}..{o1}]", cw.key);
                    let bv = self.weight_value(&bkey, || slice_rows(b, o0, o1))?;
                    op.bias = true;
                    ins.push(bv);
                }
                if let Some(a) = acc {
                    op.residual = true;
                    ins.push(a);
                }
                if single_op {
                    op.act = spec.act;
                }
                let node = if chans.len() == 1 && single_op {
                    name.to_string()
                } else {
                    format!("{name}[{j}.{pi}]")
                };
                acc = Some(self.g.op(&node, op, &ins)?);
            }
            let mut out = acc.expect("at least one input chunk");
            if !single_op && spec.act != UnaryKind::Identity {
                out = self
                    .g
                    .op(&format!("{name}[{j}].act"), Unary(spec.act), &[out])?;
            }
            parts.push(out);
            o0 = o1;
        }
        Ok(Act {
            parts,
            chans,
            n: x.n,
            h: ho,
            w: wo,
        })
    }

    /// GroupNorm (+ SiLU) with `prefix.weight`/`prefix.bias`, per chunk on whole groups.
    pub fn group_norm(
        &mut self,
        name: &str,
        x: &Act,
        prefix: &str,
        groups: usize,
        eps: f32,
        silu: bool,
    ) -> Result<Act> {
        let c = x.channels();
        if groups == 0 || !c.is_multiple_of(groups) {
            return Err(Error::shape(
                name,
                format!("{c} channels do not split into {groups} groups"),
            ));
        }
        let gsize = c / groups;
        let gamma = self.host(&format!("{prefix}.weight"))?;
        let beta = self.host(&format!("{prefix}.bias"))?;
        for (what, t) in [("weight", gamma), ("bias", beta)] {
            if t.shape != [c] {
                return Err(Error::shape(
                    name,
                    format!("`{prefix}.{what}` expected [{c}], found {:?}", t.shape),
                ));
            }
        }
        let mut parts = Vec::with_capacity(x.parts.len());
        for (j, (c0, c1)) in x.ranges().into_iter().enumerate() {
            if !(c1 - c0).is_multiple_of(gsize) {
                return Err(Error::Invalid(format!(
                    "{name}: channel chunk {c0}..{c1} cuts a group of {gsize}"
                )));
            }
            let gv = self.weight_value(&format!("{prefix}.weight[{c0}..{c1}]"), || {
                slice_rows(gamma, c0, c1)
            })?;
            let bv = self.weight_value(&format!("{prefix}.bias[{c0}..{c1}]"), || {
                slice_rows(beta, c0, c1)
            })?;
            let op = GroupNorm::new((c1 - c0) / gsize, eps).with_silu(silu);
            let node = chunk_name(name, j, x.parts.len());
            parts.push(self.g.op(&node, op, &[x.parts[j], gv, bv])?);
        }
        Ok(Act { parts, ..x.clone() })
    }

    /// Nearest x2. The output is 4x larger than the input its chunking was chosen for, so the
    /// chunks are first sliced finer where the output needs it.
    pub fn upsample(&mut self, name: &str, x: &Act) -> Result<Act> {
        let c = x.channels();
        let out = self.chunking_multiple(name, x.n, c, 2 * x.h, 2 * x.w, x.parts.len())?;
        let x = self.rechunk(&format!("{name}.split"), x, out[0])?;
        let parts = self.per_chunk(name, &x, |_| Upsample2x)?;
        Ok(Act {
            parts,
            h: 2 * x.h,
            w: 2 * x.w,
            ..x
        })
    }

    /// `x` with every chunk sliced into chunks of `size` channels (which divides them).
    fn rechunk(&mut self, name: &str, x: &Act, size: usize) -> Result<Act> {
        if x.chans.iter().all(|&c| c == size) {
            return Ok(x.clone());
        }
        let mut parts = Vec::new();
        for (j, (&p, &c)) in x.parts.iter().zip(&x.chans).enumerate() {
            for s0 in (0..c).step_by(size) {
                let op = Slice {
                    axis: 1,
                    start: s0,
                    end: s0 + size,
                };
                parts.push(self.g.op(&format!("{name}[{j}.{s0}]"), op, &[p])?);
            }
        }
        let chans = vec![size; parts.len()];
        Ok(Act {
            parts,
            chans,
            ..x.clone()
        })
    }

    pub fn unary(&mut self, name: &str, x: &Act, kind: UnaryKind) -> Result<Act> {
        let parts = self.per_chunk(name, x, |_| Unary(kind))?;
        Ok(Act { parts, ..x.clone() })
    }

    /// Elementwise `a op b` of two activations chunked alike.
    pub fn binary(&mut self, name: &str, a: &Act, b: &Act, kind: BinaryKind) -> Result<Act> {
        if a.chans != b.chans || (a.n, a.h, a.w) != (b.n, b.h, b.w) {
            return Err(Error::shape(
                name,
                format!("operands chunked {:?} and {:?}", a.chans, b.chans),
            ));
        }
        let mut parts = Vec::with_capacity(a.parts.len());
        for (j, (&pa, &pb)) in a.parts.iter().zip(&b.parts).enumerate() {
            let node = chunk_name(name, j, a.parts.len());
            parts.push(self.g.op(&node, Binary(kind), &[pa, pb])?);
        }
        Ok(Act { parts, ..a.clone() })
    }

    fn per_chunk<O: crate::ops::Op + 'static>(
        &mut self,
        name: &str,
        x: &Act,
        op: impl Fn(usize) -> O,
    ) -> Result<Vec<ValueId>> {
        let mut parts = Vec::with_capacity(x.parts.len());
        for (j, &p) in x.parts.iter().enumerate() {
            parts.push(
                self.g
                    .op(&chunk_name(name, j, x.parts.len()), op(j), &[p])?,
            );
        }
        Ok(parts)
    }

    /// Single-head self-attention over H*W (SD-VAE mid block); `norm` is the group-normed
    /// input and `to_out` adds the residual `x`. Up to [`MAX_HEAD_DIM`] channels a fused
    /// q|k|v 1x1 conv feeds the flash-attention op in its channel-first layout. Wider (512 in
    /// sd-vae-ft-mse) goes through [`Net::wide_attention`].
    pub fn spatial_attention(
        &mut self,
        name: &str,
        x: &Act,
        norm: &Act,
        prefix: &str,
        max_head_dim: usize,
    ) -> Result<Act> {
        let c = x.channels();
        let a = if c <= max_head_dim.min(MAX_HEAD_DIM) {
            let qkv_w = self.qkv_weight(prefix, c)?;
            let t = x.h * x.w;
            // Token-major qkv (a matmul reading the normed frames transposed) lets attention load
            // head rows as vectors: channel-first rows are loaded element by element, which for
            // the VAE's one head of 128 dims made that kernel the costliest first-run compile
            // on lavapipe (about 11 s of a 25 s cold plan).
            let a = if t.is_multiple_of(4) && c.is_multiple_of(4) && norm.parts.len() == 1 {
                let xn = self.g.reshape(norm.single(name)?, [x.n, c, t])?;
                let w = self.weight_value(&format!("{}.w_rows", qkv_w.key), || {
                    qkv_w.w.clone().reshape([3 * c, c])
                })?;
                let b = self.weight_value(&format!("{}.b", qkv_w.key), || {
                    qkv_w.b.clone().ok_or_else(|| {
                        Error::Invalid(format!(
                            "`{}`: attention projections need biases",
                            qkv_w.key
                        ))
                    })
                })?;
                let mm = Matmul {
                    trans_a: true,
                    ..Matmul::linear()
                };
                let qkv = self.g.op(&format!("{name}.qkv"), mm, &[xn, w, b])?;
                self.g
                    .op(name, Attention::adm_tokens(1, QkvOrder::New), &[qkv])?
            } else {
                let qkv = self.conv(
                    &format!("{name}.qkv"),
                    norm,
                    &qkv_w,
                    ConvSpec::same(1),
                    None,
                )?;
                let qkv = qkv.single(name)?;
                let flat = self.g.reshape(qkv, [x.n, 3 * c, t])?;
                self.g.op(name, Attention::adm(1, QkvOrder::New), &[flat])?
            };
            let a = self.g.reshape(a, [x.n, c, x.h, x.w])?;
            Act {
                parts: vec![a],
                chans: vec![c],
                ..x.clone()
            }
        } else {
            let mut images = Vec::with_capacity(x.n);
            for i in 0..x.n {
                let img = self.image(&format!("{name}.img{i}"), norm, i)?;
                images.push(self.wide_attention(
                    &format!("{name}.img{i}"),
                    &img,
                    prefix,
                    max_head_dim,
                )?);
            }
            self.stack_images(&format!("{name}.stack"), images)?
        };
        let out_w = self.linear_as_conv(&format!("{prefix}.to_out.0"))?;
        self.conv(
            &format!("{name}.out"),
            &a,
            &out_w,
            ConvSpec::same(1),
            Some(x),
        )
    }

    /// Attention of one image whose channel count exceeds the attention op's head dim: the
    /// logits L[t, s] = q_t . k_s / sqrt(C) come from a 1x1 conv of k with q^T as its weight
    /// (one GEMM, [T, T] per image), and enter the attention op as its additive bias with the
    /// op's own logit scale 0; the op then does softmax(L) v on `d`-channel slices of v, one
    /// call each. The slices' q and k rows are unused (scale 0), so they are zero-weight rows.
    /// Result: the attention output as channel chunks of `d`.
    fn wide_attention(
        &mut self,
        name: &str,
        norm: &Act,
        prefix: &str,
        max_head_dim: usize,
    ) -> Result<Act> {
        let c = norm.channels();
        let t = norm.h * norm.w;
        let lin = |net: &Self, part: &str, scale: f32| -> Result<ConvW> {
            let mut w = net.linear_as_conv(&format!("{prefix}.{part}"))?;
            w.key = format!("{prefix}.{part}*{scale}");
            w.w.data.iter_mut().for_each(|v| *v *= scale);
            if let Some(b) = w.b.as_mut() {
                b.data.iter_mut().for_each(|v| *v *= scale);
            }
            Ok(w)
        };
        let q = self.conv(
            &format!("{name}.q"),
            norm,
            &lin(self, "to_q", 1.0 / (c as f32).sqrt())?,
            ConvSpec::same(1),
            None,
        )?;
        let k = self.conv(
            &format!("{name}.k"),
            norm,
            &lin(self, "to_k", 1.0)?,
            ConvSpec::same(1),
            None,
        )?;
        let (q, k) = (q.single(name)?, k.single(name)?);
        let q = self.g.reshape(q, [1, c, t])?;
        let qt = self.g.op(
            &format!("{name}.qT"),
            Permute {
                perm: vec![0, 2, 1],
            },
            &[q],
        )?;
        let qt = self.g.reshape(qt, [t, c, 1, 1])?;
        let k = self.g.reshape(k, [1, c, 1, t])?;
        let logits = self.g.op(
            &format!("{name}.logits"),
            Conv2d::new(1, Padding::Pad(0)),
            &[k, qt],
        )?;
        let bias = self.g.reshape(logits, [1, t, t])?;
        let d = (1..=max_head_dim.min(MAX_HEAD_DIM).min(c))
            .rev()
            .find(|d| c.is_multiple_of(*d))
            .expect("1 divides c");
        let v = self.linear_as_conv(&format!("{prefix}.to_v"))?;
        let mut parts = Vec::with_capacity(c / d);
        for j in 0..c / d {
            let mut w = HostTensor::zeros([3 * d, c, 1, 1]);
            w.data[2 * d * c..].copy_from_slice(&v.w.data[j * d * c..(j + 1) * d * c]);
            let mut b = HostTensor::zeros([3 * d]);
            b.data[2 * d..].copy_from_slice(&v.b.as_ref().expect("bias").data[j * d..(j + 1) * d]);
            let cw = ConvW {
                key: format!("{prefix}.to_v[{j}]"),
                w,
                b: Some(b),
            };
            let qkv = self.conv(&format!("{name}.v{j}"), norm, &cw, ConvSpec::same(1), None)?;
            let qkv = self.g.reshape(qkv.single(name)?, [1, 3 * d, t])?;
            let op = Attention::adm(1, QkvOrder::New).scale(0.0).with_bias();
            let a = self.g.op(&format!("{name}.attn{j}"), op, &[qkv, bias])?;
            parts.push(self.g.reshape(a, [1, d, norm.h, norm.w])?);
        }
        Ok(Act {
            parts,
            chans: vec![d; c / d],
            n: 1,
            ..norm.clone()
        })
    }

    /// Image `i` of a single-chunk activation (the activation itself when N = 1).
    fn image(&mut self, name: &str, x: &Act, i: usize) -> Result<Act> {
        let v = x.single(name)?;
        if x.n == 1 {
            return Ok(x.clone());
        }
        let s = self.g.op(
            name,
            Slice {
                axis: 0,
                start: i,
                end: i + 1,
            },
            &[v],
        )?;
        Ok(Act {
            parts: vec![s],
            n: 1,
            ..x.clone()
        })
    }

    /// Per-image activations (chunked alike) stacked back into a batch, chunk by chunk.
    fn stack_images(&mut self, name: &str, images: Vec<Act>) -> Result<Act> {
        let mut it = images.into_iter();
        let mut acc = it
            .next()
            .ok_or_else(|| Error::Invalid(format!("{name}: no images")))?;
        for (i, img) in it.enumerate() {
            let mut parts = Vec::with_capacity(acc.parts.len());
            for (j, (&a, &b)) in acc.parts.iter().zip(&img.parts).enumerate() {
                parts.push(
                    self.g
                        .op(&format!("{name}{i}[{j}]"), Concat { axis: 0 }, &[a, b])?,
                );
            }
            acc = Act {
                parts,
                n: acc.n + 1,
                ..acc
            };
        }
        Ok(acc)
    }

    /// to_q, to_k, to_v (Linear [C, C]) stacked as one 1x1 conv [3C, C, 1, 1]: q rows, then k,
    /// then v, which is `QkvOrder::New` with one head.
    fn qkv_weight(&self, prefix: &str, c: usize) -> Result<ConvW> {
        let mut w = Vec::with_capacity(3 * c * c);
        let mut b = Vec::with_capacity(3 * c);
        for part in ["to_q", "to_k", "to_v"] {
            let lw = self.linear_as_conv(&format!("{prefix}.{part}"))?;
            if lw.w.shape != [c, c, 1, 1] {
                return Err(Error::shape(
                    prefix,
                    format!(
                        "`{prefix}.{part}.weight` expected [{c}, {c}], found {:?}",
                        lw.w.shape
                    ),
                ));
            }
            let bias = lw.b.ok_or_else(|| {
                Error::Invalid(format!(
                    "`{prefix}.{part}`: attention projections need a bias"
                ))
            })?;
            w.extend_from_slice(&lw.w.data);
            b.extend_from_slice(&bias.data);
        }
        Ok(ConvW {
            key: format!("{prefix}.qkv"),
            w: HostTensor::new([3 * c, c, 1, 1], w)?,
            b: Some(HostTensor::new([3 * c], b)?),
        })
    }

    /// A Linear [out, in] (or a CompVis 1x1 conv) as a 1x1 conv weight.
    fn linear_as_conv(&self, prefix: &str) -> Result<ConvW> {
        let mut cw = self.conv_w(prefix, true)?;
        let s = cw.w.shape.clone();
        if s.len() == 2 {
            cw.w = cw.w.reshape([s[0], s[1], 1, 1])?;
        }
        Ok(cw)
    }

    /// Marks `x` as graph output `name` (it must be a single chunk).
    pub fn output(&mut self, name: &str, x: &Act) -> Result<()> {
        let v = x.single(name)?;
        self.g.output(name, v);
        Ok(())
    }
}

fn chunk_name(name: &str, j: usize, chunks: usize) -> String {
    if chunks == 1 {
        name.to_string()
    } else {
        format!("{name}[{j}]")
    }
}

/// Rows `r0..r1` of the leading dim.
pub fn slice_rows(t: &HostTensor, r0: usize, r1: usize) -> Result<HostTensor> {
    let row: usize = t.shape[1..].iter().product();
    let mut shape = t.shape.clone();
    shape[0] = r1 - r0;
    HostTensor::new(shape, t.data[r0 * row..r1 * row].to_vec())
}

/// w[o0..o1, i0..i1, :, :] of a PyTorch conv weight.
pub fn slice_conv_weight(w: &HostTensor, o0: usize, o1: usize, i0: usize, i1: usize) -> HostTensor {
    let (cin, kk) = (w.shape[1], w.shape[2] * w.shape[3]);
    let mut data = Vec::with_capacity((o1 - o0) * (i1 - i0) * kk);
    for o in o0..o1 {
        let row = o * cin * kk;
        data.extend_from_slice(&w.data[row + i0 * kk..row + i1 * kk]);
    }
    HostTensor {
        shape: vec![o1 - o0, i1 - i0, w.shape[2], w.shape[3]],
        data,
    }
}

/// Writes f32 tensors with string metadata.
pub fn write_safetensors(
    path: &std::path::Path,
    tensors: &[(&str, &HostTensor)],
    meta: &BTreeMap<String, String>,
) -> Result<()> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, t)| t.data.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, t), b)| {
            safetensors::tensor::TensorView::new(
                safetensors::tensor::Dtype::F32,
                t.shape.clone(),
                b,
            )
            .map(|v| (name.to_string(), v))
            .map_err(|e| Error::file(path, format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors_bytes(views, meta).map_err(|e| Error::file(path, e))?;
    std::fs::write(path, bytes).map_err(|e| Error::file(path, format!("cannot write: {e}")))
}

/// A safetensors file whose header lists every key sorted, so that the same tensors and
/// metadata are the same bytes in every process: the crate writes the metadata map in
/// `HashMap` order, which differs from run to run.
pub fn safetensors_bytes<'a>(
    views: Vec<(String, safetensors::tensor::TensorView<'a>)>,
    meta: &BTreeMap<String, String>,
) -> std::result::Result<Vec<u8>, String> {
    let meta: HashMap<String, String> = meta.clone().into_iter().collect();
    let bytes =
        safetensors::serialize(views, Some(meta)).map_err(|e| format!("cannot serialize: {e}"))?;
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    // serde_json's map is a BTreeMap here (no preserve_order), so a round trip sorts the keys.
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len])
        .map_err(|e| format!("header the crate wrote does not parse: {e}"))?;
    let mut text = header.to_string();
    // The data section stays 8-byte aligned, padded with spaces as the crate does.
    text.push_str(&" ".repeat((8 - text.len() % 8) % 8));
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - header_len);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[8 + header_len..]);
    Ok(out)
}

#[cfg(test)]
mod safetensors_tests {
    use super::*;

    #[test]
    fn metadata_keys_are_written_sorted_and_read_back() {
        let data = [1.0f32, 2.0, 3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>();
        let view = || {
            safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, vec![3], &data)
                .unwrap()
        };
        let meta: BTreeMap<String, String> = (0..40)
            .map(|i| (format!("key{i:02}"), format!("{i}")))
            .collect();
        let a = safetensors_bytes(vec![("w".into(), view())], &meta).unwrap();
        let b = safetensors_bytes(vec![("w".into(), view())], &meta).unwrap();
        assert_eq!(a, b);
        let n = u64::from_le_bytes(a[..8].try_into().unwrap()) as usize;
        assert_eq!((8 + n) % 8, 0, "data section aligned");
        let header = std::str::from_utf8(&a[8..8 + n]).unwrap();
        let positions: Vec<usize> = meta
            .keys()
            .map(|k| header.find(&format!("\"{k}\"")).unwrap())
            .collect();
        assert!(
            positions.windows(2).all(|w| w[0] < w[1]),
            "keys out of order: {header}"
        );
        let st = safetensors::SafeTensors::deserialize(&a).unwrap();
        assert_eq!(st.tensor("w").unwrap().data(), &data[..]);
        let (_, parsed) = safetensors::SafeTensors::read_metadata(&a).unwrap();
        assert_eq!(parsed.metadata().as_ref().unwrap().len(), 40);
    }
}
