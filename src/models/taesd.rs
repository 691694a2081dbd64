//! TAESD-style preview decoder (`TAESDDecoder` in `python/ardup_ref/vae.py`; diffusers
//! `AutoencoderTiny` decoder names `decoder.layers.{i}.*`).
//!
//! Input `latent`: a *scaled* SD latent [N, 4, h, w] (the same tensor the KL decoder takes).
//! Output `image`: [N, 3, h*2^u, w*2^u] in about [0, 1] (not clamped).
//! Layers: 0 soft clamp tanh(x/3)*3, 1 conv L->c, 2 ReLU, then per stage `blocks_per_stage`
//! Blocks, nearest x2 and a conv without bias; then a Block and the final conv c->3.

use serde_json::Value;

use super::vae::{check_spec, nchw, read_spec, IMAGE, LATENT};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::nn::{Act, Chunking, Conv2d, ConvCfg, Ctx, Loader, Source, UploadCache, WeightMode};
use crate::ops::elementwise::UnaryKind;
use crate::tensor::{DType, HostTensor};
use crate::weights::{Mapped, Tensors, WeightFile};

/// Chunk counts must divide this; TAESD has no group norm, so any split on 4-channel
/// boundaries is exact, and 16 is enough for 64 channels at 2048x2048 in f32.
const SPLIT_DIVISOR: usize = 16;

#[derive(Debug, Clone, PartialEq)]
pub struct TaesdConfig {
    pub latent_channels: usize,
    pub out_channels: usize,
    pub channels: usize,
    /// log2 of the upsampling factor (3 for the original SD TAESD).
    pub num_upsamples: usize,
    pub blocks_per_stage: usize,
}

impl TaesdConfig {
    /// madebyollin/taesd for SD 1.x (f=8).
    pub fn sd() -> Self {
        TaesdConfig {
            latent_channels: 4,
            out_channels: 3,
            channels: 64,
            num_upsamples: 3,
            blocks_per_stage: 3,
        }
    }

    pub fn from_json(v: &Value) -> Result<Self> {
        let d = Self::sd();
        let get = |k: &str, def: usize| -> Result<usize> {
            match v.get(k) {
                None => Ok(def),
                Some(x) => x.as_u64().map(|u| u as usize).ok_or_else(|| {
                    Error::Invalid(format!("taesd config `{k}`: expected an integer"))
                }),
            }
        };
        let cfg = TaesdConfig {
            latent_channels: get("latent_channels", d.latent_channels)?,
            out_channels: get("out_channels", d.out_channels)?,
            channels: get("channels", d.channels)?,
            num_upsamples: get("num_upsamples", d.num_upsamples)?,
            blocks_per_stage: get("blocks_per_stage", d.blocks_per_stage)?,
        };
        if cfg.channels == 0 || cfg.latent_channels == 0 || cfg.out_channels == 0 {
            return Err(Error::Invalid(
                "taesd config: channel counts must be non-zero".into(),
            ));
        }
        Ok(cfg)
    }

    pub fn factor(&self) -> usize {
        1 << self.num_upsamples
    }

    /// (layer index, what it is), in order.
    fn layers(&self) -> Vec<(usize, Layer)> {
        let mut l = vec![Layer::Clamp, Layer::ConvIn, Layer::Relu];
        for _ in 0..self.num_upsamples {
            l.extend(std::iter::repeat_n(Layer::Block, self.blocks_per_stage));
            l.push(Layer::Upsample);
            l.push(Layer::ConvNoBias);
        }
        l.push(Layer::Block);
        l.push(Layer::ConvOut);
        l.into_iter().enumerate().collect()
    }

    pub fn spec(&self) -> Vec<(String, Vec<usize>)> {
        let c = self.channels;
        let mut s = Vec::new();
        let mut conv = |p: String, o: usize, i: usize, bias: bool| {
            s.push((format!("{p}.weight"), vec![o, i, 3, 3]));
            if bias {
                s.push((format!("{p}.bias"), vec![o]));
            }
        };
        for (i, layer) in self.layers() {
            let p = format!("decoder.layers.{i}");
            match layer {
                Layer::ConvIn => conv(p, c, self.latent_channels, true),
                Layer::ConvNoBias => conv(p, c, c, false),
                Layer::ConvOut => conv(p, self.out_channels, c, true),
                Layer::Block => {
                    for j in [0, 2, 4] {
                        conv(format!("{p}.conv.{j}"), c, c, true);
                    }
                }
                Layer::Clamp | Layer::Relu | Layer::Upsample => {}
            }
        }
        s
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layer {
    Clamp,
    ConvIn,
    Relu,
    Block,
    Upsample,
    ConvNoBias,
    ConvOut,
}

/// TAESD's `Block`: conv -> ReLU -> conv -> ReLU -> conv, + x, then ReLU.
struct Block {
    prefix: String,
    conv: [Conv2d; 3],
}

impl Block {
    fn load(l: &Loader, p: &str, c: usize) -> Result<Self> {
        let conv = |j: usize, act: UnaryKind| {
            Conv2d::load(l, &format!("{p}.conv.{j}"), c, c, 3, ConvCfg::packed(1))
                .map(|cv| cv.with_act(act))
        };
        Ok(Block {
            prefix: p.to_string(),
            conv: [
                conv(0, UnaryKind::Relu)?,
                conv(2, UnaryKind::Relu)?,
                conv(4, UnaryKind::Identity)?,
            ],
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        let h = self.conv[0].forward_chunks(ctx, x)?;
        let h = self.conv[1].forward_chunks(ctx, &h)?;
        let h = self.conv[2].forward_chunks_residual(ctx, &h, Some(x))?;
        ctx.unary_act(&format!("{}.fuse", self.prefix), &h, UnaryKind::Relu)
    }
}

/// One entry of `decoder.layers` (an `nn.Sequential`).
enum Module {
    /// tanh(x/3)*3.
    Clamp,
    Conv(Box<Conv2d>),
    /// Fused into the conv before it.
    Relu,
    Block(Box<Block>),
    Upsample,
}

/// `AutoencoderTiny.decoder.layers` as loaded.
struct TaesdDecoder {
    layers: Vec<(String, Module)>,
}

impl TaesdDecoder {
    fn load(l: &Loader, cfg: &TaesdConfig) -> Result<Self> {
        let c = cfg.channels;
        let layers = cfg
            .layers()
            .into_iter()
            .map(|(i, layer)| {
                let p = format!("decoder.layers.{i}");
                let conv = |cin, cout, conv_cfg, act| -> Result<Module> {
                    let conv = Conv2d::load(l, &p, cin, cout, 3, conv_cfg)?.with_act(act);
                    Ok(Module::Conv(Box::new(conv)))
                };
                let (packed, id) = (ConvCfg::packed(1), UnaryKind::Identity);
                let m = match layer {
                    Layer::Clamp => Module::Clamp,
                    // Layer 2's ReLU is fused here; the tap of layer 1 alone is not needed.
                    Layer::ConvIn => conv(cfg.latent_channels, c, packed, UnaryKind::Relu)?,
                    Layer::Relu => Module::Relu,
                    Layer::Block => Module::Block(Box::new(Block::load(l, &p, c)?)),
                    Layer::Upsample => Module::Upsample,
                    Layer::ConvNoBias => conv(c, c, packed.without_bias(), id)?,
                    Layer::ConvOut => conv(c, cfg.out_channels, packed, id)?,
                };
                Ok((p, m))
            })
            .collect::<Result<_>>()?;
        Ok(TaesdDecoder { layers })
    }

    fn forward(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        let mut x = x.clone();
        for (i, (p, m)) in self.layers.iter().enumerate() {
            x = match m {
                // tanh(x/3)*3 = 6 sigmoid(2x/3) - 3 (the elementwise family has sigmoid, not tanh).
                Module::Clamp => {
                    let t = ctx.unary_act(
                        &format!("{p}.in"),
                        &x,
                        UnaryKind::Affine {
                            alpha: 2.0 / 3.0,
                            beta: 0.0,
                        },
                    )?;
                    let t = ctx.unary_act(&format!("{p}.sigmoid"), &t, UnaryKind::Sigmoid)?;
                    ctx.unary_act(
                        p,
                        &t,
                        UnaryKind::Affine {
                            alpha: 6.0,
                            beta: -3.0,
                        },
                    )?
                }
                Module::Conv(conv) => conv.forward_chunks(ctx, &x)?,
                Module::Relu => x,
                Module::Block(b) => b.forward(ctx, &x)?,
                Module::Upsample => ctx.upsample2x(p, &x)?,
            };
            if [0, 2, 3].contains(&i) {
                ctx.tap_act(p, &x)?;
            }
        }
        Ok(x)
    }
}

pub struct Taesd {
    pub cfg: TaesdConfig,
    pub dtype: DType,
    weights: Tensors,
    cache: UploadCache,
}

impl std::fmt::Debug for Taesd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Taesd({:?}, {:?})", self.cfg, self.dtype)
    }
}

impl Taesd {
    /// `weights` under `decoder.layers.*` names; every problem is listed at once. A bare
    /// madebyollin `taesd_decoder` state dict (`1.weight`, `3.conv.0.weight`, ...) is accepted
    /// by prefixing `decoder.layers.`.
    pub fn new(cfg: TaesdConfig, weights: Tensors, dtype: DType) -> Result<Self> {
        let weights = weights
            .into_iter()
            .map(|(k, t)| {
                let bare = k
                    .split('.')
                    .next()
                    .is_some_and(|h| h.parse::<usize>().is_ok());
                (
                    if bare {
                        format!("decoder.layers.{k}")
                    } else {
                        k
                    },
                    t,
                )
            })
            .collect();
        check_spec("taesd", &cfg.spec(), &weights)?;
        Ok(Taesd {
            cfg,
            dtype,
            weights,
            cache: UploadCache::default(),
        })
    }

    /// Opens a TAESD decoder weight file (`arch` `taesd_decoder` with its config, or a file
    /// without a config, read as the SD TAESD).
    pub fn open(path: impl AsRef<std::path::Path>, dtype: DType) -> Result<Self> {
        let wf = WeightFile::open(path)?;
        let cfg = match &wf.meta().config {
            Some(_) => {
                wf.require_arch(&["taesd_decoder"])?;
                TaesdConfig::from_json(wf.config()?.value())?
            }
            None => TaesdConfig::sd(),
        };
        let bare = |k: &str| match k.split('.').next().map(str::parse::<usize>) {
            Some(Ok(_)) => Mapped::Rename {
                key: format!("decoder.layers.{k}"),
                squeeze_1x1: false,
            },
            _ => Mapped::Keep,
        };
        let wf = wf.remap(&bare)?;
        let weights = read_spec(&wf, &cfg.spec(), "taesd")?;
        Taesd::new(cfg, weights, dtype)
    }

    /// The decoder graph for `n` latents of `h` x `w`; `taps` adds `inner.decoder.layers.{0,2,3}`.
    pub fn graph(&self, gpu: &Gpu, n: usize, h: usize, w: usize, taps: bool) -> Result<Graph> {
        let chunk = Chunking::new(gpu, SPLIT_DIVISOR, None, WeightMode::Upload(&self.cache));
        let decoder = TaesdDecoder::load(&Loader::host(Source::Map(&self.weights)), &self.cfg)?;
        let mut g = Graph::new();
        let mut tapped = Vec::new();
        let mut ctx = Ctx::chunked(&mut g, gpu, self.dtype, chunk);
        if taps {
            ctx.taps = Some(&mut tapped);
        }
        let x = ctx.input_act(LATENT, n, self.cfg.latent_channels, h, w)?;
        let x = decoder.forward(&mut ctx, &x)?;
        ctx.output_act(IMAGE, &x)?;
        Ok(g)
    }

    pub fn decoder(&self, gpu: &Gpu, n: usize, h: usize, w: usize) -> Result<Executable> {
        self.graph(gpu, n, h, w, false)?.compile(gpu)
    }

    /// Scaled latent [N, 4, h, w] -> image in about [0, 1].
    pub fn decode(&self, gpu: &Gpu, latent: &HostTensor) -> Result<HostTensor> {
        let [n, _, h, w] = nchw("taesd decode: latent", &latent.shape)?;
        let exec = self.decoder(gpu, n, h, w)?;
        exec.set_input(gpu, LATENT, latent)?;
        exec.run(gpu)?;
        exec.output(IMAGE)?.download(gpu)
    }
}
