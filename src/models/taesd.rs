//! TAESD-style preview decoder (`TAESDDecoder` in `python/ardup_ref/vae.py`; diffusers
//! `AutoencoderTiny` decoder names `decoder.layers.{i}.*`).
//!
//! Input `latent`: a *scaled* SD latent [N, 4, h, w] (the same tensor the KL decoder takes).
//! Output `image`: [N, 3, h*2^u, w*2^u] in about [0, 1] (not clamped).
//! Layers: 0 soft clamp tanh(x/3)*3, 1 conv L->c, 2 ReLU, then per stage `blocks_per_stage`
//! Blocks, nearest x2 and a conv without bias; then a Block and the final conv c->3.

use serde_json::Value;

use super::net::{Act, ConvSpec, Net, Tensors, UploadCache, WeightMode};
use super::vae::{check_spec, nchw, read_spec, IMAGE, LATENT};
use super::weights::{Mapped, WeightFile};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::ops::elementwise::UnaryKind;
use crate::tensor::{DType, HostTensor};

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
        let mut net = Net::new(
            gpu,
            self.dtype,
            &self.weights,
            WeightMode::Upload(&self.cache),
            SPLIT_DIVISOR,
            None,
        );
        let mut x = net.input(LATENT, n, self.cfg.latent_channels, h, w)?;
        for (i, layer) in self.cfg.layers() {
            let p = format!("decoder.layers.{i}");
            x = self.layer(&mut net, &p, layer, &x)?;
            if taps && [0, 2, 3].contains(&i) {
                net.output(&format!("inner.{p}"), &x)?;
            }
        }
        net.output(IMAGE, &x)?;
        Ok(net.g)
    }

    fn layer(&self, net: &mut Net, p: &str, layer: Layer, x: &Act) -> Result<Act> {
        let relu = UnaryKind::Relu;
        match layer {
            // tanh(x/3)*3 = 6 sigmoid(2x/3) - 3 (the elementwise family has sigmoid, not tanh).
            Layer::Clamp => {
                let t = net.unary(
                    &format!("{p}.in"),
                    x,
                    UnaryKind::Affine {
                        alpha: 2.0 / 3.0,
                        beta: 0.0,
                    },
                )?;
                let t = net.unary(&format!("{p}.sigmoid"), &t, UnaryKind::Sigmoid)?;
                net.unary(
                    p,
                    &t,
                    UnaryKind::Affine {
                        alpha: 6.0,
                        beta: -3.0,
                    },
                )
            }
            Layer::ConvIn => {
                let cw = net.conv_w(p, true)?;
                // Layer 2's ReLU is fused here; the tap of layer 1 alone is not needed.
                net.conv(p, x, &cw, ConvSpec::same(3).act(relu), None)
            }
            Layer::Relu => Ok(x.clone()),
            Layer::Block => {
                let mut h = x.clone();
                for (j, act) in [(0, relu), (2, relu), (4, UnaryKind::Identity)] {
                    let q = format!("{p}.conv.{j}");
                    let cw = net.conv_w(&q, true)?;
                    let res = (j == 4).then_some(x);
                    h = net.conv(&q, &h, &cw, ConvSpec::same(3).act(act), res)?;
                }
                net.unary(&format!("{p}.fuse"), &h, relu)
            }
            Layer::Upsample => net.upsample(p, x),
            Layer::ConvNoBias => {
                let cw = net.conv_w(p, false)?;
                net.conv(p, x, &cw, ConvSpec::same(3), None)
            }
            Layer::ConvOut => {
                let cw = net.conv_w(p, true)?;
                net.conv(p, x, &cw, ConvSpec::same(3), None)
            }
        }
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
