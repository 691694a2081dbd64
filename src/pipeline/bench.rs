//! Warm plan timing: the stages of one plan with every graph compiled once, as `ardup-gpu eval`
//! runs them, so the figure compares with a PyTorch loop that has warmed up
//! (`python/scripts/bench_plan.py`). `ardup-gpu plan` instead builds each graph for its one
//! plan and reports those first-plan times.

use std::collections::BTreeMap;
use std::time::Instant;

use super::batch::{BatchPlanner, RegionSource, SceneInput};
use super::models::Models;
use super::{PlanOptions, HORIZON};
use crate::bench::median;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::models::vae::{IMAGE, LATENT};
use crate::tensor::HostTensor;

/// Median wall time per stage over the timed plans, and of whole plans.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PlanTiming {
    pub adapter: String,
    pub steps: usize,
    pub runs: usize,
    /// Graph building and pipeline creation for every stage, before the first plan.
    pub compile_ms: f64,
    /// encode, text, active_region, planner, idm, decode (the active region and six frames).
    pub stage_ms: BTreeMap<String, f64>,
    pub total_ms: f64,
}

/// Times `runs` plans of one scene after one warm-up plan.
pub fn time_plans(
    gpu: &Gpu,
    models: &Models,
    scene: &SceneInput,
    steps: usize,
    runs: usize,
) -> Result<PlanTiming> {
    if runs == 0 {
        return Err(Error::Invalid("--runs must be at least 1".into()));
    }
    let opts = PlanOptions {
        steps,
        guidance: 0.0,
        samples: 1,
        seed: scene.seed,
        decode: true,
        start_pose: scene.start_pose,
        ..PlanOptions::default()
    };
    super::validate(models, &opts)?;
    let t = Instant::now();
    let planner = &models.planner;
    let mut bp = BatchPlanner::new(
        gpu,
        models,
        planner,
        "planner weights",
        RegionSource::Predict,
        &opts,
        1,
    )?;
    let side = models.image_size / models.vae.cfg.factor();
    let decoder = models.vae.decoder(gpu, 1 + HORIZON, side, side)?;
    let compile_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut per_stage: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut totals = Vec::with_capacity(runs);
    for run in 0..=runs {
        bp.stage_ms.clear();
        let started = Instant::now();
        let plan = bp
            .plan(std::slice::from_ref(scene))?
            .pop()
            .ok_or_else(|| Error::Invalid("the planner returned no plan".into()))?;
        let t = Instant::now();
        let region = plan
            .active_region
            .as_ref()
            .ok_or_else(|| Error::Invalid("psi made no active region".into()))?;
        let mut data = region.data.clone();
        data.extend_from_slice(&plan.latents.data);
        let [_, l, h, w] = region.shape[..] else {
            return Err(Error::shape(
                "bench plan",
                "active region latent must be rank 4",
            ));
        };
        decoder.set_input(gpu, LATENT, &HostTensor::new([1 + HORIZON, l, h, w], data)?)?;
        decoder.run(gpu)?;
        decoder.output(IMAGE)?.download(gpu)?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        if run == 0 {
            continue;
        }
        totals.push(started.elapsed().as_secs_f64() * 1e3);
        for (stage, ms) in &bp.stage_ms {
            per_stage.entry(stage.to_string()).or_default().push(*ms);
        }
        per_stage
            .entry("decode".into())
            .or_default()
            .push(decode_ms);
    }
    Ok(PlanTiming {
        adapter: gpu.adapter_name(),
        steps,
        runs,
        compile_ms,
        stage_ms: per_stage
            .into_iter()
            .map(|(k, mut v)| (k, median(&mut v)))
            .collect(),
        total_ms: median(&mut totals),
    })
}
