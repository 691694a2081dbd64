//! SD-family KL autoencoder (`python/ardup_ref/vae.py`, diffusers `AutoencoderKL` names).
//!
//! Conventions (also those of `ardup-gpu vae`):
//! - images are [N, 3, H, W] in [-1, 1];
//! - the encoder graph's input is `image`; its outputs are `latent` (posterior mean times
//!   `scaling_factor`, what the diffusion model sees), `mean` and `logvar` (clamped to
//!   [-30, 20] as diffusers does), [N, latent_channels, H/f, W/f] with f = 2^(levels-1);
//! - the decoder graph's input is `latent`, a *scaled* latent (divided by `scaling_factor`
//!   before `post_quant_conv`; the division is folded into that conv's weights), and its output
//!   `image`, not clamped.
//!
//! Keys are diffusers names; CompVis and pre-0.14 diffusers files are mapped onto them at load
//! (see [`canonical_key`]). The graph is built from `nn`'s layers, one struct per diffusers
//! module, loaded through a host loader and run by their chunked forwards, which hold
//! activations too large for one storage binding as channel chunks ([`crate::nn::Chunking`]), so
//! a 512x512 sd-vae-ft-mse encode and decode fit a 128 MiB limit.

use serde_json::Value;

use super::weights::{vae_canonical, vae_key_map};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::nn::{
    slice_rows, Act, Chunking, Conv2d, ConvCfg, Ctx, GroupNorm, Loader, Source, SpatialAttention,
    UploadCache, WeightMode,
};
use crate::ops::conv::Padding;
use crate::ops::elementwise::{BinaryKind, UnaryKind};
use crate::tensor::{DType, HostTensor};
use crate::weights::{Mapped, Tensors, WeightFile};

/// Graph input/output names.
pub const IMAGE: &str = "image";
pub const LATENT: &str = "latent";
pub const MEAN: &str = "mean";
pub const LOGVAR: &str = "logvar";

/// `VAEConfig` of the reference (the `config` JSON of the weight file's metadata).
#[derive(Debug, Clone, PartialEq)]
pub struct VaeConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub block_out_channels: Vec<usize>,
    /// Encoder resnets per level; the decoder has one more.
    pub layers_per_block: usize,
    pub latent_channels: usize,
    pub norm_num_groups: usize,
    pub norm_eps: f32,
    pub scaling_factor: f32,
    pub mid_block_add_attention: bool,
}

impl VaeConfig {
    /// stabilityai/sd-vae-ft-mse (models.md §4.2): f=8, 4 latent channels.
    pub fn sd_vae_ft_mse() -> Self {
        VaeConfig {
            in_channels: 3,
            out_channels: 3,
            block_out_channels: vec![128, 256, 512, 512],
            layers_per_block: 2,
            latent_channels: 4,
            norm_num_groups: 32,
            norm_eps: 1e-6,
            scaling_factor: 0.18215,
            mid_block_add_attention: true,
        }
    }

    /// Reads the exporter's config JSON (diffusers field names); absent fields take the
    /// reference's defaults, except `block_out_channels`, which must be present.
    pub fn from_json(v: &Value) -> Result<Self> {
        let bad =
            |k: &str, want: &str| Error::Invalid(format!("vae config `{k}`: expected {want}"));
        let d = Self::sd_vae_ft_mse();
        let usize_or = |k: &str, def: usize| -> Result<usize> {
            match v.get(k) {
                None => Ok(def),
                Some(x) => x
                    .as_u64()
                    .map(|u| u as usize)
                    .ok_or_else(|| bad(k, "an integer")),
            }
        };
        let f32_or = |k: &str, def: f32| -> Result<f32> {
            match v.get(k) {
                None => Ok(def),
                Some(x) => x
                    .as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| bad(k, "a number")),
            }
        };
        let boc = v
            .get("block_out_channels")
            .and_then(Value::as_array)
            .ok_or_else(|| bad("block_out_channels", "a list of integers"))?
            .iter()
            .map(|x| x.as_u64().map(|u| u as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| bad("block_out_channels", "a list of integers"))?;
        let cfg = VaeConfig {
            in_channels: usize_or("in_channels", d.in_channels)?,
            out_channels: usize_or("out_channels", d.out_channels)?,
            block_out_channels: boc,
            layers_per_block: usize_or("layers_per_block", d.layers_per_block)?,
            latent_channels: usize_or("latent_channels", d.latent_channels)?,
            norm_num_groups: usize_or("norm_num_groups", d.norm_num_groups)?,
            norm_eps: f32_or("norm_eps", d.norm_eps)?,
            scaling_factor: f32_or("scaling_factor", d.scaling_factor)?,
            mid_block_add_attention: match v.get("mid_block_add_attention") {
                None => true,
                Some(x) => x
                    .as_bool()
                    .ok_or_else(|| bad("mid_block_add_attention", "a bool"))?,
            },
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<()> {
        let g = self.norm_num_groups;
        if self.block_out_channels.is_empty()
            || g == 0
            || self
                .block_out_channels
                .iter()
                .any(|c| *c == 0 || c % g != 0)
        {
            return Err(Error::Invalid(format!(
                "vae config: block_out_channels {:?} must be non-empty multiples of norm_num_groups {g}",
                self.block_out_channels
            )));
        }
        if self.layers_per_block == 0 || self.latent_channels == 0 || self.scaling_factor == 0.0 {
            return Err(Error::Invalid(
                "vae config: layers_per_block, latent_channels and scaling_factor must be non-zero"
                    .into(),
            ));
        }
        Ok(())
    }

    /// diffusers' `AutoencoderKL` config (`config.json`) for these weights, whose keys already
    /// use diffusers' names: every level a `DownEncoderBlock2D` / `UpDecoderBlock2D`, SiLU,
    /// quant and post-quant convs. `sample_size` is the image side the VAE was trained at.
    pub fn diffusers_config(&self, sample_size: usize) -> Value {
        let levels = self.block_out_channels.len();
        serde_json::json!({
            "_class_name": "AutoencoderKL",
            "in_channels": self.in_channels,
            "out_channels": self.out_channels,
            "down_block_types": vec!["DownEncoderBlock2D"; levels],
            "up_block_types": vec!["UpDecoderBlock2D"; levels],
            "block_out_channels": self.block_out_channels,
            "layers_per_block": self.layers_per_block,
            "act_fn": "silu",
            "latent_channels": self.latent_channels,
            "norm_num_groups": self.norm_num_groups,
            "sample_size": sample_size,
            "scaling_factor": self.scaling_factor,
            "force_upcast": false,
            "use_quant_conv": true,
            "use_post_quant_conv": true,
            "mid_block_add_attention": self.mid_block_add_attention,
        })
    }

    /// Spatial downsampling factor f.
    pub fn factor(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }

    /// Every weight key with its PyTorch shape (diffusers names).
    pub fn spec(&self) -> Vec<(String, Vec<usize>)> {
        let mut s = Spec::default();
        let boc = &self.block_out_channels;
        let top = *boc.last().expect("validated");
        let lat = self.latent_channels;
        s.conv("encoder.conv_in", boc[0], self.in_channels, 3);
        let mut prev = boc[0];
        for (i, &c) in boc.iter().enumerate() {
            for j in 0..self.layers_per_block {
                s.resnet(
                    &format!("encoder.down_blocks.{i}.resnets.{j}"),
                    if j == 0 { prev } else { c },
                    c,
                );
            }
            if i + 1 < boc.len() {
                s.conv(
                    &format!("encoder.down_blocks.{i}.downsamplers.0.conv"),
                    c,
                    c,
                    3,
                );
            }
            prev = c;
        }
        s.mid("encoder.mid_block", top, self.mid_block_add_attention);
        s.norm("encoder.conv_norm_out", top);
        s.conv("encoder.conv_out", 2 * lat, top, 3);
        s.conv("quant_conv", 2 * lat, 2 * lat, 1);
        s.conv("post_quant_conv", lat, lat, 1);
        s.conv("decoder.conv_in", top, lat, 3);
        s.mid("decoder.mid_block", top, self.mid_block_add_attention);
        let mut prev = top;
        for (i, &c) in boc.iter().rev().enumerate() {
            for j in 0..=self.layers_per_block {
                s.resnet(
                    &format!("decoder.up_blocks.{i}.resnets.{j}"),
                    if j == 0 { prev } else { c },
                    c,
                );
            }
            if i + 1 < boc.len() {
                s.conv(&format!("decoder.up_blocks.{i}.upsamplers.0.conv"), c, c, 3);
            }
            prev = c;
        }
        s.norm("decoder.conv_norm_out", boc[0]);
        s.conv("decoder.conv_out", self.out_channels, boc[0], 3);
        s.0
    }
}

#[derive(Default)]
struct Spec(Vec<(String, Vec<usize>)>);

impl Spec {
    fn conv(&mut self, p: &str, o: usize, i: usize, k: usize) {
        self.0.push((format!("{p}.weight"), vec![o, i, k, k]));
        self.0.push((format!("{p}.bias"), vec![o]));
    }

    fn linear(&mut self, p: &str, o: usize, i: usize) {
        self.0.push((format!("{p}.weight"), vec![o, i]));
        self.0.push((format!("{p}.bias"), vec![o]));
    }

    fn norm(&mut self, p: &str, c: usize) {
        self.0.push((format!("{p}.weight"), vec![c]));
        self.0.push((format!("{p}.bias"), vec![c]));
    }

    fn resnet(&mut self, p: &str, cin: usize, cout: usize) {
        self.norm(&format!("{p}.norm1"), cin);
        self.conv(&format!("{p}.conv1"), cout, cin, 3);
        self.norm(&format!("{p}.norm2"), cout);
        self.conv(&format!("{p}.conv2"), cout, cout, 3);
        if cin != cout {
            self.conv(&format!("{p}.conv_shortcut"), cout, cin, 1);
        }
    }

    fn mid(&mut self, p: &str, c: usize, attention: bool) {
        self.resnet(&format!("{p}.resnets.0"), c, c);
        if attention {
            let a = format!("{p}.attentions.0");
            self.norm(&format!("{a}.group_norm"), c);
            for l in ["to_q", "to_k", "to_v", "to_out.0"] {
                self.linear(&format!("{a}.{l}"), c, c);
            }
        }
        self.resnet(&format!("{p}.resnets.1"), c, c);
    }
}

/// Checks `tensors` against `spec` with the [`Loader`]: one error lists every missing,
/// unexpected and misshapen key.
pub(crate) fn check_spec(
    what: &str,
    spec: &[(String, Vec<usize>)],
    tensors: &Tensors,
) -> Result<()> {
    let l = Loader::host(Source::Map(tensors));
    for (k, s) in spec {
        l.check(k, s)?;
    }
    l.finish(what)
}

/// Storage and limits for a loaded VAE.
#[derive(Debug, Clone, Copy)]
pub struct VaeOptions {
    /// Storage dtype of weights and activations (arithmetic is f32 either way).
    pub dtype: DType,
    /// Lowers the per-tensor byte limit below the adapter's (tests of the chunked path).
    pub max_binding_bytes: Option<u64>,
    /// Lowers the widest attention run as one head (tests of the wide-attention path, which
    /// sd-vae-ft-mse's 512 channels take).
    pub max_head_dim: Option<usize>,
}

impl Default for VaeOptions {
    fn default() -> Self {
        VaeOptions {
            dtype: DType::F32,
            max_binding_bytes: None,
            max_head_dim: None,
        }
    }
}

/// A loaded KL-VAE: host weights (checked), and weight slices uploaded on first use.
pub struct Vae {
    pub cfg: VaeConfig,
    pub opts: VaeOptions,
    weights: Tensors,
    cache: UploadCache,
}

impl std::fmt::Debug for Vae {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Vae({:?}, {:?})",
            self.cfg.block_out_channels, self.opts.dtype
        )
    }
}

/// Extras of a graph build: `taps` adds inner outputs named `inner.<state_dict prefix>`
/// (parity tests; they keep those activations alive); `dry` leaves weights as graph inputs
/// (planning against device limits without uploading anything).
#[derive(Debug, Clone, Copy, Default)]
pub struct Build {
    pub taps: bool,
    pub dry: bool,
}

/// Which half of the autoencoder a graph runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Half {
    Encoder,
    Decoder,
}

impl Vae {
    /// `weights` may use diffusers, pre-0.14 diffusers or CompVis names (with or without the
    /// `first_stage_model.` prefix); every problem with them is reported at once.
    pub fn new(cfg: VaeConfig, weights: Tensors, opts: VaeOptions) -> Result<Self> {
        cfg.validate()?;
        let weights = canonical_weights(weights, cfg.block_out_channels.len())?;
        check_spec("vae", &cfg.spec(), &weights)?;
        Ok(Vae {
            cfg,
            opts,
            weights,
            cache: UploadCache::default(),
        })
    }

    /// Opens a VAE weight file: the exporter's (`arch` `autoencoder_kl`, config in metadata) or a
    /// third-party diffusers/CompVis file without a config, read as sd-vae-ft-mse.
    pub fn open(path: impl AsRef<std::path::Path>, opts: VaeOptions) -> Result<Self> {
        let wf = WeightFile::open(path)?;
        let cfg = match &wf.meta().config {
            Some(_) => {
                wf.require_arch(&["autoencoder_kl"])?;
                VaeConfig::from_json(wf.config()?.value())?
            }
            None => VaeConfig::sd_vae_ft_mse(),
        };
        let levels = cfg.block_out_channels.len();
        let wf = wf.remap(&vae_key_map(levels))?;
        let weights = read_spec(&wf, &cfg.spec(), "vae")?;
        Vae::new(cfg, weights, opts)
    }

    /// The weights under diffusers' key names (what `diffusion_pytorch_model.safetensors`
    /// holds in a diffusers folder), as f32.
    pub fn weights(&self) -> &Tensors {
        &self.weights
    }

    /// Random weights of the reference's init (weights N(0, 1/fan_in), biases N(0, 0.1), norm
    /// gains 1 + N(0, 0.1)), for benchmarks and limit checks.
    pub fn random(cfg: VaeConfig, seed: u64, opts: VaeOptions) -> Result<Self> {
        cfg.validate()?;
        let mut weights = Tensors::new();
        for (i, (k, shape)) in cfg.spec().into_iter().enumerate() {
            let s = seed.wrapping_add(i as u64 * 7919);
            let t = if shape.len() == 1 {
                let is_norm_gain = k.ends_with(".weight");
                let mut t = HostTensor::random(shape, s, 0.1);
                if is_norm_gain {
                    t.data.iter_mut().for_each(|v| *v += 1.0);
                }
                t
            } else {
                let fan_in: usize = shape[1..].iter().product();
                HostTensor::random(shape, s, (1.0 / fan_in as f32).sqrt())
            };
            weights.insert(k, t);
        }
        Vae::new(cfg, weights, opts)
    }

    /// All-zero weights of the right shapes (graph planning and limit checks).
    pub fn zeros(cfg: VaeConfig, opts: VaeOptions) -> Result<Self> {
        cfg.validate()?;
        let weights = cfg
            .spec()
            .into_iter()
            .map(|(k, s)| (k, HostTensor::zeros(s)))
            .collect();
        Vae::new(cfg, weights, opts)
    }

    /// The graph of one half for `n` images of `h` x `w` pixels (the decoder's latent is
    /// `h/f` x `w/f`), with the extras of `build`.
    pub fn graph(
        &self,
        gpu: &Gpu,
        half: Half,
        n: usize,
        h: usize,
        w: usize,
        build: Build,
    ) -> Result<Graph> {
        let Build { taps, dry } = build;
        let weights = if dry {
            WeightMode::Dry
        } else {
            WeightMode::Upload(&self.cache)
        };
        let chunk = Chunking::new(
            gpu,
            self.cfg.norm_num_groups,
            self.opts.max_binding_bytes,
            weights,
        );
        let max_head_dim = self.opts.max_head_dim.unwrap_or(usize::MAX);
        // Host weights, read per graph: the slices each graph uploads depend on its chunking.
        let l = Loader::host(Source::Map(&self.weights));
        let mut g = Graph::new();
        let mut tapped = Vec::new();
        let mut ctx = Ctx::chunked(&mut g, gpu, self.opts.dtype, chunk);
        if taps {
            ctx.taps = Some(&mut tapped);
        }
        match half {
            Half::Encoder => {
                Encoder::load(&l, &self.cfg, max_head_dim)?.forward(&mut ctx, n, h, w)?
            }
            Half::Decoder => {
                Decoder::load(&l, &self.cfg, max_head_dim)?.forward(&mut ctx, n, h, w)?
            }
        }
        Ok(g)
    }

    /// Encoder graph for `n` images of `h` x `w`, compiled.
    pub fn encoder(&self, gpu: &Gpu, n: usize, h: usize, w: usize) -> Result<Executable> {
        self.graph(gpu, Half::Encoder, n, h, w, Build::default())?
            .compile(gpu)
    }

    /// Decoder graph for `n` latents of `h` x `w`, compiled.
    pub fn decoder(&self, gpu: &Gpu, n: usize, h: usize, w: usize) -> Result<Executable> {
        let f = self.cfg.factor();
        self.graph(gpu, Half::Decoder, n, h * f, w * f, Build::default())?
            .compile(gpu)
    }

    /// Image [N, 3, H, W] in [-1, 1] -> scaled latent (posterior mean x scaling factor).
    pub fn encode(&self, gpu: &Gpu, image: &HostTensor) -> Result<HostTensor> {
        let [n, _, h, w] = nchw("vae encode: image", &image.shape)?;
        let exec = self.encoder(gpu, n, h, w)?;
        exec.set_input(gpu, IMAGE, image)?;
        exec.run(gpu)?;
        exec.output(LATENT)?.download(gpu)
    }

    /// Scaled latent [N, L, h, w] -> image [N, 3, h*f, w*f] in about [-1, 1].
    pub fn decode(&self, gpu: &Gpu, latent: &HostTensor) -> Result<HostTensor> {
        let [n, _, h, w] = nchw("vae decode: latent", &latent.shape)?;
        let exec = self.decoder(gpu, n, h, w)?;
        exec.set_input(gpu, LATENT, latent)?;
        exec.run(gpu)?;
        exec.output(IMAGE)?.download(gpu)
    }
}

pub(crate) fn nchw(what: &str, s: &[usize]) -> Result<[usize; 4]> {
    match s {
        [n, c, h, w] => Ok([*n, *c, *h, *w]),
        _ => Err(Error::Invalid(format!(
            "{what}: expected [N, C, H, W], found {s:?}"
        ))),
    }
}

/// A 3x3 or 1x1 conv with bias, stride 1 (the VAE's every conv but the downsamplers' stride).
fn conv(l: &Loader, prefix: &str, cin: usize, cout: usize, k: usize) -> Result<Conv2d> {
    Conv2d::load(l, prefix, cin, cout, k, ConvCfg::packed(1))
}

/// The VAE's group norm `prefix` over `c` channels.
fn norm(l: &Loader, prefix: &str, cfg: &VaeConfig, c: usize) -> Result<GroupNorm> {
    GroupNorm::load(l, prefix, cfg.norm_num_groups, c, cfg.norm_eps)
}

/// diffusers `ResnetBlock2D` without a time embedding: norm1 -> SiLU -> conv1 -> norm2 -> SiLU
/// -> conv2, + shortcut (a 1x1 `conv_shortcut` when the widths differ).
struct ResnetBlock2D {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    conv_shortcut: Option<Conv2d>,
}

impl ResnetBlock2D {
    fn load(l: &Loader, p: &str, cfg: &VaeConfig, cin: usize, cout: usize) -> Result<Self> {
        let gn = |name: &str, c: usize| norm(l, &format!("{p}.{name}"), cfg, c);
        let conv = |name: &str, cin: usize, k: usize| {
            Conv2d::load(l, &format!("{p}.{name}"), cin, cout, k, ConvCfg::packed(1))
        };
        Ok(ResnetBlock2D {
            norm1: gn("norm1", cin)?,
            conv1: conv("conv1", cin, 3)?,
            norm2: gn("norm2", cout)?,
            conv2: conv("conv2", cout, 3)?,
            conv_shortcut: (cin != cout)
                .then(|| conv("conv_shortcut", cin, 1))
                .transpose()?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        let h = self.norm1.forward_chunks(ctx, x, true)?;
        let h = self.conv1.forward_chunks(ctx, &h)?;
        let h = self.norm2.forward_chunks(ctx, &h, true)?;
        let skip = match &self.conv_shortcut {
            Some(c) => c.forward_chunks(ctx, x)?,
            None => x.clone(),
        };
        self.conv2.forward_chunks_residual(ctx, &h, Some(&skip))
    }
}

/// diffusers `Attention` with its own `group_norm` and the residual added (the mid block's).
struct AttentionBlock {
    prefix: String,
    group_norm: GroupNorm,
    attn: SpatialAttention,
}

impl AttentionBlock {
    fn load(l: &Loader, p: &str, cfg: &VaeConfig, c: usize, max_head_dim: usize) -> Result<Self> {
        Ok(AttentionBlock {
            prefix: p.to_string(),
            group_norm: norm(l, &format!("{p}.group_norm"), cfg, c)?,
            attn: SpatialAttention::load(l, p, c, max_head_dim)?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        let norm = self.group_norm.forward_chunks(ctx, x, false)?;
        self.attn.forward(ctx, &self.prefix, x, &norm)
    }
}

/// diffusers `UNetMidBlock2D` (no time embedding): resnet, attention (if the config adds it),
/// resnet.
struct UNetMidBlock2D {
    prefix: String,
    resnets: [ResnetBlock2D; 2],
    attention: Option<AttentionBlock>,
}

impl UNetMidBlock2D {
    fn load(l: &Loader, p: &str, cfg: &VaeConfig, max_head_dim: usize) -> Result<Self> {
        let c = *cfg.block_out_channels.last().expect("validated");
        let resnet = |j: usize| ResnetBlock2D::load(l, &format!("{p}.resnets.{j}"), cfg, c, c);
        Ok(UNetMidBlock2D {
            prefix: p.to_string(),
            resnets: [resnet(0)?, resnet(1)?],
            attention: cfg
                .mid_block_add_attention
                .then(|| {
                    AttentionBlock::load(l, &format!("{p}.attentions.0"), cfg, c, max_head_dim)
                })
                .transpose()?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: &Act) -> Result<Act> {
        let mut x = self.resnets[0].forward(ctx, x)?;
        if let Some(a) = &self.attention {
            x = a.forward(ctx, &x)?;
            ctx.tap_act(&a.prefix, &x)?;
        }
        let x = self.resnets[1].forward(ctx, &x)?;
        ctx.tap_act(&self.prefix, &x)?;
        Ok(x)
    }
}

/// diffusers `DownEncoderBlock2D`: resnets, then a stride-2 conv (padding (0, 1, 0, 1)) except
/// at the last level.
struct DownEncoderBlock2D {
    prefix: String,
    resnets: Vec<ResnetBlock2D>,
    downsampler: Option<Conv2d>,
}

/// diffusers `UpDecoderBlock2D`: resnets, then nearest x2 and a conv except at the last level.
struct UpDecoderBlock2D {
    prefix: String,
    resnets: Vec<ResnetBlock2D>,
    upsampler: Option<Conv2d>,
}

/// `AutoencoderKL.encoder` plus `quant_conv`.
struct Encoder {
    in_channels: usize,
    latent_channels: usize,
    scaling_factor: f32,
    conv_in: Conv2d,
    down_blocks: Vec<DownEncoderBlock2D>,
    mid_block: UNetMidBlock2D,
    conv_norm_out: GroupNorm,
    conv_out: Conv2d,
    quant_conv: Conv2d,
}

impl Encoder {
    fn load(l: &Loader, cfg: &VaeConfig, max_head_dim: usize) -> Result<Self> {
        let boc = &cfg.block_out_channels;
        let top = *boc.last().expect("validated");
        let lat = cfg.latent_channels;
        let conv_in = conv(l, "encoder.conv_in", cfg.in_channels, boc[0], 3)?;
        let mut down_blocks = Vec::with_capacity(boc.len());
        let mut prev = boc[0];
        for (i, &c) in boc.iter().enumerate() {
            let p = format!("encoder.down_blocks.{i}");
            let resnets = (0..cfg.layers_per_block)
                .map(|j| {
                    let cin = if j == 0 { prev } else { c };
                    ResnetBlock2D::load(l, &format!("{p}.resnets.{j}"), cfg, cin, c)
                })
                .collect::<Result<_>>()?;
            let downsampler = (i + 1 < boc.len())
                .then(|| {
                    let down = conv(l, &format!("{p}.downsamplers.0.conv"), c, c, 3);
                    down.map(|d| d.strided(2, Padding::DownAsym))
                })
                .transpose()?;
            down_blocks.push(DownEncoderBlock2D {
                prefix: p,
                resnets,
                downsampler,
            });
            prev = c;
        }
        Ok(Encoder {
            in_channels: cfg.in_channels,
            latent_channels: lat,
            scaling_factor: cfg.scaling_factor,
            conv_in,
            down_blocks,
            mid_block: UNetMidBlock2D::load(l, "encoder.mid_block", cfg, max_head_dim)?,
            conv_norm_out: norm(l, "encoder.conv_norm_out", cfg, top)?,
            conv_out: conv(l, "encoder.conv_out", top, 2 * lat, 3)?,
            quant_conv: conv(l, "quant_conv", 2 * lat, 2 * lat, 1)?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, n: usize, h: usize, w: usize) -> Result<()> {
        let x = ctx.input_act(IMAGE, n, self.in_channels, h, w)?;
        let mut x = self.conv_in.forward_chunks(ctx, &x)?;
        ctx.tap_act("encoder.conv_in", &x)?;
        for block in &self.down_blocks {
            for r in &block.resnets {
                x = r.forward(ctx, &x)?;
            }
            if let Some(d) = &block.downsampler {
                x = d.forward_chunks(ctx, &x)?;
            }
            ctx.tap_act(&block.prefix, &x)?;
        }
        let x = self.mid_block.forward(ctx, &x)?;
        let x = self.conv_norm_out.forward_chunks(ctx, &x, true)?;
        let moments = self.conv_out.forward_chunks(ctx, &x)?;
        self.quant(ctx, &moments)
    }

    /// quant_conv split into its mean and logvar halves (no slice op), the latent as a third
    /// 1x1 conv with `scaling_factor` folded into the mean rows, and the logvar clamp.
    fn quant(&self, ctx: &mut Ctx, moments: &Act) -> Result<()> {
        let lat = self.latent_channels;
        let q = &self.quant_conv;
        if ctx.taps.is_some() {
            let full = q.forward_chunks(ctx, moments)?;
            ctx.tap_act("quant_conv", &full)?;
        }
        let (qw, qb) = q.host_weights()?;
        let qb = qb.ok_or_else(|| Error::Invalid("`quant_conv` needs a bias".into()))?;
        // Rows r0.. times `scale`, `shift` then subtracted from the bias.
        let half = |r0: usize, scale: f32, shift: f32, key: &str| -> Result<Conv2d> {
            let mut w = slice_rows(qw, r0, r0 + lat)?;
            let mut bias = slice_rows(qb, r0, r0 + lat)?;
            w.data
                .iter_mut()
                .chain(bias.data.iter_mut())
                .for_each(|v| *v *= scale);
            if shift != 0.0 {
                bias.data.iter_mut().for_each(|b| *b -= shift);
            }
            Ok(Conv2d::derived(key, w, Some(bias)))
        };
        let sf = self.scaling_factor;
        let mean = half(0, 1.0, 0.0, "quant_conv.mean")?
            .named(MEAN)
            .forward_chunks(ctx, moments)?;
        let latent = half(0, sf, 0.0, "quant_conv.latent")?
            .named(LATENT)
            .forward_chunks(ctx, moments)?;
        // clamp(v, -30, 20) = v - relu(v - 20) + relu(-30 - v): both corrections are exactly 0
        // unless the clamp bites, so f16 storage loses nothing (a shifted form would round
        // v + 30 to 11 bits). The shifts ride on the 1x1 convs' biases, the ReLUs on their
        // epilogues.
        let v = half(lat, 1.0, 0.0, "quant_conv.logvar")?
            .named("logvar.raw")
            .forward_chunks(ctx, moments)?;
        let relu = UnaryKind::Relu;
        let above = half(lat, 1.0, 20.0, "quant_conv.logvar_above")?
            .named("logvar.above")
            .with_act(relu)
            .forward_chunks(ctx, moments)?;
        let below = half(lat, -1.0, 30.0, "quant_conv.logvar_below")?
            .named("logvar.below")
            .with_act(relu)
            .forward_chunks(ctx, moments)?;
        let t = ctx.binary_act("logvar.hi", &v, &above, BinaryKind::Sub)?;
        let logvar = ctx.binary_act(LOGVAR, &t, &below, BinaryKind::Add)?;
        ctx.output_act(LATENT, &latent)?;
        ctx.output_act(MEAN, &mean)?;
        ctx.output_act(LOGVAR, &logvar)
    }
}

/// `post_quant_conv` plus `AutoencoderKL.decoder`.
struct Decoder {
    latent_channels: usize,
    factor: usize,
    post_quant_conv: Conv2d,
    conv_in: Conv2d,
    mid_block: UNetMidBlock2D,
    up_blocks: Vec<UpDecoderBlock2D>,
    conv_norm_out: GroupNorm,
    conv_out: Conv2d,
}

impl Decoder {
    fn load(l: &Loader, cfg: &VaeConfig, max_head_dim: usize) -> Result<Self> {
        let boc = &cfg.block_out_channels;
        let top = *boc.last().expect("validated");
        let lat = cfg.latent_channels;
        let mut post_quant_conv = conv(l, "post_quant_conv", lat, lat, 1)?;
        // decode(z) = post_quant_conv(z / scaling_factor): the division folds into the weights.
        let inv = 1.0 / cfg.scaling_factor;
        let w = post_quant_conv.w.host_mut("post_quant_conv")?;
        w.data.iter_mut().for_each(|v| *v *= inv);
        let mut up_blocks = Vec::with_capacity(boc.len());
        let mut prev = top;
        for (i, &c) in boc.iter().rev().enumerate() {
            let p = format!("decoder.up_blocks.{i}");
            let resnets = (0..=cfg.layers_per_block)
                .map(|j| {
                    let cin = if j == 0 { prev } else { c };
                    ResnetBlock2D::load(l, &format!("{p}.resnets.{j}"), cfg, cin, c)
                })
                .collect::<Result<_>>()?;
            let upsampler = (i + 1 < boc.len())
                .then(|| conv(l, &format!("{p}.upsamplers.0.conv"), c, c, 3))
                .transpose()?;
            up_blocks.push(UpDecoderBlock2D {
                prefix: p,
                resnets,
                upsampler,
            });
            prev = c;
        }
        Ok(Decoder {
            latent_channels: lat,
            factor: cfg.factor(),
            post_quant_conv,
            conv_in: conv(l, "decoder.conv_in", lat, top, 3)?,
            mid_block: UNetMidBlock2D::load(l, "decoder.mid_block", cfg, max_head_dim)?,
            up_blocks,
            conv_norm_out: norm(l, "decoder.conv_norm_out", cfg, boc[0])?,
            conv_out: conv(l, "decoder.conv_out", boc[0], cfg.out_channels, 3)?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, n: usize, h: usize, w: usize) -> Result<()> {
        let f = self.factor;
        if !h.is_multiple_of(f) || !w.is_multiple_of(f) || h == 0 || w == 0 {
            return Err(Error::Invalid(format!(
                "vae decoder: image size {h}x{w} must be a positive multiple of f = {f}"
            )));
        }
        let z = ctx.input_act(LATENT, n, self.latent_channels, h / f, w / f)?;
        let x = self.post_quant_conv.forward_chunks(ctx, &z)?;
        ctx.tap_act("post_quant_conv", &x)?;
        let x = self.conv_in.forward_chunks(ctx, &x)?;
        ctx.tap_act("decoder.conv_in", &x)?;
        let mut x = self.mid_block.forward(ctx, &x)?;
        for block in &self.up_blocks {
            for r in &block.resnets {
                x = r.forward(ctx, &x)?;
            }
            if let Some(conv) = &block.upsampler {
                let up = ctx.upsample2x(&format!("{}.upsample", block.prefix), &x)?;
                x = conv.forward_chunks(ctx, &up)?;
            }
            ctx.tap_act(&block.prefix, &x)?;
        }
        let x = self.conv_norm_out.forward_chunks(ctx, &x, true)?;
        let img = self.conv_out.forward_chunks(ctx, &x)?;
        ctx.output_act(IMAGE, &img)
    }
}

/// Renames every key onto diffusers `AutoencoderKL` names with [`vae_canonical`] (CompVis,
/// pre-0.14 diffusers; `loss.*` dropped) and reshapes 1x1-conv attention weights to Linear
/// [C, C]; two keys landing on one name is an error.
pub fn canonical_weights(weights: Tensors, levels: usize) -> Result<Tensors> {
    let mut out = Tensors::new();
    let mut clashes = Vec::new();
    for (k, mut t) in weights {
        let name = match vae_canonical(&k, levels) {
            Mapped::Drop => continue,
            Mapped::Keep => k.clone(),
            Mapped::Rename { key, squeeze_1x1 } => {
                if squeeze_1x1 && t.shape.len() == 4 && t.shape[2..] == [1, 1] {
                    t.shape.truncate(2);
                }
                key
            }
        };
        if out.contains_key(&name) {
            clashes.push(format!("`{k}` -> `{name}`"));
        }
        out.insert(name, t);
    }
    if !clashes.is_empty() {
        return Err(Error::Invalid(format!(
            "vae weights: several keys map to one name: {}",
            clashes.join(", ")
        )));
    }
    Ok(out)
}

/// Every tensor of `spec` from a checked weight file, as f32 host tensors.
pub(crate) fn read_spec(
    wf: &WeightFile,
    spec: &[(String, Vec<usize>)],
    what: &str,
) -> Result<Tensors> {
    let l = Loader::host(Source::File(wf));
    let tensors = spec
        .iter()
        .map(|(k, s)| Ok((k.clone(), l.tensor(k, s)?)))
        .collect::<Result<Tensors>>()?;
    l.finish(what)?;
    Ok(tensors)
}
