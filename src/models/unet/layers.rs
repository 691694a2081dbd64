//! The UNet's building blocks as loaded weights plus a graph-building `forward`, one struct per
//! PyTorch module of `python/ardup_ref/{nn,unet}.py`. Activations are clips [B, F, C, H, W]
//! throughout; per-frame spatial ops see the free [B*F, C, H, W] view.

use std::cell::RefCell;
use std::collections::BTreeSet;

use crate::error::Result;
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::ops::attention::{Attention, PrefixLayout, QkvOrder};
use crate::ops::conv::{
    pack_conv_weight, pack_temporal_weight, Conv2d, Padding, TemporalConv1d, WeightLayout,
};
use crate::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use crate::ops::matmul::Matmul;
use crate::ops::norm::{GroupNorm, GroupNormMode};
use crate::ops::tensor::{Concat, ScaleShift, Upsample2x};
use crate::tensor::{DType, HostTensor, Tensor};

/// Reads PyTorch tensors by state_dict key and uploads them re-tiled for the kernels.
/// Missing or misshapen tensors are collected, not returned at once, so one error can list
/// every problem of a checkpoint.
pub(crate) struct Loader<'a> {
    pub gpu: &'a Gpu,
    pub dtype: DType,
    pub get: &'a dyn Fn(&str) -> Result<HostTensor>,
    pub problems: RefCell<Vec<String>>,
    pub used: RefCell<BTreeSet<String>>,
    /// Random weights of the expected shapes from this seed (benchmarks of configs that have
    /// no checkpoint), instead of `get`.
    pub random: Option<u64>,
}

/// Uniform weights with the variance of N(0, 1/fan_in) (rank-1 tensors: 1 + U(+-0.1) gains
/// would be nicer, but GroupNorm renormalises, so U(+-1) gains and biases only scale outputs).
fn random_tensor(seed: u64, key: &str, shape: &[usize]) -> HostTensor {
    let mut h = seed ^ 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let scale = (3.0 / fan_in as f32).sqrt();
    HostTensor::random(shape.to_vec(), h, scale)
}

impl Loader<'_> {
    fn host(&self, key: &str, shape: &[usize]) -> Result<HostTensor> {
        self.used.borrow_mut().insert(key.to_string());
        if let Some(seed) = self.random {
            return Ok(random_tensor(seed, key, shape));
        }
        match (self.get)(key) {
            Ok(t) if t.shape == shape => return Ok(t),
            Ok(t) => self.problems.borrow_mut().push(format!(
                "  shape mismatch `{key}`: expected {shape:?}, found {:?}",
                t.shape
            )),
            Err(e) => self
                .problems
                .borrow_mut()
                .push(format!("  `{key}` (expected {shape:?}): {e}")),
        }
        // A stand-in lets loading continue and find the remaining problems.
        Ok(HostTensor::zeros(shape.to_vec()))
    }

    fn upload(&self, h: &HostTensor) -> Result<Tensor> {
        Tensor::upload(self.gpu, h, self.dtype)
    }

    pub fn norm(&self, prefix: &str, c: usize) -> Result<Norm> {
        Ok(Norm {
            gamma: self.upload(&self.host(&format!("{prefix}.weight"), &[c])?)?,
            beta: self.upload(&self.host(&format!("{prefix}.bias"), &[c])?)?,
        })
    }

    /// Conv2d from a [O, I, k, k] weight (packed for vec4 output-channel loads) and its bias.
    fn conv_from(&self, w: HostTensor, b: HostTensor, stride: usize) -> Result<Conv> {
        let (cout, k) = (w.shape[0], w.shape[2]);
        Ok(Conv {
            w: self.upload(&pack_conv_weight(&w)?)?,
            b: self.upload(&b)?,
            cout,
            k,
            stride,
        })
    }

    pub fn conv(
        &self,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
    ) -> Result<Conv> {
        let w = self.host(&format!("{prefix}.weight"), &[cout, cin, k, k])?;
        let b = self.host(&format!("{prefix}.bias"), &[cout])?;
        self.conv_from(w, b, stride)
    }

    /// nn.Linear [out, in] as a 1x1 conv over [N, in, 1, 1].
    pub fn linear(&self, prefix: &str, cin: usize, cout: usize) -> Result<Conv> {
        self.linear_plus_bias(prefix, cin, cout, None)
    }

    /// `linear` with `extra` [out] added to its bias.
    fn linear_plus_bias(
        &self,
        prefix: &str,
        cin: usize,
        cout: usize,
        extra: Option<&HostTensor>,
    ) -> Result<Conv> {
        let w = self.host(&format!("{prefix}.weight"), &[cout, cin])?;
        let mut b = self.host(&format!("{prefix}.bias"), &[cout])?;
        if let Some(e) = extra {
            for (v, x) in b.data.iter_mut().zip(&e.data) {
                *v += x;
            }
        }
        self.conv_from(w.reshape([cout, cin, 1, 1])?, b, 1)
    }

    /// The bias [cout] of a `video_conv`'s last layer (temporal if it has one).
    fn video_conv_last_bias(
        &self,
        prefix: &str,
        cout: usize,
        k: usize,
        temporal: bool,
    ) -> Result<HostTensor> {
        let key = match (temporal, k > 1) {
            (false, _) => format!("{prefix}.bias"),
            (true, true) => format!("{prefix}.temporal_conv.bias"),
            (true, false) => format!("{prefix}.spatial_conv.bias"),
        };
        self.host(&key, &[cout])
    }

    /// nn.Conv1d(k=1) [out, in, 1] with its rows picked (and reordered) by `rows`.
    fn conv1x1_rows(&self, prefix: &str, cin: usize, cout: usize, rows: &[usize]) -> Result<Conv> {
        let w = self.host(&format!("{prefix}.weight"), &[cout, cin, 1])?;
        let b = self.host(&format!("{prefix}.bias"), &[cout])?;
        let n = rows.len();
        let w = HostTensor::from_fn([n, cin, 1, 1], |i| w.data[rows[i / cin] * cin + i % cin]);
        let b = HostTensor::from_fn([n], |i| b.data[rows[i]]);
        self.conv_from(w, b, 1)
    }

    pub fn conv1x1(&self, prefix: &str, cin: usize, cout: usize) -> Result<Conv> {
        let rows: Vec<usize> = (0..cout).collect();
        self.conv1x1_rows(prefix, cin, cout, &rows)
    }

    /// `video_conv`: PseudoConv3d (`.spatial_conv` + `.temporal_conv` for k > 1) or FrameConv2d.
    pub fn video_conv(
        &self,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        temporal: bool,
    ) -> Result<VideoConv> {
        if !temporal {
            return Ok(VideoConv {
                spatial: self.conv(prefix, cin, cout, k, stride)?,
                temporal: None,
            });
        }
        let spatial = self.conv(&format!("{prefix}.spatial_conv"), cin, cout, k, stride)?;
        let temporal = if k > 1 {
            let p = format!("{prefix}.temporal_conv");
            let w = self.host(&format!("{p}.weight"), &[cout, cout, 3])?;
            let b = self.host(&format!("{p}.bias"), &[cout])?;
            Some(TConv {
                w: self.upload(&pack_temporal_weight(&w)?)?,
                b: self.upload(&b)?,
                cout,
            })
        } else {
            None
        };
        Ok(VideoConv { spatial, temporal })
    }
}

/// Source rows of `part` (of `parts` q/k/v pieces) for every (head, dim) in head-major order.
/// Legacy projections interleave per head ([head][part][ch]); new ones group by part.
pub(crate) fn part_rows(
    order: QkvOrder,
    heads: usize,
    d: usize,
    part: usize,
    parts: usize,
) -> Vec<usize> {
    let mut rows = Vec::with_capacity(heads * d);
    for h in 0..heads {
        for i in 0..d {
            rows.push(match order {
                QkvOrder::Legacy => h * parts * d + part * d + i,
                QkvOrder::New => part * heads * d + h * d + i,
            });
        }
    }
    rows
}

pub(crate) struct Norm {
    gamma: Tensor,
    beta: Tensor,
}

pub(crate) struct Conv {
    w: Tensor,
    b: Tensor,
    cout: usize,
    k: usize,
    stride: usize,
}

pub(crate) struct TConv {
    /// Packed [Cin, 3, 1, round4(Cout)].
    w: Tensor,
    b: Tensor,
    cout: usize,
}

pub(crate) struct VideoConv {
    spatial: Conv,
    temporal: Option<TConv>,
}

/// Per-forward graph state: the graph, clip sizes, the shared embedding and text context, and
/// where to record inner activations for parity checks.
pub(crate) struct Fwd<'a> {
    pub g: &'a mut Graph,
    pub gpu: &'a Gpu,
    pub dtype: DType,
    pub groups: usize,
    pub eps: f32,
    /// silu(emb) [B, 4mc]: every ResBlock's emb_layers starts with a SiLU of the same emb.
    pub emb_silu: ValueId,
    /// Text tokens [B, E, S, 1] (for encoder_kv) and the key mask repeated per frame [B*F, S].
    pub text: Option<(ValueId, Option<ValueId>)>,
    pub taps: Option<&'a mut Vec<(String, ValueId)>>,
}

impl Fwd<'_> {
    pub fn tap(&mut self, name: &str, v: ValueId) {
        if let Some(t) = self.taps.as_mut() {
            t.push((name.to_string(), v));
        }
    }

    fn shape(&self, v: ValueId) -> Vec<usize> {
        self.g.desc(v).shape.clone()
    }

    pub fn constant(&mut self, name: &str, t: &Tensor) -> ValueId {
        self.g.constant(name, t.clone())
    }

    /// Conv2d on NCHW values: x (and x2, virtually concatenated after it), optional residual.
    pub fn conv2d(
        &mut self,
        name: &str,
        c: &Conv,
        x: ValueId,
        x2: Option<ValueId>,
        residual: Option<ValueId>,
        act: UnaryKind,
    ) -> Result<ValueId> {
        self.conv2d_biased(name, c, x, x2, residual, act, None)
    }

    /// `conv2d` whose bias is `clip_bias` [B, Cout] (one row per clip of the frames view)
    /// instead of the layer's own, when given.
    #[allow(clippy::too_many_arguments)]
    fn conv2d_biased(
        &mut self,
        name: &str,
        c: &Conv,
        x: ValueId,
        x2: Option<ValueId>,
        residual: Option<ValueId>,
        act: UnaryKind,
        clip_bias: Option<ValueId>,
    ) -> Result<ValueId> {
        let mut op = Conv2d::new(c.stride, Padding::Pad(c.k / 2));
        op.bias = true;
        op.concat = x2.is_some();
        op.residual = residual.is_some();
        op.act = act;
        op.weight = WeightLayout::Packed { cout: c.cout };
        let w = self.constant(&format!("{name}.weight"), &c.w);
        let b = match clip_bias {
            Some(cb) => {
                let rows = self.g.desc(cb).shape[0];
                op.bias_frames = self.g.desc(x).shape[0] / rows.max(1);
                cb
            }
            None => self.constant(&format!("{name}.bias"), &c.b),
        };
        let mut inputs = vec![x];
        inputs.extend(x2);
        inputs.extend([w, b]);
        inputs.extend(residual);
        self.g.op(name, op, &inputs)
    }

    /// A linear layer on [N, in] rows (as a 1x1 conv), giving [N, out].
    pub fn linear(
        &mut self,
        name: &str,
        c: &Conv,
        x: ValueId,
        act: UnaryKind,
        residual: Option<ValueId>,
    ) -> Result<ValueId> {
        let s = self.shape(x);
        let xv = self.g.reshape(x, [s[0], s[1], 1, 1])?;
        let rv = match residual {
            Some(r) => Some(self.g.reshape(r, [s[0], c.cout, 1, 1])?),
            None => None,
        };
        let y = self.conv2d(name, c, xv, None, rv, act)?;
        self.g.reshape(y, [s[0], c.cout])
    }

    /// Per-frame view [B*F, C, H, W] of a clip.
    fn frames_view(&mut self, x: ValueId) -> Result<ValueId> {
        let s = self.shape(x);
        self.g.reshape(x, [s[0] * s[1], s[2], s[3], s[4]])
    }

    fn clip_view(&mut self, x: ValueId, b: usize) -> Result<ValueId> {
        let s = self.shape(x);
        self.g.reshape(x, [b, s[0] / b, s[1], s[2], s[3]])
    }

    /// PseudoConv3d / FrameConv2d on a clip; `x2` is virtually concatenated on channels.
    /// `residual` (a clip shaped like the output) is added after the last conv, and
    /// `clip_bias` [B, Cout], if given, replaces the last conv's bias (both fused into it).
    pub fn video_conv(
        &mut self,
        name: &str,
        c: &VideoConv,
        x: ValueId,
        x2: Option<ValueId>,
        residual: Option<ValueId>,
        clip_bias: Option<ValueId>,
    ) -> Result<ValueId> {
        let b = self.shape(x)[0];
        let xf = self.frames_view(x)?;
        let x2f = match x2 {
            Some(v) => Some(self.frames_view(v)?),
            None => None,
        };
        let Some(t) = &c.temporal else {
            let rf = match residual {
                Some(r) => Some(self.frames_view(r)?),
                None => None,
            };
            let act = UnaryKind::Identity;
            let y = self.conv2d_biased(name, &c.spatial, xf, x2f, rf, act, clip_bias)?;
            return self.clip_view(y, b);
        };
        let sname = format!("{name}.spatial_conv");
        let y = self.conv2d(&sname, &c.spatial, xf, x2f, None, UnaryKind::Identity)?;
        let y = self.clip_view(y, b)?;
        let tname = format!("{name}.temporal_conv");
        let w = self.constant(&format!("{tname}.weight"), &t.w);
        let bias = match clip_bias {
            Some(cb) => cb,
            None => self.constant(&format!("{tname}.bias"), &t.b),
        };
        let op = TemporalConv1d {
            bias_per_clip: clip_bias.is_some(),
            residual: residual.is_some(),
            weight: WeightLayout::Packed { cout: t.cout },
            ..TemporalConv1d::new(true)
        };
        let mut inputs = vec![y, w, bias];
        inputs.extend(residual);
        self.g.op(&tname, op, &inputs)
    }

    pub fn add(&mut self, name: &str, a: ValueId, b: ValueId) -> Result<ValueId> {
        self.g.op(name, Binary(BinaryKind::Add), &[a, b])
    }

    pub fn silu(&mut self, name: &str, x: ValueId) -> Result<ValueId> {
        self.g.op(name, Unary(UnaryKind::Silu), &[x])
    }

    /// GroupNorm32 with optional fused SiLU; `clip` = statistics over all frames of a clip.
    pub fn group_norm(
        &mut self,
        name: &str,
        n: &Norm,
        x: ValueId,
        clip: bool,
        silu: bool,
    ) -> Result<ValueId> {
        let mode = if clip {
            GroupNormMode::Clip {
                frames: self.frames_for(x),
            }
        } else {
            GroupNormMode::PerFrame
        };
        let op = GroupNorm::new(self.groups, self.eps)
            .with_silu(silu)
            .with_mode(mode);
        let g = self.constant(&format!("{name}.weight"), &n.gamma);
        let b = self.constant(&format!("{name}.bias"), &n.beta);
        self.g.op(name, op, &[x, g, b])
    }

    fn frames_for(&self, x: ValueId) -> usize {
        self.g.desc(x).shape[1]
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
        let zeros = Tensor::zeros(self.gpu, crate::tensor::TensorDesc::new(zshape, self.dtype))?;
        let z = self.g.constant(&format!("{name}.zeros"), zeros);
        self.add(name, v1, z)
    }
}

/// ADM ResBlock: GN -> SiLU -> conv3; + emb (added, or scale-shift); GN -> SiLU -> conv3; + skip.
pub(crate) struct ResBlock {
    in_norm: Norm,
    in_conv: VideoConv,
    emb: Conv,
    out_norm: Norm,
    out_conv: VideoConv,
    skip: Option<Conv>,
    scale_shift: bool,
}

impl ResBlock {
    pub fn load(
        l: &Loader,
        p: &str,
        ch: usize,
        emb_ch: usize,
        out: usize,
        cfg: &super::UNetConfig,
    ) -> Result<Self> {
        let tc = cfg.temporal_conv;
        let emb_key = format!("{p}.emb_layers.1");
        let in_key = format!("{p}.in_layers.2");
        let emb = if cfg.scale_shift_norm {
            l.linear(&emb_key, emb_ch, 2 * out)?
        } else {
            // h + emb == conv(x) + (conv bias + emb): the embedding becomes the in conv's
            // per-clip bias, so no separate broadcast add runs.
            let conv_bias = l.video_conv_last_bias(&in_key, out, 3, tc)?;
            l.linear_plus_bias(&emb_key, emb_ch, out, Some(&conv_bias))?
        };
        Ok(ResBlock {
            in_norm: l.norm(&format!("{p}.in_layers.0"), ch)?,
            in_conv: l.video_conv(&in_key, ch, out, 3, 1, tc)?,
            emb,
            out_norm: l.norm(&format!("{p}.out_layers.0"), out)?,
            out_conv: l.video_conv(&format!("{p}.out_layers.3"), out, out, 3, 1, tc)?,
            // AVDC's k=1 skip has no temporal part, hence a plain conv whatever the config.
            skip: if ch == out {
                None
            } else {
                let key = if tc {
                    format!("{p}.skip_connection.spatial_conv")
                } else {
                    format!("{p}.skip_connection")
                };
                Some(l.conv(&key, ch, out, 1, 1)?)
            },
            scale_shift: cfg.scale_shift_norm,
        })
    }

    /// `x` is the block input; `x2` (output blocks) the skip, concatenated after it on channels.
    pub fn forward(
        &self,
        f: &mut Fwd,
        p: &str,
        x: ValueId,
        x2: Option<ValueId>,
    ) -> Result<ValueId> {
        let b = f.g.desc(x).shape[0];
        let xin = match x2 {
            Some(s) => {
                f.g.op(&format!("{p}.concat"), Concat { axis: 2 }, &[x, s])?
            }
            None => x,
        };
        let h = f.group_norm(&format!("{p}.in_layers.0"), &self.in_norm, xin, true, true)?;
        let emb_silu = f.emb_silu;
        let e = f.linear(
            &format!("{p}.emb_layers.1"),
            &self.emb,
            emb_silu,
            UnaryKind::Identity,
            None,
        )?;
        let in_name = format!("{p}.in_layers.2");
        let h = if self.scale_shift {
            let h = f.video_conv(&in_name, &self.in_conv, h, None, None, None)?;
            let n = f.group_norm(&format!("{p}.out_layers.0"), &self.out_norm, h, true, false)?;
            let n = f.g.op(
                &format!("{p}.scale_shift"),
                ScaleShift { clip: true },
                &[n, e],
            )?;
            f.silu(&format!("{p}.out_layers.1"), n)?
        } else {
            // e already holds the in conv's bias (see `load`).
            let h = f.video_conv(&in_name, &self.in_conv, h, None, None, Some(e))?;
            f.group_norm(&format!("{p}.out_layers.0"), &self.out_norm, h, true, true)?
        };
        let skip = match &self.skip {
            None => xin,
            Some(c) => {
                let xf = f.frames_view(x)?;
                let sf = match x2 {
                    Some(s) => Some(f.frames_view(s)?),
                    None => None,
                };
                let y = f.conv2d(
                    &format!("{p}.skip_connection"),
                    c,
                    xf,
                    sf,
                    None,
                    UnaryKind::Identity,
                )?;
                f.clip_view(y, b)?
            }
        };
        f.video_conv(
            &format!("{p}.out_layers.3"),
            &self.out_conv,
            h,
            None,
            Some(skip),
            None,
        )
    }
}

/// Spatial self-attention per frame (norm per frame), optional GLIDE text key/value prefix.
pub(crate) struct AttnBlock {
    norm: Norm,
    qkv: Conv,
    encoder_kv: Option<Conv>,
    proj: Conv,
    heads: usize,
    order: QkvOrder,
}

impl AttnBlock {
    pub fn load(l: &Loader, p: &str, ch: usize, cfg: &super::UNetConfig) -> Result<Self> {
        let heads = ch / cfg.num_head_channels;
        let d = cfg.num_head_channels;
        let encoder_kv = if cfg.text_ctx_dim > 0 {
            // The kernel reads the prefix per head as [k(D), v(D)] (the legacy order).
            let mut rows = Vec::with_capacity(2 * ch);
            let k = part_rows(cfg.attention_order, heads, d, 0, 2);
            let v = part_rows(cfg.attention_order, heads, d, 1, 2);
            for h in 0..heads {
                rows.extend_from_slice(&k[h * d..(h + 1) * d]);
                rows.extend_from_slice(&v[h * d..(h + 1) * d]);
            }
            Some(l.conv1x1_rows(&format!("{p}.encoder_kv"), cfg.text_ctx_dim, 2 * ch, &rows)?)
        } else {
            None
        };
        Ok(AttnBlock {
            norm: l.norm(&format!("{p}.norm"), ch)?,
            qkv: l.conv1x1(&format!("{p}.qkv"), ch, 3 * ch)?,
            encoder_kv,
            proj: l.conv1x1(&format!("{p}.proj_out"), ch, ch)?,
            heads,
            order: cfg.attention_order,
        })
    }

    pub fn forward(&self, f: &mut Fwd, p: &str, x: ValueId) -> Result<ValueId> {
        let s = f.g.desc(x).shape.clone();
        let (n, c, hw) = (s[0] * s[1], s[2], s[3] * s[4]);
        let xn = f.group_norm(&format!("{p}.norm"), &self.norm, x, false, false)?;
        let xf = f.frames_view(xn)?;
        // Token-major qkv lets attention load head rows as vectors: on lavapipe matmul +
        // attention took about half the time of conv + channel-first attention at 64 and 100
        // tokens, 15% less at 16. The matmul runs its vec4 kernels only when T (its M, read
        // transposed) is a multiple of 4; at T = 25 the conv pair was the faster. The packed
        // conv weight [C, 1, 1, 3C] is the matmul's [K, N] when 3C needs no padding.
        let token_major = hw.is_multiple_of(4) && self.qkv.cout.is_multiple_of(4);
        // ADM scales q and k by ch^-1/4 each: the default 1/sqrt(D) on the logits.
        let (qkv, mut op) = if token_major {
            let x3 = f.g.reshape(xf, [n, c, hw])?;
            let w = f.constant(&format!("{p}.qkv.weight"), &self.qkv.w);
            let w = f.g.reshape(w, [c, self.qkv.cout])?;
            let b = f.constant(&format!("{p}.qkv.bias"), &self.qkv.b);
            let mm = Matmul {
                trans_a: true,
                bias: true,
                ..Matmul::default()
            };
            let qkv = f.g.op(&format!("{p}.qkv"), mm, &[x3, w, b])?;
            (qkv, Attention::adm_tokens(self.heads, self.order))
        } else {
            let qkv = f.conv2d(
                &format!("{p}.qkv"),
                &self.qkv,
                xf,
                None,
                None,
                UnaryKind::Identity,
            )?;
            let qkv = f.g.reshape(qkv, [n, 3 * c, hw])?;
            (qkv, Attention::adm(self.heads, self.order))
        };
        let mut inputs = vec![qkv];
        if let (Some(ekv), Some((tokens, mask))) = (&self.encoder_kv, f.text) {
            let kv = f.conv2d(
                &format!("{p}.encoder_kv"),
                ekv,
                tokens,
                None,
                None,
                UnaryKind::Identity,
            )?;
            let ts = f.g.desc(kv).shape.clone();
            let kv = f.g.reshape(kv, [ts[0], ts[1], ts[2]])?;
            let kv = f.repeat_frames(&format!("{p}.encoder_kv.frames"), kv, s[1])?;
            let kv = f.g.reshape(kv, [n, ts[1], ts[2]])?;
            op = op.with_prefix(PrefixLayout::ChannelFirstKv, mask.is_some());
            inputs.push(kv);
            inputs.extend(mask);
        }
        let a = f.g.op(&format!("{p}.attention"), op, &inputs)?;
        let a = f.g.reshape(a, [n, c, s[3], s[4]])?;
        let res = f.frames_view(x)?;
        let y = f.conv2d(
            &format!("{p}.proj_out"),
            &self.proj,
            a,
            None,
            Some(res),
            UnaryKind::Identity,
        )?;
        f.clip_view(y, s[0])
    }
}

/// Self-attention over the frames at every pixel; GroupNorm over the whole clip.
pub(crate) struct TemporalAttnBlock {
    norm: Norm,
    /// q, k, v projections split out of the fused qkv rows, each head-major.
    qkv: [Conv; 3],
    proj: Conv,
    heads: usize,
}

impl TemporalAttnBlock {
    pub fn load(l: &Loader, p: &str, ch: usize, cfg: &super::UNetConfig) -> Result<Self> {
        let heads = ch / cfg.num_head_channels;
        let d = cfg.num_head_channels;
        let part = |i| {
            let rows = part_rows(cfg.attention_order, heads, d, i, 3);
            l.conv1x1_rows(&format!("{p}.qkv"), ch, 3 * ch, &rows)
        };
        Ok(TemporalAttnBlock {
            norm: l.norm(&format!("{p}.norm"), ch)?,
            qkv: [part(0)?, part(1)?, part(2)?],
            proj: l.conv1x1(&format!("{p}.proj_out"), ch, ch)?,
            heads,
        })
    }

    pub fn forward(&self, f: &mut Fwd, p: &str, x: ValueId) -> Result<ValueId> {
        let b = f.g.desc(x).shape[0];
        let xn = f.group_norm(&format!("{p}.norm"), &self.norm, x, true, false)?;
        let xf = f.frames_view(xn)?;
        let mut qkv = Vec::with_capacity(3);
        for (i, c) in self.qkv.iter().enumerate() {
            let y = f.conv2d(
                &format!("{p}.qkv.{}", ["q", "k", "v"][i]),
                c,
                xf,
                None,
                None,
                UnaryKind::Identity,
            )?;
            qkv.push(f.clip_view(y, b)?);
        }
        let a = f.g.op(
            &format!("{p}.attention"),
            Attention::temporal(self.heads),
            &qkv,
        )?;
        let af = f.frames_view(a)?;
        let res = f.frames_view(x)?;
        let y = f.conv2d(
            &format!("{p}.proj_out"),
            &self.proj,
            af,
            None,
            Some(res),
            UnaryKind::Identity,
        )?;
        f.clip_view(y, b)
    }
}

/// One layer of a TimestepEmbedSequential.
pub(crate) enum Layer {
    Conv(VideoConv),
    // Boxed: a ResBlock holds a dozen tensor handles, the other layers a few.
    Res(Box<ResBlock>),
    Attn(Box<AttnBlock>),
    TemporalAttn(Box<TemporalAttnBlock>),
    Down(VideoConv),
    Up(VideoConv),
}

impl Layer {
    /// `skip` is the output block's skip input, consumed by its first layer (the ResBlock).
    pub fn forward(
        &self,
        f: &mut Fwd,
        p: &str,
        x: ValueId,
        skip: Option<ValueId>,
    ) -> Result<ValueId> {
        match self {
            Layer::Conv(c) => f.video_conv(p, c, x, skip, None, None),
            Layer::Res(r) => r.forward(f, p, x, skip),
            Layer::Attn(a) => a.forward(f, p, x),
            Layer::TemporalAttn(a) => a.forward(f, p, x),
            Layer::Down(c) => f.video_conv(&format!("{p}.op"), c, x, None, None, None),
            Layer::Up(c) => {
                let b = f.g.desc(x).shape[0];
                let xf = f.frames_view(x)?;
                let u = f.g.op(&format!("{p}.upsample"), Upsample2x, &[xf])?;
                let u = f.clip_view(u, b)?;
                f.video_conv(&format!("{p}.conv"), c, u, None, None, None)
            }
        }
    }
}
