use anyhow::bail;
use ardup_gpu::bench;

use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub gpu: GpuArgs,
    /// Only kernels whose name contains this (e.g. matmul, conv2d, group_norm, attention).
    #[arg(long)]
    pub kernel: Option<String>,
    /// One JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed repetitions per case (after one warm-up).
    #[arg(long, default_value_t = 9, allow_negative_numbers = true, value_parser = super::bounds::count(1, super::bounds::MAX_RUNS))]
    pub runs: usize,
    /// Stop repeating a case after this many seconds (at least min(runs, 3) runs are always made).
    #[arg(long, default_value_t = 10.0, allow_negative_numbers = true, value_parser = super::bounds::real(0.0, 86_400.0))]
    pub budget_s: f64,
    /// After timing, one more run under timestamp queries: a per-op table (count, total, mean,
    /// GFLOP/s, GB/s) for each case (with --plan, for each stage's graphs), on stderr with --json
    /// so stdout stays one object per line.
    #[arg(long)]
    pub profile: bool,
    /// The adapter's f32 peak in GFLOP/s, for the "% peak" figures: overrides the table of
    /// known GPUs (`src/bench/peak.rs`); without either no share of peak is printed.
    #[arg(long, env = "ARDUP_PEAK_GFLOPS", allow_negative_numbers = true,
          value_parser = super::bounds::real(1.0, 1e9))]
    pub peak_gflops: Option<f64>,
    /// Time whole plans instead of kernels: every graph compiled once, one warm-up plan, then
    /// the median per stage over --runs plans (what `python/scripts/bench_plan.py` measures).
    #[arg(long)]
    pub plan: bool,
    /// With --plan: the weights folder (missing components are random-initialised).
    #[arg(long, default_value = "weights", requires = "plan")]
    pub weights: std::path::PathBuf,
    /// With --plan: x0 (PNG); without it a plain table-coloured frame.
    #[arg(long, requires = "plan")]
    pub image: Option<std::path::PathBuf>,
    /// With --plan: the instruction.
    #[arg(
        long,
        default_value = "put the red block in the green bowl",
        requires = "plan"
    )]
    pub task: String,
    /// With --plan: DDIM steps per sampler.
    #[arg(long, default_value_t = 20, requires = "plan", allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_STEPS))]
    pub steps: usize,
}

fn run_plan(args: &BenchArgs) -> anyhow::Result<()> {
    use ardup_gpu::pipeline::batch::SceneInput;
    use ardup_gpu::pipeline::{bench::time_plans, models, output::read_image, DefaultConfigs};
    let gpu = args.gpu.open()?;
    let (models, warnings) = models::load(&gpu, &args.weights, &DefaultConfigs::ardup())?;
    for w in warnings {
        eprintln!("{w}");
    }
    let side = models.image_size;
    let x0 = match &args.image {
        Some(path) => {
            let (rgb, note) = read_image(path, side)?;
            if let Some(n) = note {
                eprintln!("{n}");
            }
            rgb
        }
        None => [46u8, 50, 60].repeat(side * side),
    };
    let scene = SceneInput {
        x0,
        instruction: args.task.clone(),
        region: None,
        seed: 0,
        start_pose: ardup_gpu::sim::world::HOME_POSE,
    };
    let (t, profiles) = time_plans(&gpu, &models, &scene, args.steps, args.runs, args.profile)?;
    for (stage, p) in &profiles {
        let table = format!("stage {stage}: {p}");
        if args.json {
            eprintln!("{table}");
        } else {
            println!("{table}");
        }
    }
    if args.json {
        println!("{}", serde_json::to_string(&t)?);
        return Ok(());
    }
    println!(
        "plan on {}: {} DDIM steps per sampler, median of {} warm plans (graphs built in {:.0} ms)",
        t.adapter, t.steps, t.runs, t.compile_ms
    );
    for stage in ardup_gpu::pipeline::STAGES {
        if let Some(ms) = t.stage_ms.get(stage) {
            println!("  {stage:<14} {ms:>9.1} ms");
        }
    }
    println!("  {:<14} {:>9.1} ms", "total", t.total_ms);
    Ok(())
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if args.plan {
        return run_plan(&args);
    }
    let gpu = args.gpu.open()?;
    let cases: Vec<_> = bench::cases()
        .into_iter()
        .filter(|c| args.kernel.as_deref().is_none_or(|k| c.kernel.contains(k)))
        .collect();
    if cases.is_empty() {
        let names: std::collections::BTreeSet<_> =
            bench::cases().iter().map(|c| c.kernel).collect();
        bail!(
            "no benchmark matches {:?}; kernels: {:?}",
            args.kernel.unwrap_or_default(),
            names
        );
    }
    let peak = args
        .peak_gflops
        .or_else(|| bench::peak::f32_peak_gflops(&gpu.adapter_name()));
    if !args.json {
        let of_peak = peak.map_or("f32 peak unknown (--peak-gflops)".to_string(), |p| {
            format!("f32 peak {p:.0} GFLOP/s")
        });
        println!("adapter: {} ({of_peak})", gpu.adapter_name());
        println!(
            "{:<20} {:<44} {:>10} {:>9} {:>8} {:>9} {:>7} {:>7}",
            "kernel", "shape", "median ms", "GFLOP/s", "GB/s", "base GF/s", "ratio", "% peak"
        );
    }
    for case in &cases {
        let (r, profile) = if args.profile {
            let (r, p) = bench::run_case_profiled(&gpu, case, args.runs, args.budget_s)?;
            (r, Some(p))
        } else {
            (bench::run_case(&gpu, case, args.runs, args.budget_s)?, None)
        };
        let r = r.with_peak(peak);
        if let Some(p) = &profile {
            if args.json {
                eprintln!("{p}");
            }
        }
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            let opt = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$}"));
            let shape = match r.us_per_dispatch {
                Some(us) => format!("{} ({us:.1} us/op)", r.shape),
                None => r.shape.clone(),
            };
            println!(
                "{:<20} {:<44} {:>10.3} {:>9.2} {:>8} {:>9} {:>7} {:>7}",
                r.kernel,
                shape,
                r.median_ms,
                r.gflops,
                opt(r.gbps, 2),
                opt(r.baseline_gflops, 1),
                opt(r.ratio, 3),
                opt(r.pct_of_peak, 2)
            );
            if let Some(p) = &profile {
                println!("{p}");
            }
        }
    }
    Ok(())
}
