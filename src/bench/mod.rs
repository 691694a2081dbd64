//! Kernel microbenchmarks shared by `ardup-gpu bench` and the criterion benches: each op family
//! registers cases (a graph to run and its work) in its own file here, built on the ops' public
//! API, and a case may carry a CPU baseline measured in the same run.

use std::time::Instant;

use crate::error::Result;
use crate::gpu::{Gpu, ProfileReport};
use crate::graph::Executable;
use crate::ops::Cost;

mod attention;
mod baseline;
mod ccl;
mod conv;
mod elementwise;
mod flow;
mod matmul;
mod norm;
pub mod peak;
mod random;
mod sampler;
mod tensor;
mod unet;

/// A compiled benchmark graph and the work one run of it does.
pub struct Prepared {
    pub exec: Executable,
    pub cost: Cost,
    /// Ops per run, for per-dispatch overhead figures.
    pub dispatches: usize,
}

impl Prepared {
    /// A compiled case; its dispatch count is the executable's own, so no case states it.
    pub fn new(exec: Executable, cost: Cost) -> Self {
        Prepared {
            dispatches: exec.dispatch_count(),
            exec,
            cost,
        }
    }
}

/// Builds a case's graph on a device.
pub type PrepareFn = Box<dyn Fn(&Gpu) -> Result<Prepared>>;
/// Measures a CPU baseline, returning GFLOP/s.
pub type BaselineFn = Box<dyn Fn() -> f64>;

pub struct BenchCase {
    pub kernel: &'static str,
    pub shape: String,
    pub prepare: PrepareFn,
    /// CPU baseline for the same work, returning GFLOP/s (median of its own repetitions).
    pub baseline: Option<BaselineFn>,
    pub baseline_name: Option<&'static str>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchResult {
    pub kernel: String,
    pub shape: String,
    pub adapter: String,
    pub median_ms: f64,
    pub min_ms: f64,
    pub runs: usize,
    pub gflops: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gbps: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub us_per_dispatch: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline_gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratio: Option<f64>,
    /// The adapter's f32 peak (GFLOP/s; [`peak`]) and this case's share of it, in percent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pct_of_peak: Option<f64>,
}

impl BenchResult {
    /// This result read against an f32 peak of `peak_gflops` (none: the figures stay absent).
    pub fn with_peak(mut self, peak_gflops: Option<f64>) -> Self {
        let peak = peak_gflops.filter(|&p| p > 0.0);
        self.peak_gflops = peak;
        self.pct_of_peak = peak.map(|p| 100.0 * self.gflops / p);
        self
    }
}

/// Every registered case. Families add theirs here.
pub fn cases() -> Vec<BenchCase> {
    let mut all = Vec::new();
    all.extend(matmul::cases());
    all.extend(conv::cases());
    all.extend(norm::cases());
    all.extend(attention::cases());
    all.extend(elementwise::cases());
    all.extend(tensor::cases());
    all.extend(random::cases());
    all.extend(sampler::cases());
    all.extend(flow::cases());
    all.extend(ccl::cases());
    all.extend(unet::cases());
    all
}

pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Wall time of `run` + wait, after one warm-up run (which also pays pipeline JIT), over `runs`
/// repetitions or until `budget_s` has been spent (at least `min(runs, 3)` runs, so `--runs 1`
/// times one evaluation of a case that takes minutes).
pub fn time_executable(
    gpu: &Gpu,
    exec: &Executable,
    runs: usize,
    budget_s: f64,
) -> Result<Vec<f64>> {
    exec.run(gpu)?;
    gpu.wait()?;
    let start = Instant::now();
    let mut times = Vec::with_capacity(runs);
    let runs = runs.max(1);
    while times.len() < runs {
        let t = Instant::now();
        exec.run(gpu)?;
        gpu.wait()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        if times.len() >= runs.min(3) && start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    Ok(times)
}

pub fn run_case(gpu: &Gpu, case: &BenchCase, runs: usize, budget_s: f64) -> Result<BenchResult> {
    let prepared = (case.prepare)(gpu)?;
    measure(gpu, case, &prepared, runs, budget_s)
}

/// [`run_case`] plus one extra run under timestamp queries: where the case's time goes, per op.
pub fn run_case_profiled(
    gpu: &Gpu,
    case: &BenchCase,
    runs: usize,
    budget_s: f64,
) -> Result<(BenchResult, ProfileReport)> {
    let prepared = (case.prepare)(gpu)?;
    let result = measure(gpu, case, &prepared, runs, budget_s)?;
    Ok((result, prepared.exec.profile(gpu)?))
}

fn measure(
    gpu: &Gpu,
    case: &BenchCase,
    prepared: &Prepared,
    runs: usize,
    budget_s: f64,
) -> Result<BenchResult> {
    let mut times = time_executable(gpu, &prepared.exec, runs, budget_s)?;
    let n = times.len();
    let min_ms = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let median_ms = median(&mut times);
    let secs = median_ms / 1e3;
    let gflops = prepared.cost.flops / secs / 1e9;
    let gbps = (prepared.cost.bytes > 0.0).then(|| prepared.cost.bytes / secs / 1e9);
    let baseline_gflops = case.baseline.as_ref().map(|b| b());
    Ok(BenchResult {
        kernel: case.kernel.to_string(),
        shape: case.shape.clone(),
        adapter: gpu.adapter_name(),
        median_ms,
        min_ms,
        runs: n,
        gflops,
        gbps,
        us_per_dispatch: (prepared.dispatches > 1)
            .then(|| median_ms * 1e3 / prepared.dispatches as f64),
        baseline: case.baseline_name.map(str::to_string),
        baseline_gflops,
        ratio: baseline_gflops.filter(|&b| b > 0.0).map(|b| gflops / b),
        peak_gflops: None,
        pct_of_peak: None,
    })
}
