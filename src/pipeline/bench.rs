//! Warm plan timing: the stages of one plan with every graph compiled once, as `ardup-gpu eval`
//! and a suite episode of `ardup-gpu plan` run them, so the figure compares with a PyTorch loop
//! that has warmed up (`python/scripts/bench_plan.py`). `ardup-gpu plan`'s report gives its
//! first plan's times, which include the kernels' first dispatches.

use std::collections::BTreeMap;
use std::time::Instant;

use super::batch::{BatchPlanner, SceneInput};
use super::models::Models;
use super::{image_to_tensor, PlanOptions};
use crate::bench::median;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, ProfileReport};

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

/// Times `runs` plans of one scene after one warm-up plan; with `profile`, then runs each
/// stage's graphs once more under timestamp queries ([`BatchPlanner::profile_stages`]).
pub fn time_plans(
    gpu: &Gpu,
    models: &Models,
    scene: &SceneInput,
    steps: usize,
    runs: usize,
    profile: bool,
) -> Result<(PlanTiming, Vec<(&'static str, ProfileReport)>)> {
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
        // What `plan` and `eval` execute by default, so the IDM stage includes the pick snap and
        // the turn match.
        actions: crate::models::idm::ActionDecoding::PickPlaceMatch,
    };
    let mut bp = BatchPlanner::for_plan(gpu, models, &opts)?;
    let s = models.image_size;
    let x0 = image_to_tensor(s, s, &scene.x0)?;
    let mut per_stage: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut totals = Vec::with_capacity(runs);
    for run in 0..=runs {
        let started = Instant::now();
        let plan = bp.plan_samples(
            &x0,
            &scene.instruction,
            scene.seed,
            scene.start_pose,
            &mut |_, _| {},
        )?;
        if run == 0 {
            continue;
        }
        totals.push(started.elapsed().as_secs_f64() * 1e3);
        for stage in &plan.stages {
            per_stage
                .entry(stage.name.clone())
                .or_default()
                .push(stage.ms);
        }
    }
    let profiles = if profile {
        bp.profile_stages()?
    } else {
        Vec::new()
    };
    let timing = PlanTiming {
        adapter: gpu.adapter_name(),
        steps,
        runs,
        compile_ms: bp.compile_ms(),
        stage_ms: per_stage
            .into_iter()
            .map(|(k, mut v)| (k, median(&mut v)))
            .collect(),
        total_ms: median(&mut totals),
    };
    Ok((timing, profiles))
}
