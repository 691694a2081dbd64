//! `ardup-gpu eval`: success rate, mean reward and task loss per variant and held-out task,
//! closed-loop in the simulator. See `ardup_gpu::eval`.

use std::path::PathBuf;

use anyhow::Context;
use ardup_gpu::eval::{self, variant, EvalOutcome, EvalRequest};
use ardup_gpu::models::idm::ActionDecoding;
use ardup_gpu::pipeline::{DefaultConfigs, PlanOptions};
use ardup_gpu::shard::Shard;
use ardup_gpu::sim::rules::Rules;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// `test` (Place Bowl, Pack Object, Pack Pair), another suite, or one task name.
    #[arg(long, default_value = "test")]
    pub suite: String,
    #[arg(long, value_parser = super::rules::parse, default_value = "cliport",
          help = super::rules::HELP)]
    pub rules: Rules,
    #[arg(long, value_parser = super::actions::parse, default_value = "pick-place-match",
          help = super::actions::HELP)]
    pub actions: ActionDecoding,
    /// Episodes per task and variant (scene seeds 10000.., as `sim eval` uses them).
    #[arg(long, default_value_t = 100, allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_EPISODES))]
    pub episodes: usize,
    /// The variants to run (`eval::variant::VARIANTS`; help written from that table).
    #[arg(long = "variant", value_name = "NAME", help = variant::help())]
    pub variants: Vec<String>,
    /// DDIM steps per sampler.
    #[arg(long, default_value_t = 20, allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_STEPS))]
    pub steps: usize,
    /// Classifier-free guidance weight w (0 = off; > 0 doubles the UNet batch).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true,
          value_parser = super::bounds::real(0.0, super::bounds::MAX_GUIDANCE))]
    pub guidance: f64,
    /// Scenes planned together in one call (one submit per DDIM loop for all of them), at
    /// most the episodes per task (the journal records the batch used). Default: 1 on
    /// lavapipe (fastest there), 8 on a hardware GPU.
    #[arg(long, allow_negative_numbers = true, value_parser = super::bounds::count(1, super::bounds::MAX_BATCH))]
    pub batch: Option<usize>,
    /// Noise seed of the planners (scene seeds are fixed, see --episodes).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = super::bounds::seed)]
    pub seed: u64,
    /// Folder with vae/active_region/planner/planner_no_ar/idm .safetensors and
    /// all-minilm-l6-v2/; then every component the variants use must be there. Without it,
    /// `weights/` is read and missing components are random-initialised (with a warning).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// One JSON object per (variant, task) line, plus an "all" line per variant.
    #[arg(long)]
    pub json: bool,
    /// Folder for success.png (bar chart), results.jsonl, report.json and examples/*.gif.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Append each finished episode to FILE (JSON lines) and skip the episodes already in it:
    /// a stopped evaluation resumes when the same command runs again. Refused when FILE was
    /// written with other rules, action decoding, steps, guidance, seed, batch or weights. Repeat the flag to
    /// read several (the shards of one table): new episodes go to the first.
    #[arg(long = "journal", value_name = "FILE")]
    pub journals: Vec<PathBuf>,
    /// Play only shard I of N (1-based) of every task's episodes, for array jobs: N runs with
    /// --shard 1/N .. N/N, each with its own --journal, then one run reading all the journals
    /// plays nothing and prints the whole table.
    #[arg(long, value_name = "I/N", value_parser = super::shard::parse,
          default_value = "1/1")]
    pub shard: Shard,
    /// Replace an existing non-empty --out folder.
    #[arg(long)]
    pub force: bool,
    /// Episodes per (variant, task) whose first plan is written as a GIF under --out.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = super::bounds::count(0, 1000))]
    pub examples: usize,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

fn request(args: &EvalArgs, batch: usize) -> anyhow::Result<EvalRequest> {
    Ok(EvalRequest {
        suite: args.suite.clone(),
        rules: args.rules,
        episodes: args.episodes,
        variants: variant::parse_list(&args.variants)?,
        opts: PlanOptions {
            steps: args.steps,
            guidance: args.guidance,
            seed: args.seed,
            actions: args.actions,
            ..PlanOptions::default()
        },
        batch,
        weights: args
            .weights
            .clone()
            .unwrap_or_else(|| PathBuf::from("weights")),
        strict_weights: args.weights.is_some(),
        out: args.out.clone(),
        force: args.force,
        examples: args.examples,
        defaults: DefaultConfigs::ardup(),
        journals: args.journals.clone(),
        shard: args.shard,
    })
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let gpu = args.gpu.open()?;
    let req = request(
        &args,
        args.batch.unwrap_or_else(|| eval::default_batch(&gpu)),
    )?;
    let tasks = ardup_gpu::sim::tasks::resolve(&req.suite)?.0.len();
    let owned = (0..req.episodes).filter(|&k| req.shard.owns(k)).count();
    let total = (req.variants.len() * tasks * owned) as u64;
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{bar:30}] {pos}/{len} episodes {per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut log = |m: &str| bar.suspend(|| eprintln!("{m}"));
    let mut progress = |n: usize| bar.set_position(n as u64);
    let outcome = eval::run(&gpu, &req, &mut log, &mut progress).with_context(|| {
        format!(
            "evaluating suite {} ({} episodes per task)",
            req.suite, req.episodes
        )
    })?;
    bar.finish_and_clear();
    if args.json {
        for r in &outcome.rows {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        print!("{}", eval::report::table(&outcome.rows));
    }
    speed_summary(&outcome, &req);
    if let Some(out) = &args.out {
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

fn speed_summary(outcome: &EvalOutcome, req: &EvalRequest) {
    eprintln!(
        "adapter {}; rules {}, actions {}, steps {}, guidance {}, batch {}, shard {}",
        outcome.adapter,
        req.rules,
        req.opts.actions,
        req.opts.steps,
        req.opts.guidance,
        req.batch,
        req.shard
    );
    for t in &outcome.timing {
        if t.resumed == t.episodes {
            eprintln!(
                "  {:>6}: {} episodes, all from the journal, none played",
                t.variant, t.episodes
            );
            continue;
        }
        let cpu = t
            .run_cpu_s
            .map(|c| {
                format!(
                    ", CPU {c:.1} s ({:.2} episodes per CPU-minute)",
                    (t.episodes - t.resumed) as f64 * 60.0 / c.max(1e-9)
                )
            })
            .unwrap_or_default();
        let resumed = if t.resumed > 0 {
            format!(" ({} from the journal)", t.resumed)
        } else {
            String::new()
        };
        eprintln!(
            "  {:>6}: {} episodes{resumed}, {} plans in {:.1} s{cpu} (+ {:.1} s graph build): {:.2} episodes/min",
            t.variant,
            t.episodes,
            t.plans,
            t.run_ms / 1e3,
            t.compile_ms / 1e3,
            t.episodes_per_min
        );
        let stages: Vec<String> = t
            .stage_ms
            .iter()
            .map(|(k, ms)| format!("{k} {:.1} s", ms / 1e3))
            .collect();
        eprintln!("          stages: {}", stages.join(", "));
    }
}
