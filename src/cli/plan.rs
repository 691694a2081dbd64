//! `ardup-gpu plan`: one ARDuP plan from an image and an instruction, or a planned episode in
//! the tabletop suite. See `ardup_gpu::pipeline` for the stages and the output folder.
//!
//! Progress: each DDIM loop is recorded as one graph and one submit, so the bar advances per
//! stage (by that stage's step count for the two samplers), not per step; splitting the loop
//! into several submits would cost lavapipe extra synchronisation for a smoother bar only.

use std::path::PathBuf;

use anyhow::Context;
use ardup_gpu::models::idm::{ActionDecoding, ToolPose};
use ardup_gpu::pipeline::sim::{run, RunRequest, Scene};
use ardup_gpu::pipeline::{progress_len, DefaultConfigs, PlanOptions};
use ardup_gpu::sim::rules::Rules;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// Initial observation x0 (PNG); another size than the models' is resized with a notice.
    /// Without it, a scene and its instruction come from the tabletop test suite.
    #[arg(long, requires = "task")]
    pub image: Option<PathBuf>,
    /// With --image: the instruction. Without: a tabletop task name (default: chosen by seed).
    #[arg(long)]
    pub task: Option<String>,
    /// Folder with vae/active_region/planner/idm .safetensors and all-minilm-l6-v2/; missing
    /// components are random-initialised (with a warning).
    #[arg(long, default_value = "weights")]
    pub weights: PathBuf,
    /// DDIM steps per sampler.
    #[arg(long, default_value_t = 20, allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_STEPS))]
    pub steps: usize,
    /// Classifier-free guidance weight w (0 = off, AVDC convention).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true,
          value_parser = super::bounds::real(0.0, super::bounds::MAX_GUIDANCE))]
    pub guidance: f64,
    /// Plans drawn in one batch.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_SAMPLES))]
    pub samples: usize,
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = super::bounds::seed)]
    pub seed: u64,
    #[arg(long, value_parser = super::rules::parse, default_value = "cliport",
          help = super::rules::HELP)]
    pub rules: Rules,
    #[arg(long, value_parser = super::actions::parse, default_value = "pick-place-match",
          help = super::actions::HELP)]
    pub actions: ActionDecoding,
    /// With --image: the robot's tool pose x,y,z,yaw (metres, radians) in the image; IDMs that
    /// predict poses start the first action from it. Sim scenes bring their own.
    #[arg(long, requires = "image", value_parser = super::pose::parse_start_pose,
          default_value = super::pose::HOME_POSE_ARG)]
    pub start_pose: ToolPose,
    /// Skip decoding the six frames (no frames/ and plan.gif).
    #[arg(long)]
    pub no_decode: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Replace an existing non-empty output folder.
    #[arg(long)]
    pub force: bool,
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

pub fn run_cli(args: PlanArgs) -> anyhow::Result<()> {
    let scene = match &args.image {
        Some(path) => Scene::Image {
            path: path.clone(),
            instruction: args.task.clone().unwrap_or_default(),
        },
        None => Scene::Sim {
            task: args.task.clone(),
        },
    };
    let opts = PlanOptions {
        steps: args.steps,
        guidance: args.guidance,
        samples: args.samples,
        seed: args.seed,
        decode: !args.no_decode,
        start_pose: args.start_pose,
        actions: args.actions,
    };
    let bar =
        ProgressBar::with_draw_target(Some(progress_len(&opts)), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{spinner} {msg:>14} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let req = RunRequest {
        scene,
        rules: args.rules,
        weights: args.weights.clone(),
        opts,
        out: args.out.clone(),
        force: args.force,
        defaults: DefaultConfigs::ardup(),
    };
    let gpu = args.gpu.open()?;
    let mut log = |m: &str| bar.suspend(|| eprintln!("{m}"));
    let mut progress = |stage: &str, steps: usize| {
        bar.set_message(stage.to_string());
        bar.inc(steps.max(1) as u64);
        // Replanning in the simulator runs the stages again.
        if bar.position() >= bar.length().unwrap_or(0) {
            bar.set_position(0);
        }
    };
    let report = run(&gpu, &req, &mut log, &mut progress)
        .with_context(|| format!("planning into {}", args.out.display()))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        summary(&report, &args.out);
    }
    Ok(())
}

fn summary(report: &serde_json::Value, out: &std::path::Path) {
    eprintln!("wrote {}", out.display());
    if let Some(stages) = report["stages"].as_object() {
        for (name, s) in stages {
            eprintln!("  {name:>14}: {:9.1} ms", s["ms"].as_f64().unwrap_or(0.0));
        }
    }
    eprintln!(
        "  peak GPU memory {:.1} MiB, total {:.1} s",
        report["peak_gpu_bytes"].as_f64().unwrap_or(0.0) / (1 << 20) as f64,
        report["total_ms"].as_f64().unwrap_or(0.0) / 1e3
    );
    if let Some(sim) = report["sim"].as_object() {
        eprintln!(
            "  sim {}: {} steps, reward {:.2}, success {}",
            sim["task"], sim["steps"], sim["reward"], sim["success"]
        );
    }
}
