//! Channel chunking as a policy of the [`Ctx`]: activations held as channel chunks ([`Act`]) so
//! that no tensor outgrows one storage binding, and weights sliced, packed and uploaded (once,
//! cached by slice) to match, or left as shaped graph inputs in dry mode.
//!
//! Why channel chunks: a 512x512 SD-VAE decode has 256-channel activations at full resolution
//! (256 MiB in f32, exactly the 128 MiB limit in f16), and the batch split Conv2d does on its own
//! cannot help a single image. Splitting on channels keeps the network exact: a conv sums over
//! input chunks (the `residual` epilogue accumulates, the virtual concat takes two at a time),
//! group norm stays per group as long as chunk boundaries fall on group boundaries, and
//! upsampling and activations are per channel. Row tiling would need halos and would break the
//! group norm statistics.
//!
//! The layers are the ones single-tensor graphs use: [`Conv2d`] and [`GroupNorm`] have a chunked
//! forward here ([`Conv2d::forward_chunks`], [`GroupNorm::forward_chunks`]) beside their
//! forward on one tensor, and [`SpatialAttention`] and [`Ctx::upsample2x`] are chunked only.
//! Read through a host [`Loader`], layers keep their weights on the host ([`super::Param`]),
//! since the slices these forwards upload depend on the chunking of each graph.

use std::collections::HashMap;
use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::ValueId;
use crate::ops::attention::{Attention, QkvOrder, MAX_HEAD_DIM};
use crate::ops::conv::{pack_conv_weight, Conv2d as Conv2dOp, ConvInputs, Padding, WeightLayout};
use crate::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use crate::ops::matmul::Matmul;
use crate::ops::norm::GroupNorm as GroupNormOp;
use crate::ops::tensor::{Concat, Permute, Slice, Upsample2x};
use crate::tensor::{HostTensor, Tensor, TensorDesc};

use super::{Conv2d, ConvCfg, Ctx, GroupNorm, Loader};

/// Uploaded weight slices, reused by every graph built from one model.
pub(crate) type UploadCache = Mutex<HashMap<String, Tensor>>;

/// An [N, C, H, W] activation as channel chunks, in channel order.
#[derive(Debug, Clone)]
pub(crate) struct Act {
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

/// How a chunked layer's weights become graph values.
#[derive(Clone, Copy)]
pub(crate) enum WeightMode<'a> {
    /// Uploaded once (cached by slice) and bound as constants.
    Upload(&'a UploadCache),
    /// Graph inputs with the right shapes and no data: for checking that a large configuration
    /// plans within the device limits without materialising its weights.
    Dry,
}

/// The chunk policy of a [`Ctx`].
#[derive(Clone, Copy)]
pub(crate) struct Chunking<'a> {
    /// Largest bytes one activation tensor may take.
    pub limit: u64,
    /// Chunk counts must divide this (the group-norm group count), so chunks hold whole groups.
    pub divisor: usize,
    pub weights: WeightMode<'a>,
}

impl<'a> Chunking<'a> {
    /// The device's binding limit, lowered to `max_binding_bytes` if given (tests of the
    /// chunked path).
    pub fn new(
        gpu: &Gpu,
        divisor: usize,
        max_binding_bytes: Option<u64>,
        weights: WeightMode<'a>,
    ) -> Self {
        let device = gpu
            .limits
            .max_storage_buffer_binding_size
            .min(gpu.limits.max_buffer_size);
        Chunking {
            limit: max_binding_bytes.map_or(device, |m| m.min(device)),
            divisor: divisor.max(1),
            weights,
        }
    }
}

impl<'a> Ctx<'a> {
    fn chunk_policy(&self, what: &str) -> Result<Chunking<'a>> {
        self.chunk
            .ok_or_else(|| Error::Graph(format!("{what}: a chunked layer needs a chunk policy")))
    }

    /// Graph input `name` [n, c, h, w] as a one-chunk activation (it must fit one binding).
    pub fn input_act(&mut self, name: &str, n: usize, c: usize, h: usize, w: usize) -> Result<Act> {
        let limit = self.chunk_policy(name)?.limit;
        let desc = TensorDesc::new([n, c, h, w], self.dtype);
        if desc.buffer_bytes() > limit {
            return Err(Error::BindingLimit {
                tensor: format!("input `{name}` {desc}"),
                bytes: desc.buffer_bytes(),
                limit_name: "max_storage_buffer_binding_size",
                limit,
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

    /// Marks `x` as graph output `name` (it must be a single chunk).
    pub fn output_act(&mut self, name: &str, x: &Act) -> Result<()> {
        let v = x.single(name)?;
        self.g.output(name, v);
        Ok(())
    }

    /// With taps on, `x` becomes graph output `inner.<name>` (and is recorded in the taps).
    pub fn tap_act(&mut self, name: &str, x: &Act) -> Result<()> {
        if self.taps.is_some() {
            let v = x.single(name)?;
            self.g.output(&format!("inner.{name}"), v);
            self.tap(name, v);
        }
        Ok(())
    }

    /// Channel chunk sizes for an [n, c, h, w] tensor: the fewest chunks that divide both `c` and
    /// the policy's divisor and fit the limit.
    fn chunking(&self, what: &str, n: usize, c: usize, h: usize, w: usize) -> Result<Vec<usize>> {
        self.chunking_multiple(what, n, c, h, w, 1)
    }

    /// [`Ctx::chunking`] with a chunk count that is a multiple of `base` (a refinement of a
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
        let p = self.chunk_policy(what)?;
        let es = self.dtype.size() as u64;
        for k in (base..=p.divisor.min(c)).step_by(base.max(1)) {
            if !p.divisor.is_multiple_of(k) || !c.is_multiple_of(k) {
                continue;
            }
            let desc = TensorDesc::new([n, c / k, h, w], self.dtype);
            if desc.buffer_bytes() <= p.limit {
                return Ok(vec![c / k; k]);
            }
        }
        Err(Error::BindingLimit {
            tensor: format!("`{what}` [{n}, {c}, {h}, {w}] even split into channel chunks"),
            bytes: (n * c * h * w) as u64 * es,
            limit_name: "max_storage_buffer_binding_size",
            limit: p.limit,
        })
    }

    /// A weight as a graph value: uploaded (cached under `key`) or a dry input.
    fn weight_value(
        &mut self,
        key: &str,
        make: impl FnOnce() -> Result<HostTensor>,
    ) -> Result<ValueId> {
        let WeightMode::Upload(cache) = self.chunk_policy(key)?.weights else {
            let desc = make()?.desc(self.dtype);
            return Ok(self.g.input(key, desc));
        };
        let hit = cache.lock().expect("upload cache").get(key).cloned();
        let t = match hit {
            Some(t) => t,
            None => {
                let gpu = self
                    .gpu
                    .ok_or_else(|| Error::Graph(format!("`{key}`: an upload needs the device")))?;
                let host = make()?;
                let what = format!("weight `{key}`");
                gpu.check_buffer_size(&what, host.desc(self.dtype).buffer_bytes())?;
                let t = Tensor::upload(gpu, &host, self.dtype)?;
                cache
                    .lock()
                    .expect("upload cache")
                    .insert(key.to_string(), t.clone());
                t
            }
        };
        Ok(self.g.constant(key, t))
    }

    /// Nearest x2 (`F.interpolate(scale_factor=2)`). The output is 4x larger than the input its
    /// chunking was chosen for, so the chunks are first sliced finer where the output needs it.
    pub fn upsample2x(&mut self, name: &str, x: &Act) -> Result<Act> {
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

    pub fn unary_act(&mut self, name: &str, x: &Act, kind: UnaryKind) -> Result<Act> {
        let parts = self.per_chunk(name, x, |_| Unary(kind))?;
        Ok(Act { parts, ..x.clone() })
    }

    /// Elementwise `a op b` of two activations chunked alike.
    pub fn binary_act(&mut self, name: &str, a: &Act, b: &Act, kind: BinaryKind) -> Result<Act> {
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
}

fn chunk_name(name: &str, j: usize, chunks: usize) -> String {
    if chunks == 1 {
        name.to_string()
    } else {
        format!("{name}[{j}]")
    }
}

/// The chunked forward of [`Conv2d`], for a [`Ctx`] with a [`Chunking`] policy and weights
/// kept on the host (a host [`Loader`]'s), which it slices to the chunks and packs.
impl Conv2d {
    pub fn forward_chunks(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        self.forward_chunks_residual(ctx, x, None)
    }

    /// Conv over a chunked activation: every output chunk sums its input chunks two at a time
    /// (virtual concat), chaining partial sums through the residual epilogue; `residual` (chunked
    /// like the output) is added by the first conv of each chain.
    pub fn forward_chunks_residual(
        &self,
        ctx: &mut Ctx,
        x: &Act,
        residual: Option<&Act>,
    ) -> Result<Act> {
        let name = self.name.as_str();
        let (w, b) = self.host_weights()?;
        let cin = x.channels();
        if w.shape.len() != 4 || w.shape[1] != cin {
            return Err(Error::shape(
                name,
                format!(
                    "weight `{}.weight` expected [Cout, {cin}, k, k], found {:?}",
                    self.key, w.shape
                ),
            ));
        }
        let (k, cout) = (self.k, self.cout);
        let (pt, pb) = match self.padding {
            Padding::Pad(p) => (p, p),
            Padding::DownAsym => (0, 1),
        };
        let ho = (x.h + pt + pb).saturating_sub(k) / self.stride + 1;
        let wo = (x.w + pt + pb).saturating_sub(k) / self.stride + 1;
        let chans = ctx.chunking(name, x.n, cout, ho, wo)?;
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
                let wkey = format!("{}.w[{o0}..{o1}][{i0}..{i1}]", self.key);
                let wv = ctx.weight_value(&wkey, || {
                    pack_conv_weight(&slice_conv_weight(w, o0, o1, i0, i1))
                })?;
                let mut op = Conv2dOp::new(self.stride, self.padding);
                op.weight = WeightLayout::Packed { cout: oc };
                if single_op {
                    op.act = self.act;
                }
                let bias = match (first, b) {
                    (true, Some(b)) => {
                        let bkey = format!("{}.b[{o0}..{o1}]", self.key);
                        Some(ctx.weight_value(&bkey, || slice_rows(b, o0, o1))?)
                    }
                    _ => None,
                };
                let (op, ins) = op.with_inputs(ConvInputs {
                    x: x.parts[pair[0]],
                    x2: pair.get(1).map(|&i| x.parts[i]),
                    weight: wv,
                    bias,
                    residual: acc,
                });
                let node = if chans.len() == 1 && single_op {
                    name.to_string()
                } else {
                    format!("{name}[{j}.{pi}]")
                };
                acc = Some(ctx.g.op(&node, op, &ins)?);
            }
            let mut out = acc.expect("at least one input chunk");
            if !single_op && self.act != UnaryKind::Identity {
                out = ctx
                    .g
                    .op(&format!("{name}[{j}].act"), Unary(self.act), &[out])?;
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
}

/// The chunked forward of [`GroupNorm`]: per chunk on whole groups, with host gain and bias.
impl GroupNorm {
    pub fn forward_chunks(&self, ctx: &mut Ctx, x: &Act, silu: bool) -> Result<Act> {
        let (name, prefix) = (self.name.as_str(), self.name.as_str());
        let (groups, c) = (self.groups, x.channels());
        if groups == 0 || !c.is_multiple_of(groups) {
            return Err(Error::shape(
                name,
                format!("{c} channels do not split into {groups} groups"),
            ));
        }
        let gsize = c / groups;
        let (gamma, beta) = (self.gamma.host(name)?, self.beta.host(name)?);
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
            let gv = ctx.weight_value(&format!("{prefix}.weight[{c0}..{c1}]"), || {
                slice_rows(gamma, c0, c1)
            })?;
            let bv = ctx.weight_value(&format!("{prefix}.bias[{c0}..{c1}]"), || {
                slice_rows(beta, c0, c1)
            })?;
            let op = GroupNormOp::new((c1 - c0) / gsize, self.eps).with_silu(silu);
            let node = chunk_name(name, j, x.parts.len());
            parts.push(ctx.g.op(&node, op, &[x.parts[j], gv, bv])?);
        }
        Ok(Act { parts, ..x.clone() })
    }
}

/// Single-head self-attention over H*W (diffusers `Attention` with `to_q`, `to_k`, `to_v`,
/// `to_out.0` Linear [C, C], as the SD-VAE mid block has it) on chunked activations.
pub(crate) struct SpatialAttention {
    prefix: String,
    to_q: Conv2d,
    to_k: Conv2d,
    to_v: Conv2d,
    to_out: Conv2d,
    c: usize,
    /// The widest attention run as one head (at most [`MAX_HEAD_DIM`]).
    max_head_dim: usize,
}

impl SpatialAttention {
    pub fn load(l: &Loader, prefix: &str, c: usize, max_head_dim: usize) -> Result<Self> {
        let lin = |part: &str| {
            let p = format!("{prefix}.{part}");
            Conv2d::load_linear(l, &p, c, c, ConvCfg::packed(1), None)
        };
        Ok(SpatialAttention {
            prefix: prefix.to_string(),
            to_q: lin("to_q")?,
            to_k: lin("to_k")?,
            to_v: lin("to_v")?,
            to_out: lin("to_out.0")?,
            c,
            max_head_dim,
        })
    }

    /// `norm` is the group-normed input and `to_out` adds the residual `x`; nodes are named
    /// after `name`. Up to [`MAX_HEAD_DIM`] channels a fused q|k|v projection feeds the
    /// flash-attention op; wider (512 in sd-vae-ft-mse) goes through
    /// [`SpatialAttention::wide`].
    pub fn forward(&self, ctx: &mut Ctx, name: &str, x: &Act, norm: &Act) -> Result<Act> {
        let c = x.channels();
        let a = if c <= self.max_head_dim.min(MAX_HEAD_DIM) {
            let qkv_w = self.qkv_weight(c)?;
            let t = x.h * x.w;
            // Token-major qkv (a matmul reading the normed frames transposed) lets attention load
            // head rows as vectors: channel-first rows are loaded element by element, which for
            // the VAE's one head of 128 dims made that kernel the costliest first-run compile
            // on lavapipe (about 11 s of a 25 s cold plan).
            let a = if t.is_multiple_of(4) && c.is_multiple_of(4) && norm.parts.len() == 1 {
                let xn = ctx.g.reshape(norm.single(name)?, [x.n, c, t])?;
                let (qw, qb) = qkv_w.host_weights()?;
                let w = ctx.weight_value(&format!("{}.w_rows", qkv_w.key), || {
                    qw.clone().reshape([3 * c, c])
                })?;
                let b = ctx.weight_value(&format!("{}.b", qkv_w.key), || {
                    qb.cloned().ok_or_else(|| {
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
                let qkv = ctx.g.op(&format!("{name}.qkv"), mm, &[xn, w, b])?;
                ctx.g
                    .op(name, Attention::adm_tokens(1, QkvOrder::New), &[qkv])?
            } else {
                let qkv = qkv_w
                    .named(format!("{name}.qkv"))
                    .forward_chunks(ctx, norm)?;
                let qkv = qkv.single(name)?;
                let flat = ctx.g.reshape(qkv, [x.n, 3 * c, t])?;
                ctx.g.op(name, Attention::adm(1, QkvOrder::New), &[flat])?
            };
            let a = ctx.g.reshape(a, [x.n, c, x.h, x.w])?;
            Act {
                parts: vec![a],
                chans: vec![c],
                ..x.clone()
            }
        } else {
            let mut images = Vec::with_capacity(x.n);
            for i in 0..x.n {
                let img = ctx.image(&format!("{name}.img{i}"), norm, i)?;
                images.push(self.wide(ctx, &format!("{name}.img{i}"), &img)?);
            }
            ctx.stack_images(&format!("{name}.stack"), images)?
        };
        self.to_out
            .clone()
            .named(format!("{name}.out"))
            .forward_chunks_residual(ctx, &a, Some(x))
    }

    /// Attention of one image whose channel count exceeds the attention op's head dim: the
    /// logits L[t, s] = q_t . k_s / sqrt(C) come from a 1x1 conv of k with q^T as its weight
    /// (one GEMM, [T, T] per image), and enter the attention op as its additive bias with the
    /// op's own logit scale 0; the op then does softmax(L) v on `d`-channel slices of v, one
    /// call each. The slices' q and k rows are unused (scale 0), so they are zero-weight rows.
    /// Result: the attention output as channel chunks of `d`.
    fn wide(&self, ctx: &mut Ctx, name: &str, norm: &Act) -> Result<Act> {
        let prefix = &self.prefix;
        let c = norm.channels();
        let t = norm.h * norm.w;
        let lin = |lw: &Conv2d, part: &str, scale: f32, node: String| -> Result<Conv2d> {
            let (w, b) = lw.host_weights()?;
            let scaled = |t: &HostTensor| {
                let mut t = t.clone();
                t.data.iter_mut().for_each(|v| *v *= scale);
                t
            };
            let key = format!("{prefix}.{part}*{scale}");
            Ok(Conv2d::derived(&key, scaled(w), b.map(scaled)).named(node))
        };
        let q = lin(
            &self.to_q,
            "to_q",
            1.0 / (c as f32).sqrt(),
            format!("{name}.q"),
        )?
        .forward_chunks(ctx, norm)?;
        let k = lin(&self.to_k, "to_k", 1.0, format!("{name}.k"))?.forward_chunks(ctx, norm)?;
        let (q, k) = (q.single(name)?, k.single(name)?);
        let q = ctx.g.reshape(q, [1, c, t])?;
        let qt = ctx.g.op(
            &format!("{name}.qT"),
            Permute {
                perm: vec![0, 2, 1],
            },
            &[q],
        )?;
        let qt = ctx.g.reshape(qt, [t, c, 1, 1])?;
        let k = ctx.g.reshape(k, [1, c, 1, t])?;
        let logits = ctx.g.op(
            &format!("{name}.logits"),
            Conv2dOp::new(1, Padding::Pad(0)),
            &[k, qt],
        )?;
        let bias = ctx.g.reshape(logits, [1, t, t])?;
        let d = (1..=self.max_head_dim.min(MAX_HEAD_DIM).min(c))
            .rev()
            .find(|d| c.is_multiple_of(*d))
            .expect("1 divides c");
        let (vw, vb) = self.to_v.host_weights()?;
        let vb = vb.ok_or_else(|| Error::Invalid(format!("`{prefix}.to_v` needs a bias")))?;
        let mut parts = Vec::with_capacity(c / d);
        for j in 0..c / d {
            let mut w = HostTensor::zeros([3 * d, c, 1, 1]);
            w.data[2 * d * c..].copy_from_slice(&vw.data[j * d * c..(j + 1) * d * c]);
            let mut b = HostTensor::zeros([3 * d]);
            b.data[2 * d..].copy_from_slice(&vb.data[j * d..(j + 1) * d]);
            let cw = Conv2d::derived(&format!("{prefix}.to_v[{j}]"), w, Some(b))
                .named(format!("{name}.v{j}"));
            let qkv = cw.forward_chunks(ctx, norm)?;
            let qkv = ctx.g.reshape(qkv.single(name)?, [1, 3 * d, t])?;
            let op = Attention::adm(1, QkvOrder::New).scale(0.0).with_bias();
            let a = ctx.g.op(&format!("{name}.attn{j}"), op, &[qkv, bias])?;
            parts.push(ctx.g.reshape(a, [1, d, norm.h, norm.w])?);
        }
        Ok(Act {
            parts,
            chans: vec![d; c / d],
            n: 1,
            ..norm.clone()
        })
    }

    /// to_q, to_k, to_v stacked as one 1x1 conv [3C, C, 1, 1] keyed `prefix.qkv`: q rows, then
    /// k, then v, which is `QkvOrder::New` with one head.
    fn qkv_weight(&self, c: usize) -> Result<Conv2d> {
        let prefix = &self.prefix;
        if c != self.c {
            return Err(Error::shape(
                prefix,
                format!("attention over {} channels given {c}", self.c),
            ));
        }
        let mut w = Vec::with_capacity(3 * c * c);
        let mut b = Vec::with_capacity(3 * c);
        for lw in [&self.to_q, &self.to_k, &self.to_v] {
            let (lw, lb) = lw.host_weights()?;
            let lb =
                lb.ok_or_else(|| Error::Invalid(format!("`{prefix}`: linear needs a bias")))?;
            w.extend_from_slice(&lw.data);
            b.extend_from_slice(&lb.data);
        }
        Ok(Conv2d::derived(
            &format!("{prefix}.qkv"),
            HostTensor::new([3 * c, c, 1, 1], w)?,
            Some(HostTensor::new([3 * c], b)?),
        ))
    }
}

/// Rows `r0..r1` of the leading dim.
pub(crate) fn slice_rows(t: &HostTensor, r0: usize, r1: usize) -> Result<HostTensor> {
    let row: usize = t.shape[1..].iter().product();
    let mut shape = t.shape.clone();
    shape[0] = r1 - r0;
    HostTensor::new(shape, t.data[r0 * row..r1 * row].to_vec())
}

/// w[o0..o1, i0..i1, :, :] of a PyTorch conv weight.
fn slice_conv_weight(w: &HostTensor, o0: usize, o1: usize, i0: usize, i1: usize) -> HostTensor {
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
