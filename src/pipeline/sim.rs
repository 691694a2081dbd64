//! Planning in the tabletop suite, and the whole `plan` run (inputs checked, models loaded,
//! plan(s) made, folder written and committed) shared by the CLI and the tests.
//!
//! Without an image, a scene comes from the held-out test suite (task `--task NAME` or
//! `TEST_SUITE[seed % 3]`, scene seed = `seed`); the planner plans one pick-and-place from the
//! current observation, the environment executes sample 0's six actions, and it replans from
//! the new observation until the task is done or its step limit is reached. The first plan is
//! written at the top of the folder, replans under `steps/NN/`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{json, Value};

use super::batch::BatchPlanner;
use super::models::{self, DefaultConfigs};
use super::output::{self, OutDir};
use super::{image_to_tensor, Plan, PlanOptions, Progress};
use crate::diffusion::SampleTiming;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::sim::env::Env;
use crate::sim::rules::Rules;
use crate::sim::tasks::{TaskId, TEST_SUITE};

/// What to plan for.
#[derive(Debug, Clone)]
pub enum Scene {
    /// A PNG and its instruction.
    Image { path: PathBuf, instruction: String },
    /// A tabletop-suite task (None: chosen from the test suite by seed).
    Sim { task: Option<String> },
}

#[derive(Debug, Clone)]
pub struct RunRequest {
    pub scene: Scene,
    /// The simulator's rules for a suite scene.
    pub rules: Rules,
    pub weights: PathBuf,
    pub opts: PlanOptions,
    pub out: PathBuf,
    pub force: bool,
    /// Architectures of components missing from `weights`.
    pub defaults: DefaultConfigs,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct SimOutcome {
    pub task: String,
    pub split: String,
    pub rules: Rules,
    pub seed: u64,
    pub instructions: Vec<String>,
    pub steps: usize,
    pub max_steps: usize,
    pub reward: f32,
    pub success: bool,
}

fn pick_task(name: Option<&str>, seed: u64) -> Result<TaskId> {
    match name {
        Some(n) => TaskId::parse(n),
        None => Ok(TEST_SUITE[(seed % TEST_SUITE.len() as u64) as usize]),
    }
}

/// One episode of `task`, planning with `planner` ([`BatchPlanner::for_plan`] for `opts`) and
/// executing until done; plans are written under `dir`.
pub fn run_episode(
    planner: &mut BatchPlanner,
    image_size: usize,
    task: TaskId,
    rules: Rules,
    opts: &PlanOptions,
    dir: &Path,
    progress: &mut Progress,
) -> Result<(SimOutcome, Vec<Plan>)> {
    let split = task.default_split();
    let mut env = Env::reset(task, split, opts.seed, rules)?;
    let mut instructions = Vec::new();
    let mut plans = Vec::new();
    while !env.done() {
        let frame = env.observe(image_size);
        let img = &frame.image;
        let x0 = image_to_tensor(img.width, img.height, &img.data)?;
        let instruction = env.instruction().to_string();
        let start_pose = env.world.effector.pose();
        let p = planner.plan_samples(&x0, &instruction, opts.seed, start_pose, progress)?;
        let sub = match plans.len() {
            0 => dir.to_path_buf(),
            n => dir.join("steps").join(format!("{n:02}")),
        };
        output::write_plan(&sub, &p)?;
        env.execute(&p.action_rows(0));
        instructions.push(instruction);
        plans.push(p);
    }
    let outcome = SimOutcome {
        task: task.name(),
        split: split.name().to_string(),
        rules,
        seed: opts.seed,
        instructions,
        steps: env.steps,
        max_steps: env.scene.max_steps,
        reward: env.reward,
        success: env.reward > 0.99,
    };
    Ok((outcome, plans))
}

fn stages_json(plans: &[Plan]) -> Value {
    let mut per = serde_json::Map::new();
    for name in super::STAGES {
        let ms: f64 = plans
            .iter()
            .flat_map(|p| &p.stages)
            .filter(|s| s.name == name)
            .map(|s| s.ms)
            .sum();
        let peak = plans
            .iter()
            .flat_map(|p| &p.stages)
            .filter(|s| s.name == name)
            .map(|s| s.peak_bytes)
            .max()
            .unwrap_or(0);
        let mut entry = json!({ "ms": ms, "peak_gpu_bytes": peak });
        let sampled: Vec<_> = plans
            .iter()
            .flat_map(|p| &p.stages)
            .filter(|s| s.name == name)
            .filter_map(|s| s.sampling)
            .collect();
        if !sampled.is_empty() {
            let mean = |f: fn(&SampleTiming) -> f64| {
                sampled.iter().map(f).sum::<f64>() / sampled.len() as f64
            };
            entry["cpu_ms_per_step"] = json!(mean(SampleTiming::cpu_ms_per_step));
            entry["cpu_total_ms_per_step"] = json!(mean(SampleTiming::cpu_total_ms_per_step));
            entry["gpu_wait_ms"] = json!(mean(|t| t.gpu_wait_ms));
            entry["dispatches"] = json!(sampled[0].dispatches);
        }
        per.insert(name.into(), entry);
    }
    Value::Object(per)
}

/// The whole `plan` command: returns the report (also written as `report.json`) and the
/// warnings printed along the way are passed to `log`.
pub fn run(
    gpu: &Gpu,
    req: &RunRequest,
    log: &mut dyn FnMut(&str),
    progress: &mut Progress,
) -> Result<Value> {
    let t_all = Instant::now();
    // Cheap checks first, so bad input fails before any model is built.
    if let Scene::Sim { task } = &req.scene {
        pick_task(task.as_deref(), req.opts.seed)?;
    }
    if let Scene::Image { path, .. } = &req.scene {
        if !path.exists() {
            return Err(Error::file(path, "image file not found"));
        }
    }
    let out = OutDir::create(&req.out, req.force)?;

    let t = Instant::now();
    let (models, warnings) = models::load(gpu, &req.weights, &req.defaults)?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    warnings.iter().for_each(|w| log(w));
    // Compiled once: a suite episode replans with the same graphs.
    let mut planner = BatchPlanner::for_plan(gpu, &models, &req.opts)?;

    let (plans, sim, instruction) = match &req.scene {
        Scene::Image { path, instruction } => {
            let (rgb, note) = output::read_image(path, models.image_size)?;
            if let Some(n) = note {
                log(&n);
            }
            let s = models.image_size;
            let x0 = image_to_tensor(s, s, &rgb)?;
            let p = planner.plan_samples(
                &x0,
                instruction,
                req.opts.seed,
                req.opts.start_pose,
                progress,
            )?;
            output::write_plan(out.path(), &p)?;
            (vec![p], None, instruction.clone())
        }
        Scene::Sim { task } => {
            let id = pick_task(task.as_deref(), req.opts.seed)?;
            let (outcome, plans) = run_episode(
                &mut planner,
                models.image_size,
                id,
                req.rules,
                &req.opts,
                out.path(),
                progress,
            )?;
            let first = outcome.instructions.first().cloned().unwrap_or_default();
            (plans, Some(outcome), first)
        }
    };

    let mut warnings: Vec<&String> = plans.iter().flat_map(|p| &p.warnings).collect();
    warnings.dedup();
    warnings.iter().for_each(|w| log(w));
    let peak = plans.iter().map(Plan::peak_bytes).max().unwrap_or(0);
    let report = json!({
        "adapter": gpu.adapter_name(),
        "instruction": instruction,
        "image": match &req.scene { Scene::Image { path, .. } => json!(path.display().to_string()), _ => Value::Null },
        "steps": req.opts.steps,
        "guidance": req.opts.guidance,
        "samples": req.opts.samples,
        "seed": req.opts.seed,
        "decoded": req.opts.decode,
        "actions": req.opts.actions,
        "image_size": models.image_size,
        "plans": plans.len(),
        "load_ms": load_ms,
        "compile_ms": planner.compile_ms(),
        "stages": stages_json(&plans),
        "first_plan_stages": plans.first().map(|p| json!(p.stages)).unwrap_or(Value::Null),
        "total_ms": t_all.elapsed().as_secs_f64() * 1e3,
        "peak_gpu_bytes": peak,
        "weights": models.sources(),
        "weight_files": models.provenance,
        "sim": sim,
        "warnings": warnings,
    });
    output::write_report(out.path(), &report)?;
    out.commit()?;
    Ok(report)
}
