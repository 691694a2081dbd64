//! `ardup-gpu idm LATENTS.safetensors`: actions between adjacent frame latents, as JSON.
//!
//! The latent file holds one clip (frames in order, VAE latents *after* the scaling factor, as
//! the planner produces them), as any command writes one: `latents` [T, C, H, W] (or
//! [1, T, C, H, W]); `latent` [N >= 2, C, H, W] from `vae encode` of N images; or a plan's
//! `latents.safetensors` (`x0` and `plan` [K, 6, C, H, W]: x0 then sample `--sample`'s six
//! frames).
//! The output is T-1 actions in dataset units (denormalised with the weights' statistics):
//! `{"action_names": [...], "actions": [[...], ...]}`, action i taking frame i to frame i+1
//! (`--actions pick-place`: the six actions of the primitive read from them).
//!
//! An IDM that reads frames (config `input` "frames") gets the latents as `--vae` decodes them,
//! rounded to 8-bit levels, as in a plan; the first frame is `--x0`'s image when given (a plan
//! reads the observed x0), else its latent decoded too.

use std::path::PathBuf;

use anyhow::Context;
use ardup_gpu::models::idm::{action_inputs, ActionDecoding, IdmInput, LatentIdm, ToolPose};
use ardup_gpu::models::vae::{Vae, VaeOptions};
use ardup_gpu::pipeline::batch::round_to_image_levels;
use ardup_gpu::tensor::{DType, HostTensor};
use ardup_gpu::weights::WeightFile;

use super::gpu_args::GpuArgs;

/// Tensor names the command reads: a clip, `vae encode`'s latent, a plan's x0 and frames.
pub const LATENTS: &str = "latents";
const LATENT: &str = ardup_gpu::models::vae::LATENT;
const X0: &str = "x0";
const PLAN: &str = "plan";

#[derive(Debug, clap::Args)]
pub struct IdmArgs {
    /// safetensors file with `latents` [T, C, H, W] (T >= 2).
    pub latents: PathBuf,
    /// IDM weights (arch `latent_idm`, exported by python/ardup_ref/export.py).
    #[arg(long, default_value = "weights/idm.safetensors")]
    pub weights: PathBuf,
    /// Tool pose x,y,z,yaw (metres, radians) at the first latent; IDMs that predict poses
    /// start the first action from it.
    #[arg(long, value_parser = super::pose::parse_start_pose,
          default_value = super::pose::HOME_POSE_ARG)]
    pub start_pose: ToolPose,
    /// `frames` (default here: each pair's action as the IDM reads it) or `pick-place` (the
    /// pick-and-place primitive read from a clip of seven latents, as `plan` and `eval` run it).
    #[arg(long, value_parser = super::actions::parse, default_value = "frames")]
    pub actions: ActionDecoding,
    /// The VAE that decodes the latents for an IDM that reads frames (unused otherwise).
    #[arg(long, default_value = "weights/vae.safetensors")]
    pub vae: PathBuf,
    /// The observed first frame (an image file of the VAE's size) for an IDM that reads
    /// frames; without it the first latent is decoded like the others.
    #[arg(long)]
    pub x0: Option<PathBuf>,
    /// For a plan's latents.safetensors: which sample's frames (0-based).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true,
          value_parser = super::bounds::count(0, super::bounds::MAX_SAMPLES - 1))]
    pub sample: usize,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

pub fn run(args: IdmArgs) -> anyhow::Result<()> {
    if args.actions.matches_turn() {
        anyhow::bail!(
            "--actions {}: the turn match runs inside `plan` and `eval`; here use `pick-place` \
             (the IDM's turn) or `frames`",
            args.actions
        );
    }
    let gpu = args.gpu.open()?;
    let weights = WeightFile::open(&args.weights)
        .with_context(|| format!("loading IDM weights {}", args.weights.display()))?;
    // The IDM is small; f16 storage buys nothing and costs accuracy.
    let idm = LatentIdm::load(&gpu, &weights, DType::F32)?;
    let mut latents = read_latents(&args.latents, args.sample)?;
    if idm.config.input == IdmInput::Frames {
        latents = frames_of(&gpu, &args, &latents)?;
    }
    let c = idm.config.latent_channels;
    if latents.shape[1] != c {
        anyhow::bail!(
            "{}: the latents have {} channels where the IDM ({}) takes {c}",
            args.latents.display(),
            latents.shape[1],
            args.weights.display()
        );
    }
    let outputs = action_inputs(&latents, idm.config.first_frame)
        .and_then(|pairs| idm.predict(&gpu, &pairs))
        .with_context(|| format!("running the IDM on {}", args.latents.display()))?
        .1;
    let actions = idm
        .config
        .decode_clip(&outputs.data, &args.start_pose, args.actions)
        .with_context(|| format!("decoding the IDM's readings of {}", args.latents.display()))?;
    let actions = HostTensor::new(outputs.shape.clone(), actions)?;
    actions.ensure_finite(|| format!("idm on {}: actions", args.latents.display()))?;
    let d = idm.config.action_dim;
    let rows: Vec<Vec<f32>> = actions.data.chunks(d).map(<[f32]>::to_vec).collect();
    let out = serde_json::json!({
        "action_names": ardup_gpu::pipeline::ACTION_NAMES,
        "idm_target": idm.config.target.name(),
        "actions_decoding": args.actions.name(),
        "actions": rows,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

/// Latents [T, L, h, w] -> frames [T, 3, S, S] in [-1, 1] at 8-bit levels, the first one
/// `--x0`'s image when given.
fn frames_of(
    gpu: &ardup_gpu::gpu::Gpu,
    args: &IdmArgs,
    latents: &HostTensor,
) -> anyhow::Result<HostTensor> {
    let vae = Vae::open(&args.vae, VaeOptions::default()).with_context(|| {
        format!(
            "loading the VAE {} that decodes the latents for the frame-reading IDM {}",
            args.vae.display(),
            args.weights.display()
        )
    })?;
    let c = vae.cfg.latent_channels;
    if latents.shape[1] != c {
        anyhow::bail!(
            "{}: the latents have {} channels where the VAE ({}) that decodes them for the \
             frame-reading IDM ({}) takes {c}",
            args.latents.display(),
            latents.shape[1],
            args.vae.display(),
            args.weights.display()
        );
    }
    let mut frames = vae
        .decode(gpu, latents)
        .with_context(|| format!("decoding the latents of {}", args.latents.display()))?;
    round_to_image_levels(&mut frames.data);
    if let Some(path) = &args.x0 {
        let [_, _, s, _] = frames.shape[..] else {
            anyhow::bail!("decoded frames {:?}", frames.shape);
        };
        let img = image::open(path)
            .with_context(|| format!("reading x0 {}", path.display()))?
            .to_rgb8();
        if (img.width() as usize, img.height() as usize) != (s, s) {
            anyhow::bail!(
                "{}: x0 is {}x{}, the decoded frames {s}x{s}",
                path.display(),
                img.width(),
                img.height()
            );
        }
        let x0 = ardup_gpu::pipeline::image_to_tensor(s, s, img.as_raw())?;
        frames.data[..x0.numel()].copy_from_slice(&x0.data);
    }
    Ok(frames)
}

/// The clip [T, C, H, W] in a latent file of any of the three kinds (see the module doc).
fn read_latents(path: &PathBuf, sample: usize) -> anyhow::Result<HostTensor> {
    let file = WeightFile::open(path)?;
    let shape = |k: &str| file.shape(k).map(<[usize]>::to_vec);
    let clip = if file.contains(LATENTS) {
        let t = file.tensor(LATENTS)?;
        match t.shape.as_slice() {
            [1, rest @ ..] if rest.len() == 4 => {
                let shape = rest.to_vec();
                t.reshape(shape)?
            }
            _ => t,
        }
    } else if file.contains(PLAN) && file.contains(X0) {
        let (plan, x0) = (file.tensor(PLAN)?, file.tensor(X0)?);
        let [k, f, c, h, w] = plan.shape[..] else {
            anyhow::bail!(
                "{}: `{PLAN}` must be [K, frames, C, H, W], found {:?}",
                path.display(),
                plan.shape
            );
        };
        if x0.shape != [1, c, h, w] {
            anyhow::bail!(
                "{}: `{X0}` must be [1, {c}, {h}, {w}] like the plan's frames, found {:?}",
                path.display(),
                x0.shape
            );
        }
        if sample >= k {
            anyhow::bail!(
                "--sample {sample}: {} holds {k} sample(s) (0..{})",
                path.display(),
                k - 1
            );
        }
        let per = f * c * h * w;
        let mut data = x0.data;
        data.extend_from_slice(&plan.data[sample * per..(sample + 1) * per]);
        HostTensor::new([f + 1, c, h, w], data)?
    } else if file.contains(LATENT) {
        file.tensor(LATENT)?
    } else {
        let keys: Vec<&str> = file.keys().collect();
        anyhow::bail!(
            "{} holds none of `{LATENTS}` [T, C, H, W], `{LATENT}` [N >= 2, C, H, W] (vae encode) \
             or `{X0}` + `{PLAN}` (a plan's latents.safetensors); it holds {keys:?}",
            path.display()
        );
    };
    match clip.shape.as_slice() {
        [t, _, _, _] if *t >= 2 => Ok(clip),
        s => anyhow::bail!(
            "{}: a clip of at least 2 frames [T, C, H, W] is needed, found {s:?}{}",
            path.display(),
            if shape(LATENT).is_some() {
                " (vae encode two or more images into one file)"
            } else {
                ""
            }
        ),
    }
}
