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
    #[arg(long, default_value_t = 9)]
    pub runs: usize,
    /// Stop repeating a case after this many seconds (at least min(runs, 3) runs are always made).
    #[arg(long, default_value_t = 10.0)]
    pub budget_s: f64,
    /// After timing, one more run under timestamp queries: a per-op table (count, total, mean,
    /// GFLOP/s, GB/s) for each case, on stderr with --json so stdout stays one object per line.
    #[arg(long)]
    pub profile: bool,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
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
    if !args.json {
        println!("adapter: {}", gpu.adapter_name());
        println!(
            "{:<20} {:<44} {:>10} {:>9} {:>8} {:>9} {:>7}",
            "kernel", "shape", "median ms", "GFLOP/s", "GB/s", "base GF/s", "ratio"
        );
    }
    for case in &cases {
        let (r, profile) = if args.profile {
            let (r, p) = bench::run_case_profiled(&gpu, case, args.runs, args.budget_s)?;
            (r, Some(p))
        } else {
            (bench::run_case(&gpu, case, args.runs, args.budget_s)?, None)
        };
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
                "{:<20} {:<44} {:>10.3} {:>9.2} {:>8} {:>9} {:>7}",
                r.kernel,
                shape,
                r.median_ms,
                r.gflops,
                opt(r.gbps, 2),
                opt(r.baseline_gflops, 1),
                opt(r.ratio, 3)
            );
            if let Some(p) = &profile {
                println!("{p}");
            }
        }
    }
    Ok(())
}
