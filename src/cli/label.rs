//! `ardup-gpu label DATASET_DIR`: active-region images and masks for every episode, optional
//! Fig. 5-style pictures and scores against the episodes' ground truth.

use anyhow::{bail, Context};
use ardup_gpu::labels::io::{self, LabelInput};
use ardup_gpu::labels::score::{agreement, Scoreboard};
use ardup_gpu::labels::track::GpuLabeller;
use ardup_gpu::labels::{label_clip, viz, LabelConfig, TAU_REFERENCE};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct LabelArgs {
    /// Folder of episode files (`*.safetensors`, as written by `sim collect`).
    pub dataset: PathBuf,
    /// Query grid side M (M x M points).
    #[arg(long, default_value_t = 60)]
    pub grid: usize,
    /// Mean per-frame displacement threshold, in pixels at 256x256 (scaled by max(H, W) / 256).
    #[arg(long, default_value_t = 2.0)]
    pub tau: f32,
    /// Imported tracks instead of the GPU tracker: .safetensors with `<stem>/tracks` [T, N, 2]
    /// (+ `<stem>/visibility` [T, N]) per episode, or .npy [T, N, 2] for a one-episode dataset.
    #[arg(long)]
    pub tracks: Option<PathBuf>,
    /// Imported segment PNGs (`<stem>*.png`) instead of the GPU colour regions.
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// Write Fig. 5-style pictures (`<stem>.viz.png`) here.
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// Compare with each episode's `active_mask`.
    #[arg(long)]
    pub score: bool,
    /// Print scores as JSON lines (one per family and one with "family": "all").
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub gpu: super::gpu_args::GpuArgs,
}

pub fn run(args: LabelArgs) -> anyhow::Result<()> {
    if args.grid == 0 || args.tau.is_nan() || args.tau < 0.0 {
        bail!("--grid must be > 0 and --tau >= 0");
    }
    let files = io::episode_files(&args.dataset)?;
    if files.is_empty() {
        bail!(
            "no episode files (*.safetensors) in {}",
            args.dataset.display()
        );
    }
    if let Some(v) = &args.viz {
        std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
    }
    let gpu = args.gpu.open()?;
    let mut labeller = GpuLabeller::new(&gpu);
    let cfg = LabelConfig {
        grid: args.grid,
        tau: args.tau,
    };
    let bar = indicatif::ProgressBar::new(files.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes {per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut board = Scoreboard::default();
    let start = Instant::now();
    for f in &files {
        let input = io::load_episode(f)?;
        if args.score && input.gt.is_none() {
            bail!(
                "{}: no `active_mask` ground truth to score against (--score)",
                f.display()
            );
        }
        let labelled = label_one(&mut labeller, &input, &cfg, &args)?;
        if labelled.is_empty() {
            bar.suspend(|| {
                eprintln!(
                    "warning: {}: no moving region found (tau {} px at {}x{}); wrote an empty mask",
                    f.display(),
                    cfg.tau_px(input.clip.h, input.clip.w),
                    input.clip.w,
                    input.clip.h
                )
            });
        }
        if let Some(gt) = &input.gt {
            board.add(&input.family, agreement(&labelled.mask, gt));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "labelled {} episodes in {secs:.2} s ({:.2} clips/s) on {}; tau {} px at {TAU_REFERENCE}x{TAU_REFERENCE}",
        files.len(),
        files.len() as f64 / secs.max(1e-9),
        gpu.adapter_name(),
        cfg.tau
    );
    if args.score {
        print_scores(&board, args.json)?;
    }
    Ok(())
}

fn label_one(
    labeller: &mut GpuLabeller,
    input: &LabelInput,
    cfg: &LabelConfig,
    args: &LabelArgs,
) -> anyhow::Result<ardup_gpu::labels::Labelled> {
    let clip = &input.clip;
    let tracks = match &args.tracks {
        Some(t) => Some(io::import_tracks(t, &input.path)?),
        None => None,
    };
    let masks = match &args.masks {
        Some(d) => Some(io::import_masks(d, &input.path, clip.h, clip.w)?),
        None => None,
    };
    let l = label_clip(labeller, clip, cfg, tracks, masks)
        .with_context(|| format!("labelling {}", input.path.display()))?;
    let p = input.path.as_path();
    io::write_png_rgb(
        &io::output_path(p, None, "active.png"),
        clip.w,
        clip.h,
        io::active_image(clip, &l.mask),
    )?;
    io::write_png_mask(
        &io::output_path(p, None, "mask.png"),
        clip.w,
        clip.h,
        &l.mask,
    )?;
    if let Some(dir) = &args.viz {
        let (w, h, rgb) = viz::render(clip, &l);
        io::write_png_rgb(
            &io::output_path(p, Some(Path::new(dir)), "viz.png"),
            w,
            h,
            rgb,
        )?;
    }
    Ok(l)
}

fn print_scores(board: &Scoreboard, json: bool) -> anyhow::Result<()> {
    for s in board.summary() {
        if json {
            println!("{}", serde_json::to_string(&s)?);
        } else {
            println!(
                "{:<22} iou {:.3}  precision {:.3}  recall {:.3}  ({} episodes)",
                s.family, s.iou, s.precision, s.recall, s.episodes
            );
        }
    }
    Ok(())
}
