//! `ardup-gpu label DATASET_DIR`: active-region images and masks for every episode, optional
//! Fig. 5-style pictures and scores against the episodes' ground truth.

use anyhow::{bail, Context};
use ardup_gpu::labels::clip::Clip;
use ardup_gpu::labels::io::{self, LabelInput};
use ardup_gpu::labels::score::{agreement, Scoreboard};
use ardup_gpu::labels::track::GpuLabeller;
use ardup_gpu::labels::{label_batch, label_clip, viz, LabelConfig, Labelled, TAU_REFERENCE};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct LabelArgs {
    /// Folder of episode files (`*.safetensors`, as written by `sim collect`).
    pub dataset: PathBuf,
    /// Query grid side M (M x M points).
    #[arg(long, default_value_t = 60, allow_negative_numbers = true, value_parser = super::bounds::count(2, 512))]
    pub grid: usize,
    /// Mean per-frame displacement threshold, in pixels at 256x256 (scaled by max(H, W) / 256).
    #[arg(long, default_value_t = 2.0, allow_negative_numbers = true, value_parser = super::bounds::real32(0.0, 1000.0))]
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
    /// Label only shard I of N (1-based) of the clips (in file-name order), for array jobs;
    /// the shards write beside their clips (or into --out) as an unsharded run does.
    #[arg(long, value_name = "I/N", value_parser = super::shard::parse, default_value = "1/1")]
    pub shard: ardup_gpu::shard::Shard,
    /// Write `<stem>.active.png` and `<stem>.mask.png` here instead of beside each episode
    /// (for a read-only dataset); created if missing.
    #[arg(long)]
    pub out: Option<PathBuf>,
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
    let files: Vec<PathBuf> = io::episode_files(&args.dataset)?
        .into_iter()
        .enumerate()
        .filter(|(k, _)| args.shard.owns(*k))
        .map(|(_, f)| f)
        .collect();
    if files.is_empty() {
        bail!(
            "no episode files (*.safetensors) in {}",
            args.dataset.display()
        );
    }
    for v in args.viz.iter().chain(&args.out) {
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
    for chunk in files.chunks(BATCH) {
        let inputs = chunk
            .iter()
            .map(|f| load_checked(f, args.score))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let labelled = label_inputs(&mut labeller, &inputs, &cfg, &args)?;
        for (input, l) in inputs.iter().zip(&labelled) {
            write_outputs(input, l, &args)?;
            if l.is_empty() {
                bar.suspend(|| {
                    eprintln!(
                        "warning: {}: no moving region found (tau {} px at {}x{}); wrote an empty mask",
                        input.path.display(),
                        cfg.tau_px(input.clip.h, input.clip.w),
                        input.clip.w,
                        input.clip.h
                    )
                });
            }
            if let Some(gt) = &input.gt {
                board.add(&input.family, agreement(&l.mask, gt));
            }
            bar.inc(1);
        }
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

/// Episodes per GPU batch: enough to amortise the submits and readbacks, few enough that the
/// per-batch graphs stay small (tens of MB at 256 x 256).
const BATCH: usize = 8;

fn load_checked(f: &Path, score: bool) -> anyhow::Result<LabelInput> {
    let input = io::load_episode(f)?;
    if score && input.gt.is_none() {
        bail!(
            "{}: no `active_mask` ground truth to score against (--score)",
            f.display()
        );
    }
    Ok(input)
}

/// Labels a batch: with imported tracks or masks one clip at a time, otherwise every run of
/// same-shape clips in one GPU batch.
fn label_inputs(
    labeller: &mut GpuLabeller,
    inputs: &[LabelInput],
    cfg: &LabelConfig,
    args: &LabelArgs,
) -> anyhow::Result<Vec<Labelled>> {
    let mut out = Vec::with_capacity(inputs.len());
    if args.tracks.is_some() || args.masks.is_some() {
        for input in inputs {
            out.push(label_imported(labeller, input, cfg, args)?);
        }
        return Ok(out);
    }
    let shape = |i: &LabelInput| (i.clip.t, i.clip.h, i.clip.w);
    for run in inputs.chunk_by(|a, b| shape(a) == shape(b)) {
        let clips: Vec<&Clip> = run.iter().map(|i| &i.clip).collect();
        let names: Vec<String> = run.iter().map(|i| i.path.display().to_string()).collect();
        out.extend(
            label_batch(labeller, &clips, cfg)
                .with_context(|| format!("labelling {}", names.join(", ")))?,
        );
    }
    Ok(out)
}

fn label_imported(
    labeller: &mut GpuLabeller,
    input: &LabelInput,
    cfg: &LabelConfig,
    args: &LabelArgs,
) -> anyhow::Result<Labelled> {
    let clip = &input.clip;
    let tracks = match &args.tracks {
        Some(t) => Some(io::import_tracks(t, &input.path)?),
        None => None,
    };
    let masks = match &args.masks {
        Some(d) => Some(io::import_masks(d, &input.path, clip.h, clip.w)?),
        None => None,
    };
    label_clip(labeller, clip, cfg, tracks, masks)
        .with_context(|| format!("labelling {}", input.path.display()))
}

fn write_outputs(input: &LabelInput, l: &Labelled, args: &LabelArgs) -> anyhow::Result<()> {
    let (clip, p) = (&input.clip, input.path.as_path());
    io::write_png_rgb(
        &io::output_path(p, args.out.as_deref(), "active.png"),
        clip.w,
        clip.h,
        io::active_image(clip, &l.mask),
    )?;
    io::write_png_mask(
        &io::output_path(p, args.out.as_deref(), "mask.png"),
        clip.w,
        clip.h,
        &l.mask,
    )?;
    if let Some(dir) = &args.viz {
        let (w, h, rgb) = viz::render(clip, l);
        io::write_png_rgb(
            &io::output_path(p, Some(Path::new(dir)), "viz.png"),
            w,
            h,
            rgb,
        )?;
    }
    Ok(())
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
