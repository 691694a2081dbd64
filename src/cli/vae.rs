//! `ardup-gpu vae encode|decode`: the KL-VAE (and the TAESD preview decoder) on its own.
//!
//! Images are 8-bit RGB files (PNG and whatever the `image` crate reads); pixel v maps to
//! v / 127.5 - 1 in [-1, 1] and back with clamping. Latent files are safetensors with f32
//! tensors `latent` [N, C, h, w] (the *scaled* latent: posterior mean x `scaling_factor`, what
//! the diffusion model sees and what `decode` reads), `mean` and `logvar` (the unscaled
//! posterior, logvar clamped to [-30, 20]); metadata `scaling_factor`, `image_range` ("-1..1")
//! and `latent` (a sentence saying the above).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use ardup_gpu::models::taesd::Taesd;
use ardup_gpu::models::vae::{Vae, VaeOptions, LATENT, LOGVAR, MEAN};
use ardup_gpu::tensor::{DType, HostTensor};
use ardup_gpu::weights::{write_safetensors, WeightFile};

use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct VaeArgs {
    #[command(subcommand)]
    pub command: VaeCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum VaeCommand {
    /// Image -> latent safetensors (`latent` = posterior mean x scaling_factor).
    Encode(EncodeArgs),
    /// Latent safetensors (`latent`, scaled) -> image.
    Decode(DecodeArgs),
    /// Time a random-weight VAE (sd-vae-ft-mse shape by default) encoding and decoding one
    /// image, with peak device memory.
    Bench(BenchArgs),
    /// Write the VAE as a diffusers folder (`config.json` + `diffusion_pytorch_model.safetensors`,
    /// f32) that `diffusers.AutoencoderKL.from_pretrained(DIR)` opens.
    ExportDiffusers(ExportArgs),
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The folder to write (refused if it exists and is not empty, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// KL-VAE weights (exporter format, or a diffusers/CompVis sd-vae-ft-mse file).
    #[arg(long, default_value = "weights/vae.safetensors")]
    pub weights: PathBuf,
    /// `sample_size` in the config: the image side the VAE was trained at (64 for the shipped
    /// one).
    #[arg(long, default_value_t = 64, allow_negative_numbers = true,
          value_parser = super::bounds::count(8, 8192))]
    pub sample_size: usize,
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 512, allow_negative_numbers = true, value_parser = super::bounds::count(8, 4096))]
    pub size: usize,
    /// Timed runs of each half after one warm-up run.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = super::bounds::count(1, super::bounds::MAX_RUNS))]
    pub runs: usize,
    #[arg(long)]
    pub f16: bool,
    /// The default ARDuP VAE (f=4, 32/64/128 channels) instead of sd-vae-ft-mse's shape.
    #[arg(long)]
    pub ardup: bool,
    /// Images per run (the plan decodes 7: the active region and six frames).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = super::bounds::count(1, 64))]
    pub batch: usize,
    /// Print per-op timings (one extra profiled run of each half).
    #[arg(long)]
    pub profile: bool,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

#[derive(Debug, clap::Args)]
pub struct Common {
    /// KL-VAE weights (exporter format, or a diffusers/CompVis sd-vae-ft-mse file).
    #[arg(long, default_value = "weights/vae.safetensors")]
    pub weights: PathBuf,
    /// Store weights and activations as f16 (faster, ~1e-2 relative error).
    #[arg(long)]
    pub f16: bool,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

#[derive(Debug, clap::Args)]
pub struct EncodeArgs {
    /// One or more RGB images of one size (their side a multiple of the VAE's factor); several
    /// give `latent` [N, C, h, w] in the order given, which `idm` reads as a clip.
    #[arg(required = true, num_args = 1..)]
    pub images: Vec<PathBuf>,
    /// The latent file to write (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Debug, clap::Args)]
pub struct DecodeArgs {
    /// A latent file with `latent` [N, C, h, w] (scaled), as `vae encode` writes it.
    pub latent: PathBuf,
    /// The image to write (.png); N > 1 latents give NAME.0.png, NAME.1.png, ...
    #[arg(long)]
    pub out: PathBuf,
    /// Decode with these TAESD preview-decoder weights instead of the KL-VAE.
    #[arg(long, value_name = "TAESD_WEIGHTS")]
    pub preview: Option<PathBuf>,
    #[command(flatten)]
    pub common: Common,
}

pub fn run(args: VaeArgs) -> anyhow::Result<()> {
    match args.command {
        VaeCommand::Encode(a) => encode(a),
        VaeCommand::Decode(a) => decode(a),
        VaeCommand::Bench(a) => bench(a),
        VaeCommand::ExportDiffusers(a) => export_diffusers(a),
    }
}

fn export_diffusers(a: ExportArgs) -> anyhow::Result<()> {
    let vae = Vae::open(&a.weights, VaeOptions::default())
        .with_context(|| format!("loading VAE weights {}", a.weights.display()))?;
    let out = ardup_gpu::pipeline::output::OutDir::create(&a.out, a.force)?;
    let config = vae.cfg.diffusers_config(a.sample_size);
    let path = out.path().join("config.json");
    std::fs::write(&path, serde_json::to_string_pretty(&config)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    let tensors: Vec<(&str, &HostTensor)> =
        vae.weights().iter().map(|(k, t)| (k.as_str(), t)).collect();
    let meta = BTreeMap::from([("format".to_string(), "pt".to_string())]);
    write_safetensors(
        &out.path().join("diffusion_pytorch_model.safetensors"),
        &tensors,
        &meta,
    )?;
    let dir = out.commit()?;
    eprintln!(
        "{} -> {} ({} tensors; diffusers.AutoencoderKL.from_pretrained opens it)",
        a.weights.display(),
        dir.display(),
        tensors.len()
    );
    Ok(())
}

fn dtype(common: &Common, gpu: &ardup_gpu::gpu::Gpu) -> anyhow::Result<DType> {
    if !common.f16 {
        return Ok(DType::F32);
    }
    if !gpu.supports_f16() {
        bail!(
            "--f16: the adapter {} has no SHADER_F16",
            gpu.adapter_name()
        );
    }
    Ok(DType::F16)
}

fn open_vae(common: &Common, gpu: &ardup_gpu::gpu::Gpu) -> anyhow::Result<Vae> {
    let opts = VaeOptions {
        dtype: dtype(common, gpu)?,
        ..Default::default()
    };
    Vae::open(&common.weights, opts)
        .with_context(|| format!("loading VAE weights {}", common.weights.display()))
}

fn encode(a: EncodeArgs) -> anyhow::Result<()> {
    let gpu = a.common.gpu.open()?;
    let vae = open_vae(&a.common, &gpu)?;
    let first = &a.images[0];
    let f = vae.cfg.factor();
    let probe = read_image(first)?;
    let (h, w) = (probe.shape[2], probe.shape[3]);
    if h % f != 0 || w % f != 0 {
        bail!(
            "{}: {w}x{h} is not a multiple of the VAE's factor {f}; crop or resize it",
            first.display()
        );
    }
    let exec = vae.encoder(&gpu, 1, h, w)?;
    let get = |name: &str| exec.output(name).and_then(|t| t.download(&gpu));
    let (mut latents, mut means, mut logvars) = (Vec::new(), Vec::new(), Vec::new());
    for path in &a.images {
        let image = read_image(path)?;
        if image.shape[2..] != [h, w] {
            bail!(
                "{}: {}x{} differs from {}'s {w}x{h}; the images of one latent file share a size",
                path.display(),
                image.shape[3],
                image.shape[2],
                first.display()
            );
        }
        exec.set_input(&gpu, ardup_gpu::models::vae::IMAGE, &image)?;
        exec.run(&gpu)?;
        let latent = get(LATENT)?;
        latent.ensure_finite(|| format!("vae encode of {}: latent", path.display()))?;
        latents.push(latent);
        means.push(get(MEAN)?);
        logvars.push(get(LOGVAR)?);
    }
    let stack = |ts: &[HostTensor]| -> anyhow::Result<HostTensor> {
        let mut shape = ts[0].shape.clone();
        shape[0] = ts.len();
        Ok(HostTensor::new(
            shape,
            ts.iter().flat_map(|t| t.data.iter().copied()).collect(),
        )?)
    };
    let (latent, mean, logvar) = (stack(&latents)?, stack(&means)?, stack(&logvars)?);
    let meta = BTreeMap::from([
        (
            "scaling_factor".to_string(),
            vae.cfg.scaling_factor.to_string(),
        ),
        ("image_range".to_string(), "-1..1".to_string()),
        (
            "latent".to_string(),
            "`latent` = posterior mean * scaling_factor (decode input); `mean`, `logvar` unscaled"
                .to_string(),
        ),
        ("image_size".to_string(), format!("{w}x{h}")),
    ]);
    let tensors = [(LATENT, &latent), (MEAN, &mean), (LOGVAR, &logvar)];
    write_safetensors(&a.out, &tensors, &meta)?;
    eprintln!(
        "{} image(s) -> {} latent {:?} (scaling_factor {})",
        a.images.len(),
        a.out.display(),
        latent.shape,
        vae.cfg.scaling_factor
    );
    Ok(())
}

/// Checked before any work, so a bad `--out` does not fail after the whole decode.
fn check_image_out(out: &Path) -> anyhow::Result<()> {
    if out.is_dir() {
        bail!(
            "--out {}: is a folder; give an image file such as decoded.png",
            out.display()
        );
    }
    image::ImageFormat::from_path(out).with_context(|| {
        format!(
            "--out {}: the extension names no image format (use .png)",
            out.display()
        )
    })?;
    Ok(())
}

fn decode(a: DecodeArgs) -> anyhow::Result<()> {
    check_image_out(&a.out)?;
    let gpu = a.common.gpu.open()?;
    let file = WeightFile::open(&a.latent)?;
    let latent = file
        .tensor(LATENT)
        .with_context(|| format!("{}: reading tensor `{LATENT}`", a.latent.display()))?;
    if latent.shape.len() != 4 {
        bail!(
            "{}: `{LATENT}` must be [N, C, h, w], found {:?}",
            a.latent.display(),
            latent.shape
        );
    }
    let (image, range01) = match &a.preview {
        None => {
            let vae = open_vae(&a.common, &gpu)?;
            let (c, want) = (latent.shape[1], vae.cfg.latent_channels);
            if c != want {
                bail!(
                    "{}: the latent has {c} channels where the VAE ({}) takes {want}",
                    a.latent.display(),
                    a.common.weights.display()
                );
            }
            (vae.decode(&gpu, &latent)?, false)
        }
        Some(p) => {
            let taesd = Taesd::open(p, dtype(&a.common, &gpu)?)
                .with_context(|| format!("loading TAESD weights {}", p.display()))?;
            (taesd.decode(&gpu, &latent)?, true)
        }
    };
    image.ensure_finite(|| format!("vae decode of {}: image", a.latent.display()))?;
    write_images(&a.out, &image, range01)?;
    eprintln!(
        "{} -> {} {:?}",
        a.latent.display(),
        a.out.display(),
        image.shape
    );
    Ok(())
}

/// RGB file -> [1, 3, H, W] in [-1, 1].
fn read_image(path: &Path) -> anyhow::Result<HostTensor> {
    let img = image::open(path)
        .with_context(|| format!("reading image {}", path.display()))?
        .to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.into_raw();
    let t = HostTensor::from_fn([1, 3, h, w], |i| {
        let (c, p) = (i / (h * w), i % (h * w));
        raw[p * 3 + c] as f32 / 127.5 - 1.0
    });
    Ok(t)
}

/// [N, 3, H, W] -> PNG(s): `out` for N = 1, else `stem.{i}.png`. `range01`: TAESD's [0, 1];
/// otherwise [-1, 1].
fn write_images(out: &Path, img: &HostTensor, range01: bool) -> anyhow::Result<()> {
    let (n, c, h, w) = (img.shape[0], img.shape[1], img.shape[2], img.shape[3]);
    if c != 3 {
        bail!("decoded image has {c} channels, expected 3");
    }
    for i in 0..n {
        let mut rgb = vec![0u8; h * w * 3];
        for (p, px) in rgb.chunks_exact_mut(3).enumerate() {
            for (ch, v) in px.iter_mut().enumerate() {
                let x = img.data[(i * 3 + ch) * h * w + p];
                let unit = if range01 { x } else { (x + 1.0) * 0.5 };
                *v = (unit.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        let path = if n == 1 {
            out.to_path_buf()
        } else {
            out.with_extension(format!("{i}.png"))
        };
        image::RgbImage::from_raw(w as u32, h as u32, rgb)
            .context("image buffer")?
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let gpu = a.gpu.open()?;
    let dtype = if a.f16 { DType::F16 } else { DType::F32 };
    let opts = VaeOptions {
        dtype,
        ..Default::default()
    };
    let cfg = if a.ardup {
        ardup_gpu::pipeline::DefaultConfigs::ardup().vae
    } else {
        ardup_gpu::models::vae::VaeConfig::sd_vae_ft_mse()
    };
    let vae = Vae::random(cfg, 0, opts)?;
    let f = vae.cfg.factor();
    let (s, n) = (a.size, a.batch.max(1));
    let image = HostTensor::random([n, 3, s, s], 1, 1.0);
    let latent = HostTensor::random([n, vae.cfg.latent_channels, s / f, s / f], 2, 0.2);
    println!("{} {}x{s} {}:", gpu.adapter_name(), s, dtype.name());
    let halves = [
        (
            "encode",
            vae.encoder(&gpu, n, s, s)?,
            ardup_gpu::models::vae::IMAGE,
            &image,
        ),
        (
            "decode",
            vae.decoder(&gpu, n, s / f, s / f)?,
            LATENT,
            &latent,
        ),
    ];
    for (name, exec, input, host) in &halves {
        exec.set_input(&gpu, input, host)?;
        let warm = std::time::Instant::now();
        exec.run(&gpu)?;
        gpu.wait()?;
        let first = warm.elapsed().as_secs_f64();
        let mut times = Vec::with_capacity(a.runs);
        for _ in 0..a.runs {
            let t = std::time::Instant::now();
            exec.run(&gpu)?;
            gpu.wait()?;
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let median = times.get(times.len() / 2).copied().unwrap_or(first);
        let m = exec.memory();
        println!(
            "  {name}: first run {first:.2} s, median {median:.2} s over {} runs, {} dispatches, \
             peak memory {:.0} MiB (intermediates {:.0} MiB, weights {:.0} MiB)",
            a.runs,
            exec.dispatch_count(),
            m.peak_bytes() as f64 / 1048576.0,
            m.planned_bytes as f64 / 1048576.0,
            m.constant_bytes as f64 / 1048576.0
        );
        if a.profile {
            println!("{}", exec.profile(&gpu)?);
        }
    }
    Ok(())
}
