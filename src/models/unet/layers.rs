//! The UNet's building blocks as loaded weights plus a graph-building `forward`, one struct per
//! PyTorch module of `python/ardup_ref/{nn,unet}.py`. Activations are clips [B, F, C, H, W]
//! throughout; per-frame spatial ops see the free [B*F, C, H, W] view.

use crate::error::{Error, Result};
use crate::graph::ValueId;
use crate::nn::{Conv2d, ConvCfg, Ctx, Fused, GroupNorm, Linear, Loader, VideoConv};
use crate::ops::attention::{Attention, AttentionInputs, QkvOrder};
use crate::ops::elementwise::UnaryKind;
use crate::ops::matmul::Matmul;
use crate::ops::norm::GroupNormMode;
use crate::ops::tensor::{Concat, ScaleShift, Upsample2x};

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

/// Per-forward graph state: the shared [`Ctx`], plus the embedding and text context every
/// block reads.
pub(crate) struct Fwd<'a> {
    pub ctx: Ctx<'a>,
    /// silu(emb) [B, 4mc]: every ResBlock's emb_layers starts with a SiLU of the same emb.
    pub emb_silu: ValueId,
    /// Text tokens [B, E, S, 1] (for encoder_kv) and the key mask repeated per frame [B*F, S].
    pub text: Option<(ValueId, Option<ValueId>)>,
}

impl<'a> std::ops::Deref for Fwd<'a> {
    type Target = Ctx<'a>;
    fn deref(&self) -> &Ctx<'a> {
        &self.ctx
    }
}

impl<'a> std::ops::DerefMut for Fwd<'a> {
    fn deref_mut(&mut self) -> &mut Ctx<'a> {
        &mut self.ctx
    }
}

/// GroupNorm32 with optional fused SiLU; `clip` = statistics over all frames of a clip, else
/// per frame.
pub(crate) fn norm(
    f: &mut Ctx,
    n: &GroupNorm,
    x: ValueId,
    clip: bool,
    silu: bool,
) -> Result<ValueId> {
    let mode = if clip {
        GroupNormMode::Clip {
            frames: f.g.desc(x).shape[1],
        }
    } else {
        GroupNormMode::PerFrame
    };
    n.forward_mode(f, x, mode, silu)
}

/// The UNet's GroupNorm32 `prefix` over `c` channels.
pub(crate) fn load_norm(
    l: &Loader,
    prefix: &str,
    c: usize,
    cfg: &super::UNetConfig,
) -> Result<GroupNorm> {
    GroupNorm::load(l, prefix, cfg.norm_groups, c, cfg.norm_eps)
}

/// ADM ResBlock: GN -> SiLU -> conv3; + emb (added, or scale-shift); GN -> SiLU -> conv3; + skip.
pub(crate) struct ResBlock {
    in_norm: GroupNorm,
    in_conv: VideoConv,
    emb: Linear,
    out_norm: GroupNorm,
    out_conv: VideoConv,
    skip: Option<Conv2d>,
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
            Linear::load(l, &emb_key, emb_ch, 2 * out)?
        } else {
            // h + emb == conv(x) + (conv bias + emb): the embedding becomes the in conv's
            // per-clip bias, so no separate broadcast add runs.
            let conv_bias = VideoConv::last_bias(l, &in_key, out, 3, tc)?;
            let cfg = ConvCfg::packed(1);
            Linear::load_with(l, &emb_key, emb_ch, out, cfg, Some(&conv_bias))?
        };
        Ok(ResBlock {
            in_norm: load_norm(l, &format!("{p}.in_layers.0"), ch, cfg)?,
            in_conv: VideoConv::load(l, &in_key, ch, out, 3, 1, tc)?,
            emb,
            out_norm: load_norm(l, &format!("{p}.out_layers.0"), out, cfg)?,
            out_conv: VideoConv::load(l, &format!("{p}.out_layers.3"), out, out, 3, 1, tc)?,
            // AVDC's k=1 skip has no temporal part, hence a plain conv whatever the config.
            skip: if ch == out {
                None
            } else {
                let name = format!("{p}.skip_connection");
                let key = if tc {
                    format!("{name}.spatial_conv")
                } else {
                    name.clone()
                };
                Some(Conv2d::load(l, &key, ch, out, 1, ConvCfg::packed(1))?.named(name))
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
        let h = norm(f, &self.in_norm, xin, true, true)?;
        let emb_silu = f.emb_silu;
        let e = self.emb.forward(f, emb_silu, UnaryKind::Identity, None)?;
        let h = if self.scale_shift {
            let h = self.in_conv.forward(f, h)?;
            let n = norm(f, &self.out_norm, h, true, false)?;
            let n = f.g.op(
                &format!("{p}.scale_shift"),
                ScaleShift { clip: true },
                &[n, e],
            )?;
            f.silu(&format!("{p}.out_layers.1"), n)?
        } else {
            // e already holds the in conv's bias (see `load`).
            let fused = Fused {
                bias: Some(e),
                ..Fused::default()
            };
            let h = self.in_conv.forward_fused(f, h, fused)?;
            norm(f, &self.out_norm, h, true, true)?
        };
        let skip = match &self.skip {
            None => xin,
            Some(c) => {
                let xf = f.frames_view(x)?;
                let sf = match x2 {
                    Some(s) => Some(f.frames_view(s)?),
                    None => None,
                };
                let fused = Fused {
                    x2: sf,
                    ..Fused::default()
                };
                let y = c.forward_fused(f, xf, fused)?;
                f.clip_view(y, b)?
            }
        };
        let fused = Fused {
            residual: Some(skip),
            ..Fused::default()
        };
        self.out_conv.forward_fused(f, h, fused)
    }
}

/// Spatial self-attention per frame (norm per frame), optional GLIDE text key/value prefix.
pub(crate) struct AttnBlock {
    norm: GroupNorm,
    qkv: Conv2d,
    encoder_kv: Option<Conv2d>,
    proj: Conv2d,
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
            let key = format!("{p}.encoder_kv");
            Some(Conv2d::load_conv1d_k1(
                l,
                &key,
                cfg.text_ctx_dim,
                2 * ch,
                Some(&rows),
            )?)
        } else {
            None
        };
        Ok(AttnBlock {
            norm: load_norm(l, &format!("{p}.norm"), ch, cfg)?,
            qkv: Conv2d::load_conv1d_k1(l, &format!("{p}.qkv"), ch, 3 * ch, None)?,
            encoder_kv,
            proj: Conv2d::load_conv1d_k1(l, &format!("{p}.proj_out"), ch, ch, None)?,
            heads,
            order: cfg.attention_order,
        })
    }

    pub fn forward(&self, f: &mut Fwd, p: &str, x: ValueId) -> Result<ValueId> {
        let s = f.g.desc(x).shape.clone();
        let (n, c, hw) = (s[0] * s[1], s[2], s[3] * s[4]);
        let xn = norm(f, &self.norm, x, false, false)?;
        let xf = f.frames_view(xn)?;
        // Token-major qkv lets attention load head rows as vectors: on lavapipe matmul +
        // attention took about half the time of conv + channel-first attention at 64 and 100
        // tokens, 15% less at 16. The matmul runs its vec4 kernels only when T (its M, read
        // transposed) is a multiple of 4; at T = 25 the conv pair was the faster. The packed
        // conv weight [C, 1, 1, 3C] is the matmul's [K, N] when 3C needs no padding.
        let token_major = hw.is_multiple_of(4) && self.qkv.cout.is_multiple_of(4);
        // ADM scales q and k by ch^-1/4 each: the default 1/sqrt(D) on the logits.
        let (qkv, op) = if token_major {
            let x3 = f.g.reshape(xf, [n, c, hw])?;
            let (qw, qb) = self.qkv.device_weights()?;
            let qb = qb.ok_or_else(|| Error::Invalid(format!("`{p}.qkv` needs a bias")))?;
            let w = f.constant(&format!("{p}.qkv.weight"), qw);
            let w = f.g.reshape(w, [c, self.qkv.cout])?;
            let b = f.constant(&format!("{p}.qkv.bias"), qb);
            let mm = Matmul {
                trans_a: true,
                bias: true,
                ..Matmul::default()
            };
            let qkv = f.g.op(&format!("{p}.qkv"), mm, &[x3, w, b])?;
            (qkv, Attention::adm_tokens(self.heads, self.order))
        } else {
            let qkv = self.qkv.forward(f, xf)?;
            let qkv = f.g.reshape(qkv, [n, 3 * c, hw])?;
            (qkv, Attention::adm(self.heads, self.order))
        };
        let mut inputs = AttentionInputs::fused(qkv);
        if let (Some(ekv), Some((tokens, mask))) = (&self.encoder_kv, f.text) {
            let kv = ekv.forward(f, tokens)?;
            let ts = f.g.desc(kv).shape.clone();
            let kv = f.g.reshape(kv, [ts[0], ts[1], ts[2]])?;
            let kv = f.repeat_frames(&format!("{p}.encoder_kv.frames"), kv, s[1])?;
            let kv = f.g.reshape(kv, [n, ts[1], ts[2]])?;
            inputs.encoder_kv = Some(kv);
            inputs.prefix_mask = mask;
        }
        let (op, inputs) = op.with_inputs(inputs)?;
        let a = f.g.op(&format!("{p}.attention"), op, &inputs)?;
        let a = f.g.reshape(a, [n, c, s[3], s[4]])?;
        let res = f.frames_view(x)?;
        let fused = Fused {
            residual: Some(res),
            ..Fused::default()
        };
        let y = self.proj.forward_fused(f, a, fused)?;
        f.clip_view(y, s[0])
    }
}

/// Self-attention over the frames at every pixel; GroupNorm over the whole clip.
pub(crate) struct TemporalAttnBlock {
    norm: GroupNorm,
    /// q, k, v projections split out of the fused qkv rows, each head-major.
    qkv: [Conv2d; 3],
    proj: Conv2d,
    heads: usize,
}

impl TemporalAttnBlock {
    pub fn load(l: &Loader, p: &str, ch: usize, cfg: &super::UNetConfig) -> Result<Self> {
        let heads = ch / cfg.num_head_channels;
        let d = cfg.num_head_channels;
        let part = |i: usize| {
            let rows = part_rows(cfg.attention_order, heads, d, i, 3);
            let conv = Conv2d::load_conv1d_k1(l, &format!("{p}.qkv"), ch, 3 * ch, Some(&rows))?;
            Ok::<_, crate::error::Error>(conv.named(format!("{p}.qkv.{}", ["q", "k", "v"][i])))
        };
        Ok(TemporalAttnBlock {
            norm: load_norm(l, &format!("{p}.norm"), ch, cfg)?,
            qkv: [part(0)?, part(1)?, part(2)?],
            proj: Conv2d::load_conv1d_k1(l, &format!("{p}.proj_out"), ch, ch, None)?,
            heads,
        })
    }

    pub fn forward(&self, f: &mut Fwd, p: &str, x: ValueId) -> Result<ValueId> {
        let b = f.g.desc(x).shape[0];
        let xn = norm(f, &self.norm, x, true, false)?;
        let xf = f.frames_view(xn)?;
        let mut qkv = Vec::with_capacity(3);
        for c in &self.qkv {
            let y = c.forward(f, xf)?;
            qkv.push(f.clip_view(y, b)?);
        }
        let a = f.g.op(
            &format!("{p}.attention"),
            Attention::temporal(self.heads),
            &qkv,
        )?;
        let af = f.frames_view(a)?;
        let res = f.frames_view(x)?;
        let fused = Fused {
            residual: Some(res),
            ..Fused::default()
        };
        let y = self.proj.forward_fused(f, af, fused)?;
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
            Layer::Conv(c) => {
                let fused = Fused {
                    x2: skip,
                    ..Fused::default()
                };
                c.forward_fused(f, x, fused)
            }
            Layer::Res(r) => r.forward(f, p, x, skip),
            Layer::Attn(a) => a.forward(f, p, x),
            Layer::TemporalAttn(a) => a.forward(f, p, x),
            Layer::Down(c) => c.forward(f, x),
            Layer::Up(c) => {
                let b = f.g.desc(x).shape[0];
                let xf = f.frames_view(x)?;
                let u = f.g.op(&format!("{p}.upsample"), Upsample2x, &[xf])?;
                let u = f.clip_view(u, b)?;
                c.forward(f, u)
            }
        }
    }
}
