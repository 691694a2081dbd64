//! Config-driven ADM/AVDC latent UNet (`python/ardup_ref/unet.py`): the active-region generator
//! psi (F = 1) and the video planner phi (F = 6).
//!
//! [`UNet::from_tensors`] reads PyTorch state_dict tensors once, re-tiles them for the kernels
//! (conv weights packed, linears as 1x1 convs, fused qkv rows split or reordered into the head
//! layout the attention kernel reads) and uploads them; [`UNet::forward`] appends one evaluation
//! to a [`Graph`] for the given input shapes, so a sampler can unroll many evaluations that
//! share the uploaded weights.
//!
//! Inputs of a forward, all in the graph's storage dtype except `t` (f32):
//! `x` [B, F, Cx, H, W], optionally `x_cond` [B, F, Cc, H, W] (channel-concatenated after x by
//! the input conv, without materialising the concat; Cx + Cc = in_channels), `t` [B] (the
//! embedding uses `t_scale * t`, so a sampler can pass ones and put the step in the node
//! params), `text_emb` [B, text_emb_dim], and a [`TextContext`] from [`UNet::text_context`].

mod config;
mod layers;

pub use config::UNetConfig;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::nn::{Ctx, GroupNorm, Linear, Loader, Source, VideoConv};
use crate::ops::elementwise::{Binary, BinaryKind, UnaryKind};
use crate::ops::tensor::{Permute, TimestepEmbedding};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};
use crate::weights::WeightFile;
use layers::{load_norm, norm, AttnBlock, Fwd, Layer, ResBlock, TemporalAttnBlock};

/// Text token states prepared once per graph for every attention block's encoder_kv.
#[derive(Debug, Clone, Copy)]
pub struct TextContext {
    /// Tokens [B, E, S, 1] (channel-first, as the 1x1 conv reads them).
    tokens: ValueId,
    /// Key mask [B*F, S] (1 = keep), repeated per frame.
    mask: Option<ValueId>,
}

/// What one forward reads.
#[derive(Debug, Clone, Copy)]
pub struct UNetInputs {
    pub x: ValueId,
    pub x_cond: Option<ValueId>,
    pub t: ValueId,
    pub t_scale: f32,
    pub text_emb: Option<ValueId>,
    pub text: Option<TextContext>,
}

struct Seq {
    name: String,
    layers: Vec<Layer>,
}

/// A loaded UNet: config plus uploaded, re-tiled weights.
pub struct UNet {
    pub cfg: UNetConfig,
    pub dtype: DType,
    time_embed: [Linear; 2],
    text_proj: Option<Linear>,
    input_blocks: Vec<Seq>,
    middle_block: Seq,
    output_blocks: Vec<Seq>,
    out_norm: GroupNorm,
    out_conv: VideoConv,
}

impl std::fmt::Debug for UNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "UNet({:?}, {})", self.cfg, self.dtype.name())
    }
}

fn attn_layers(
    l: &Loader,
    p: &str,
    first: usize,
    ch: usize,
    cfg: &UNetConfig,
) -> Result<Vec<Layer>> {
    let mut layers = vec![Layer::Attn(Box::new(AttnBlock::load(
        l,
        &format!("{p}.{first}"),
        ch,
        cfg,
    )?))];
    if cfg.temporal_attention {
        let q = format!("{p}.{}", first + 1);
        layers.push(Layer::TemporalAttn(Box::new(TemporalAttnBlock::load(
            l, &q, ch, cfg,
        )?)));
    }
    Ok(layers)
}

impl UNet {
    /// Builds the network from `cfg` and a tensor source keyed by state_dict name (a weight
    /// file's `tensor`), uploading in storage dtype `dtype`.
    pub fn from_tensors(
        gpu: &Gpu,
        cfg: UNetConfig,
        dtype: DType,
        get: &dyn Fn(&str) -> Result<HostTensor>,
    ) -> Result<UNet> {
        Self::build(gpu, cfg, dtype, Source::Fn(get))
    }

    /// A network of `cfg` with random weights (seeded), for timing configurations that have no
    /// checkpoint here (e.g. AVDC Bridge).
    pub fn random(gpu: &Gpu, cfg: UNetConfig, dtype: DType, seed: u64) -> Result<UNet> {
        Self::build(gpu, cfg, dtype, Source::Random(seed))
    }

    /// Loads an `adm_unet` weight file: config from its metadata, every tensor checked (all
    /// missing, misshapen and unexpected keys are reported together).
    pub fn load(gpu: &Gpu, file: &WeightFile, dtype: DType) -> Result<UNet> {
        file.require_arch(&["adm_unet"])?;
        let cfg = UNetConfig::from_json(file.config()?.value())?;
        Self::build(gpu, cfg, dtype, Source::File(file))
    }

    fn build(gpu: &Gpu, cfg: UNetConfig, dtype: DType, source: Source) -> Result<UNet> {
        cfg.validate()?;
        let l = Loader::new(gpu, dtype, source);
        let unet = Self::build_layers(&l, cfg, dtype)?;
        l.finish("unet")?;
        Ok(unet)
    }

    fn build_layers(l: &Loader, cfg: UNetConfig, dtype: DType) -> Result<UNet> {
        let mc = cfg.model_channels;
        let emb_ch = cfg.emb_channels();
        let tc = cfg.temporal_conv;
        let time_embed = [
            Linear::load(l, "time_embed.0", mc, emb_ch)?,
            Linear::load(l, "time_embed.2", emb_ch, emb_ch)?,
        ];
        let text_proj = match cfg.text_emb_dim {
            0 => None,
            d => Some(Linear::load(l, "text_proj", d, emb_ch)?),
        };

        let mut ch = mc * cfg.channel_mult[0];
        let conv_in = VideoConv::load(l, "input_blocks.0.0", cfg.in_channels, ch, 3, 1, tc)?;
        let mut input_blocks = vec![Seq {
            name: "input_blocks.0".into(),
            layers: vec![Layer::Conv(conv_in)],
        }];
        let mut skip_chs = vec![ch];
        let mut ds = 1;
        for (level, &mult) in cfg.channel_mult.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                let p = format!("input_blocks.{}", input_blocks.len());
                let mut layers = vec![Layer::Res(Box::new(ResBlock::load(
                    l,
                    &format!("{p}.0"),
                    ch,
                    emb_ch,
                    mult * mc,
                    &cfg,
                )?))];
                ch = mult * mc;
                if cfg.attention_ds.contains(&ds) {
                    layers.extend(attn_layers(l, &p, 1, ch, &cfg)?);
                }
                input_blocks.push(Seq { name: p, layers });
                skip_chs.push(ch);
            }
            if level != cfg.channel_mult.len() - 1 {
                let p = format!("input_blocks.{}", input_blocks.len());
                let down = VideoConv::load(l, &format!("{p}.0.op"), ch, ch, 3, 2, tc)?;
                input_blocks.push(Seq {
                    name: p,
                    layers: vec![Layer::Down(down)],
                });
                skip_chs.push(ch);
                ds *= 2;
            }
        }

        let mut middle = vec![Layer::Res(Box::new(ResBlock::load(
            l,
            "middle_block.0",
            ch,
            emb_ch,
            ch,
            &cfg,
        )?))];
        middle.extend(attn_layers(l, "middle_block", 1, ch, &cfg)?);
        let last = middle.len();
        middle.push(Layer::Res(Box::new(ResBlock::load(
            l,
            &format!("middle_block.{last}"),
            ch,
            emb_ch,
            ch,
            &cfg,
        )?)));
        let middle_block = Seq {
            name: "middle_block".into(),
            layers: middle,
        };

        let mut output_blocks = Vec::new();
        for (level, &mult) in cfg.channel_mult.iter().enumerate().rev() {
            for i in 0..=cfg.num_res_blocks {
                let p = format!("output_blocks.{}", output_blocks.len());
                let skip = skip_chs
                    .pop()
                    .ok_or_else(|| Error::Invalid("unet: skip stack underflow".into()))?;
                let out = mc * mult;
                let mut layers = vec![Layer::Res(Box::new(ResBlock::load(
                    l,
                    &format!("{p}.0"),
                    ch + skip,
                    emb_ch,
                    out,
                    &cfg,
                )?))];
                ch = out;
                if cfg.attention_ds.contains(&ds) {
                    layers.extend(attn_layers(l, &p, 1, ch, &cfg)?);
                }
                if level > 0 && i == cfg.num_res_blocks {
                    let q = format!("{p}.{}.conv", layers.len());
                    layers.push(Layer::Up(VideoConv::load(l, &q, ch, ch, 3, 1, tc)?));
                    ds /= 2;
                }
                output_blocks.push(Seq { name: p, layers });
            }
        }
        let out_norm = load_norm(l, "out.0", ch, &cfg)?;
        let out_conv = VideoConv::load(l, "out.2", ch, cfg.out_channels, 3, 1, tc)?;
        Ok(UNet {
            cfg,
            dtype,
            time_embed,
            text_proj,
            input_blocks,
            middle_block,
            output_blocks,
            out_norm,
            out_conv,
        })
    }

    /// Prepares text token states `tokens` [B, S, E] and an optional key mask [B, S] for the
    /// encoder_kv prefix (once per graph; every forward of the graph reuses them).
    pub fn text_context(
        &self,
        gpu: &Gpu,
        g: &mut Graph,
        tokens: ValueId,
        mask: Option<ValueId>,
    ) -> Result<TextContext> {
        let s = g.desc(tokens).shape.clone();
        if self.cfg.text_ctx_dim == 0 || s.len() != 3 || s[2] != self.cfg.text_ctx_dim {
            return Err(Error::shape(
                "unet",
                format!(
                    "text tokens: expected [B, S, {}] for a UNet with text_ctx_dim {}, found {s:?}",
                    self.cfg.text_ctx_dim, self.cfg.text_ctx_dim
                ),
            ));
        }
        let t = g.op(
            "text_tokens.nc",
            Permute {
                perm: vec![0, 2, 1],
            },
            &[tokens],
        )?;
        let tokens = g.reshape(t, [s[0], s[2], s[1], 1])?;
        let mask = match mask {
            None => None,
            Some(m) => {
                let ms = g.desc(m).shape.clone();
                if ms != [s[0], s[1]] {
                    return Err(Error::shape(
                        "unet",
                        format!("text mask: expected [{}, {}], found {ms:?}", s[0], s[1]),
                    ));
                }
                // Each frame is its own attention batch, so the mask is repeated per frame.
                let zeros = Tensor::zeros(
                    gpu,
                    TensorDesc::new([1, self.cfg.frames, 1], g.desc(m).dtype),
                )?;
                let z = g.constant("text_mask.zeros", zeros);
                let m3 = g.reshape(m, [s[0], 1, s[1]])?;
                let r = g.op("text_mask.frames", Binary(BinaryKind::Add), &[m3, z])?;
                Some(g.reshape(r, [s[0] * self.cfg.frames, s[1]])?)
            }
        };
        Ok(TextContext { tokens, mask })
    }

    fn check_inputs(&self, g: &Graph, i: &UNetInputs) -> Result<(usize, usize)> {
        let xs = g.desc(i.x).shape.clone();
        let cc = match i.x_cond {
            Some(c) => {
                let cs = &g.desc(c).shape;
                if cs.len() != 5 || cs[..2] != xs[..2] || cs[3..] != xs[3..] {
                    return Err(Error::shape(
                        "unet",
                        format!("x_cond must be [B, F, Cc, H, W] like x {xs:?}, found {cs:?}"),
                    ));
                }
                cs[2]
            }
            None => 0,
        };
        let f = self.cfg.downsample_factor();
        let ok = xs.len() == 5
            && xs[1] == self.cfg.frames
            && xs[2] + cc == self.cfg.in_channels
            && xs[3].is_multiple_of(f)
            && xs[4].is_multiple_of(f);
        if !ok {
            return Err(Error::shape(
                "unet",
                format!(
                    "x (+ x_cond): expected [B, {}, {} channels, H, W] with H and W multiples of {f}, found {xs:?} + {cc} channels",
                    self.cfg.frames, self.cfg.in_channels
                ),
            ));
        }
        if g.desc(i.t).shape != [xs[0]] {
            return Err(Error::shape(
                "unet",
                format!("t: expected [{}], found {:?}", xs[0], g.desc(i.t).shape),
            ));
        }
        match (i.text_emb, self.cfg.text_emb_dim) {
            (Some(e), d) if g.desc(e).shape != [xs[0], d] => {
                return Err(Error::shape(
                    "unet",
                    format!(
                        "text_emb: expected [{}, {d}], found {:?}",
                        xs[0],
                        g.desc(e).shape
                    ),
                ));
            }
            _ => {}
        }
        Ok((xs[0], xs[1]))
    }

    /// Timestep MLP plus the projected pooled text vector: what every ResBlock receives.
    fn embed(&self, f: &mut Fwd, i: &UNetInputs) -> Result<ValueId> {
        let te = TimestepEmbedding {
            scale: i.t_scale,
            dtype: self.dtype,
            ..TimestepEmbedding::adm(self.cfg.model_channels)
        };
        let temb = f.g.op("timestep_embedding", te, &[i.t])?;
        let h = self.time_embed[0].forward(f, temb, UnaryKind::Silu, None)?;
        let time = self.time_embed[1].forward(f, h, UnaryKind::Identity, None)?;
        f.tap("time_embed", time);
        let emb = match (&self.text_proj, i.text_emb) {
            (Some(tp), Some(text)) => {
                let te = tp.forward(f, text, UnaryKind::Identity, None)?;
                f.add("emb", time, te)?
            }
            _ => time,
        };
        f.tap("emb", emb);
        Ok(emb)
    }

    /// Appends one evaluation; returns the output [B, F, out_channels, H, W]. `taps`, if given,
    /// receives the fixture's inner activations by module path.
    pub fn forward(
        &self,
        gpu: &Gpu,
        g: &mut Graph,
        inputs: UNetInputs,
        taps: Option<&mut Vec<(String, ValueId)>>,
    ) -> Result<ValueId> {
        self.check_inputs(g, &inputs)?;
        let emb_silu_placeholder = inputs.x;
        let mut f = Fwd {
            ctx: Ctx {
                taps,
                ..Ctx::new(g, Some(gpu), self.dtype)
            },
            emb_silu: emb_silu_placeholder,
            text: inputs.text.map(|t| (t.tokens, t.mask)),
        };
        let emb = self.embed(&mut f, &inputs)?;
        f.emb_silu = f.silu("emb.silu", emb)?;

        let mut hs = Vec::with_capacity(self.input_blocks.len());
        let mut h = inputs.x;
        for (bi, seq) in self.input_blocks.iter().enumerate() {
            let cond = if bi == 0 { inputs.x_cond } else { None };
            h = run_seq(&mut f, seq, h, cond)?;
            hs.push(h);
        }
        h = run_seq(&mut f, &self.middle_block, h, None)?;
        for seq in &self.output_blocks {
            let skip = hs
                .pop()
                .ok_or_else(|| Error::Graph("unet: skip stack underflow".into()))?;
            h = run_seq(&mut f, seq, h, Some(skip))?;
        }
        let h = norm(&mut f, &self.out_norm, h, true, true)?;
        self.out_conv.forward(&mut f, h)
    }
}

/// One TimestepEmbedSequential; `skip` goes to its first layer (concat or input condition).
fn run_seq(f: &mut Fwd, seq: &Seq, x: ValueId, skip: Option<ValueId>) -> Result<ValueId> {
    let mut h = x;
    for (li, layer) in seq.layers.iter().enumerate() {
        let p = format!("{}.{li}", seq.name);
        h = layer.forward(f, &p, h, if li == 0 { skip } else { None })?;
        if matches!(layer, Layer::Attn(_)) {
            f.tap(&p, h);
        }
    }
    f.tap(&seq.name, h);
    Ok(h)
}
