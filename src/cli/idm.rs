//! `ardup-gpu idm LATENTS.safetensors`: actions between adjacent frame latents, as JSON.
//!
//! The latent file holds one clip under `latents` as [T, C, H, W] (frames in order, VAE latents
//! *after* the scaling factor, as the planner produces them; [1, T, C, H, W] is accepted too).
//! The output is T-1 actions in dataset units (denormalised with the weights' statistics):
//! `{"action_names": [...], "actions": [[...], ...]}`, action i taking frame i to frame i+1.

use std::path::PathBuf;

use anyhow::Context;
use ardup_gpu::models::idm::{LatentIdm, ToolPose};
use ardup_gpu::models::weights::WeightFile;
use ardup_gpu::tensor::{DType, HostTensor};

use super::gpu_args::GpuArgs;

/// Tensor name the command reads.
pub const LATENTS: &str = "latents";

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
    #[command(flatten)]
    pub gpu: GpuArgs,
}

pub fn run(args: IdmArgs) -> anyhow::Result<()> {
    let gpu = args.gpu.open()?;
    let weights = WeightFile::open(&args.weights)
        .with_context(|| format!("loading IDM weights {}", args.weights.display()))?;
    // The IDM is small; f16 storage buys nothing and costs accuracy.
    let idm = LatentIdm::load(&gpu, &weights, DType::F32)?;
    let latents = read_latents(&args.latents)?;
    let actions = idm
        .plan_actions(&gpu, &latents, &args.start_pose)
        .with_context(|| format!("running the IDM on {}", args.latents.display()))?;
    actions.ensure_finite(|| format!("idm on {}: actions", args.latents.display()))?;
    let d = idm.config.action_dim;
    let rows: Vec<Vec<f32>> = actions.data.chunks(d).map(<[f32]>::to_vec).collect();
    let out = serde_json::json!({
        "action_names": ardup_gpu::pipeline::ACTION_NAMES,
        "idm_target": idm.config.target.name(),
        "actions": rows,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

fn read_latents(path: &PathBuf) -> anyhow::Result<HostTensor> {
    let file = WeightFile::open(path)?;
    let t = file
        .tensor(LATENTS)
        .with_context(|| format!("{} must hold `{LATENTS}` [T, C, H, W]", path.display()))?;
    match t.shape.as_slice() {
        [1, rest @ ..] if rest.len() == 4 => {
            let shape = rest.to_vec();
            Ok(t.reshape(shape)?)
        }
        _ => Ok(t),
    }
}
