//! The whole `eval` run shared by the CLI and the tests: inputs checked, models loaded, one
//! [`BatchPlanner`] compiled per variant (reused for every task and episode), the episodes run,
//! rows built, and the optional output folder written and committed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use serde_json::json;

use super::chart::{bar_chart, RIGHT_PICKS, SUCCESS};
use super::cputime::process_cpu_s;
use super::demo_video::DemoVideoPlanner;
use super::episodes::{run_episodes, EpisodeResult, EpisodeSpec, Example, ScenePlanner, StepPlan};
use super::examples::{write_gif, ExampleImages};
use super::journal::{file_fingerprint, JournalSet, JournalSettings};
use super::report::{short_task, Row, ALL};
use super::variant::{PlannerChoice, Variant};
use crate::error::{Error, Result};
use crate::gpu::{AdapterClass, Gpu};
use crate::models::unet::UNet;
use crate::pipeline::batch::{decode_latents, BatchPlanner, RegionSource, SceneInput};
use crate::pipeline::models::{self, DefaultConfigs, Models, PLANNER_FILE, PLANNER_NO_AR_FILE};
use crate::pipeline::output::OutDir;
use crate::pipeline::{tensor_to_rgb, validate_samplers, PlanOptions};
use crate::sim::env::Env;
use crate::sim::rules::Rules;
use crate::sim::tasks::resolve;

/// First scene seed of the held-out evaluation, as `sim eval` uses it (away from the
/// collection seeds, which start at 0).
pub const TEST_SEED: u64 = 10000;

#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// `test` (the paper's three held-out tasks), another suite, or one task name.
    pub suite: String,
    /// The simulator's scoring, budgets and pick primitive.
    pub rules: Rules,
    pub episodes: usize,
    pub variants: Vec<Variant>,
    /// Steps, guidance and the noise seed (samples and decode are not used).
    pub opts: PlanOptions,
    /// Scenes per plan call.
    pub batch: usize,
    pub weights: PathBuf,
    /// The user named the weights folder: every component the variants use must be in it.
    pub strict_weights: bool,
    pub out: Option<PathBuf>,
    pub force: bool,
    /// Episodes per (variant, task) whose first plan becomes a GIF under `--out`.
    pub examples: usize,
    pub defaults: DefaultConfigs,
    /// Episode journals: finished episodes are appended to the first; those already in any of
    /// them are not replayed (the shards of one table read together).
    pub journals: Vec<PathBuf>,
    /// The share of every (variant, task)'s episodes this run plays.
    pub shard: crate::shard::Shard,
}

/// Speed of one variant: graph building once, then the episodes.
#[derive(Debug, Clone, Serialize)]
pub struct VariantTiming {
    pub variant: String,
    pub episodes: usize,
    /// Of `episodes`, those taken from the journal (not played, so not in the times below).
    pub resumed: usize,
    /// Plans made in this run (journal episodes excluded).
    pub plans: usize,
    pub compile_ms: f64,
    pub run_ms: f64,
    /// Process CPU seconds while running (None where the OS does not say).
    pub run_cpu_s: Option<f64>,
    /// Episodes played per minute of running, compilation excluded.
    pub episodes_per_min: f64,
    /// Wall time per plan stage, summed over the variant's plans.
    pub stage_ms: std::collections::BTreeMap<&'static str, f64>,
}

#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// Per variant: one row per task, then "all".
    pub rows: Vec<Row>,
    pub timing: Vec<VariantTiming>,
    pub adapter: String,
}

/// Scenes per plan call when the user does not say. On lavapipe one scene per call is fastest:
/// the UNet's activations at batch 1 (about 0.2 MB each) stay in the CPU caches, and at batch 8
/// the same work per scene took about twice as long (README, Evaluation). Hardware GPUs want
/// the batch for occupancy.
pub fn default_batch(gpu: &Gpu) -> usize {
    match gpu.class {
        AdapterClass::Lavapipe => 1,
        _ => 8,
    }
}

/// With an explicit folder, a missing file is an error (a table mixing trained and random
/// components would be meaningless); every missing file is named at once.
fn check_weight_files(dir: &Path, variants: &[Variant]) -> Result<()> {
    let mut missing: Vec<String> = Vec::new();
    for &v in variants {
        for f in v.spec().files {
            let entry = format!("{f} (needed by {})", v.name());
            if !dir.join(f).exists() && !missing.iter().any(|m| m.starts_with(f)) {
                missing.push(entry);
            }
        }
    }
    if missing.is_empty() {
        return Ok(());
    }
    Err(Error::file(
        dir,
        format!(
            "weights folder lacks {}; an explicit --weights folder must hold every component the \
             chosen variants use (leave --weights out to random-initialise missing components, \
             or choose other variants with --variant)",
            missing.join(", ")
        ),
    ))
}

/// The journal settings of each variant: the run's options that reach its outcome and the
/// weight files it reads.
fn journal_settings(
    req: &EvalRequest,
    image_size: usize,
) -> Result<std::collections::BTreeMap<String, JournalSettings>> {
    // Variants share files (the VAE, the IDM, the planner): each is read once.
    let mut prints = std::collections::BTreeMap::new();
    let mut out = std::collections::BTreeMap::new();
    for v in super::variant::VARIANTS.iter().map(|s| s.variant) {
        let mut weights = std::collections::BTreeMap::new();
        for &f in v.spec().files {
            if !prints.contains_key(f) {
                let path = req.weights.join(f);
                let print = if path.exists() {
                    file_fingerprint(&path)?
                } else {
                    "random-init".to_string()
                };
                prints.insert(f, print);
            }
            weights.insert(
                f.trim_end_matches(".safetensors").to_string(),
                prints[f].clone(),
            );
        }
        let samples = v.samples_noise();
        let settings = JournalSettings {
            rules: req.rules,
            actions: req.opts.actions,
            steps: samples.then_some(req.opts.steps),
            guidance: samples.then_some(req.opts.guidance),
            seed: samples.then_some(req.opts.seed),
            batch: req.batch,
            image_size,
            weights,
        };
        out.insert(v.name().to_string(), settings);
    }
    Ok(out)
}

/// The checks that need no models, so bad input fails before anything is built.
fn check_request(req: &EvalRequest) -> Result<()> {
    if req.episodes == 0 {
        return Err(Error::Invalid("--episodes must be at least 1".into()));
    }
    if req.batch == 0 {
        return Err(Error::Invalid("--batch must be at least 1".into()));
    }
    if req.variants.is_empty() {
        return Err(Error::Invalid("no variant chosen".into()));
    }
    resolve(&req.suite)?;
    if req.strict_weights {
        if !req.weights.is_dir() {
            return Err(Error::file(&req.weights, "weights folder not found"));
        }
        check_weight_files(&req.weights, &req.variants)?;
    }
    Ok(())
}

/// The engine's planner for the paper's variants, or the oracle-video stand-in.
enum VariantPlanner<'m> {
    Engine(Box<BatchPlanner<'m>>),
    DemoVideo(Box<DemoVideoPlanner<'m>>),
}

impl VariantPlanner<'_> {
    fn stage_ms(&self) -> std::collections::BTreeMap<&'static str, f64> {
        match self {
            VariantPlanner::Engine(p) => p.stage_ms.clone(),
            VariantPlanner::DemoVideo(p) => p.stage_ms.clone(),
        }
    }
}

impl ScenePlanner for VariantPlanner<'_> {
    fn batch(&self) -> usize {
        match self {
            VariantPlanner::Engine(p) => ScenePlanner::batch(p.as_ref()),
            VariantPlanner::DemoVideo(p) => p.batch(),
        }
    }

    fn plan_scenes(&mut self, scenes: &[SceneInput], states: &[&Env]) -> Result<Vec<StepPlan>> {
        match self {
            VariantPlanner::Engine(p) => p.plan_scenes(scenes, states),
            VariantPlanner::DemoVideo(p) => p.plan_scenes(scenes, states),
        }
    }
}

impl ScenePlanner for BatchPlanner<'_> {
    fn batch(&self) -> usize {
        BatchPlanner::batch(self)
    }

    fn plan_scenes(&mut self, scenes: &[SceneInput], _states: &[&Env]) -> Result<Vec<StepPlan>> {
        Ok(self
            .plan(scenes)?
            .into_iter()
            .map(|p| StepPlan {
                actions: p.actions.clone(),
                plan: Some(p),
            })
            .collect())
    }
}

/// Runs the evaluation. `log` gets warnings; `progress` the number of episodes finished so far
/// (of `variants x tasks x episodes`).
pub fn run(
    gpu: &Gpu,
    req: &EvalRequest,
    log: &mut dyn FnMut(&str),
    progress: &mut dyn FnMut(usize),
) -> Result<EvalOutcome> {
    check_request(req)?;
    // A batch wider than a task's episodes would only plan padding. Capped at the episodes,
    // not at a shard's share, so every shard of one table records the same batch.
    let req = &EvalRequest {
        batch: req.batch.min(req.episodes),
        ..req.clone()
    };
    let (tasks, split) = resolve(&req.suite)?;
    let out = req
        .out
        .as_ref()
        .map(|p| OutDir::create(p, req.force))
        .transpose()?;

    let (mut models, warnings) = models::load(gpu, &req.weights, &req.defaults)?;
    warnings.iter().for_each(|w| log(w));
    let opts = PlanOptions {
        samples: 1,
        decode: false,
        ..req.opts.clone()
    };
    let uses = |planner: PlannerChoice| req.variants.iter().any(|v| v.spec().planner == planner);
    let no_ar = if uses(PlannerChoice::PlannerNoAr) {
        let (unet, warning) = models.load_planner_no_ar(gpu, &req.weights, &req.defaults)?;
        if let Some(w) = warning {
            log(&w);
        }
        Some(unet)
    } else {
        None
    };
    let mut samplers: Vec<(&str, &UNet)> = Vec::new();
    if req
        .variants
        .iter()
        .any(|v| v.region_source() == RegionSource::Predict)
    {
        samplers.push(("active-region", &models.active_region));
    }
    if uses(PlannerChoice::Planner) {
        samplers.push(("planner", &models.planner));
    }
    if let Some(u) = &no_ar {
        samplers.push(("no-AR planner", u));
    }
    validate_samplers(&opts, &samplers)?;

    let mut journal = if req.journals.is_empty() {
        None
    } else {
        Some(JournalSet::open(
            &req.journals,
            &journal_settings(req, models.image_size)?,
        )?)
    };
    if let Some(j) = journal.as_ref().filter(|j| !j.is_empty()) {
        let names: Vec<String> = j.paths().iter().map(|p| p.display().to_string()).collect();
        log(&format!(
            "journal {}: {} finished episodes found, resuming",
            names.join(", "),
            j.len()
        ));
    }

    let mut rows = Vec::new();
    let mut timing = Vec::new();
    let mut finished = 0usize;
    for &variant in &req.variants {
        let spec = variant.spec();
        let t = Instant::now();
        let mut bp = match spec.planner {
            PlannerChoice::DemonstrationVideo => VariantPlanner::DemoVideo(Box::new(
                DemoVideoPlanner::new(gpu, &models, req.batch, req.opts.actions)?,
            )),
            PlannerChoice::Planner | PlannerChoice::PlannerNoAr => {
                let (planner, file) = if spec.planner == PlannerChoice::PlannerNoAr {
                    let unet = no_ar
                        .as_ref()
                        .ok_or_else(|| Error::Invalid("no-AR planner not loaded".into()))?;
                    (unet, PLANNER_NO_AR_FILE)
                } else {
                    (&models.planner, PLANNER_FILE)
                };
                let what = req.weights.join(file);
                VariantPlanner::Engine(Box::new(build_planner(
                    gpu, &models, planner, &what, variant, &opts, req.batch,
                )?))
            }
        };
        let compile_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let cpu0 = process_cpu_s();
        let mut pooled: Vec<EpisodeResult> = Vec::new();
        let mut resumed = 0usize;
        let mut played_plans = 0usize;
        for &task in &tasks {
            let examples = if out.is_some() { req.examples } else { 0 };
            let earlier = journal
                .as_ref()
                .map(|j| j.finished(variant.name(), &task.name()))
                .unwrap_or_default();
            let spec = EpisodeSpec {
                task,
                split,
                rules: req.rules,
                first_seed: TEST_SEED,
                episodes: req.episodes,
                shard: req.shard,
                noise_seed: opts.seed,
                image_size: models.image_size,
                give_region: spec.region == RegionSource::Given,
                examples,
                finished: earlier,
            };
            // `run_episodes` decides which journal episodes it takes; the callback sees only
            // the ones it plays.
            let mut played = 0usize;
            let (results, ex) = run_episodes(&spec, &mut bp, &mut |r| {
                if let Some(j) = journal.as_mut() {
                    // Example episodes are replayed for their GIFs: already there, not appended
                    // again, and a replay that differs says the run is not reproducible.
                    match j.get(variant.name(), &task.name(), r.seed) {
                        None => j.append(variant.name(), &task.name(), r)?,
                        Some(earlier) if !r.replays(earlier) => log(&format!(
                            "WARNING: {} {} seed {}: the replayed example episode differs \
                             from the journal's ({earlier:?} there, {r:?} now); other \
                             settings or another adapter wrote the journal?",
                            variant.name(),
                            task.name(),
                            r.seed
                        )),
                        Some(_) => {}
                    }
                }
                played += 1;
                played_plans += r.steps;
                progress(finished + played);
                Ok(())
            })?;
            finished += results.len();
            resumed += results.len() - played;
            progress(finished);
            rows.push(Row::new(variant, &task.name(), &results));
            pooled.extend(results);
            if let Some(dir) = out.as_ref() {
                write_examples(gpu, &models, dir.path(), variant, &task.name(), &ex)?;
            }
        }
        let run_ms = t.elapsed().as_secs_f64() * 1e3;
        let run_cpu_s = cpu0.zip(process_cpu_s()).map(|(a, b)| b - a);
        let all = Row::new(variant, ALL, &pooled);
        let played = all.episodes - resumed;
        timing.push(VariantTiming {
            variant: variant.name().into(),
            episodes: all.episodes,
            resumed,
            plans: played_plans,
            compile_ms,
            run_ms,
            run_cpu_s,
            episodes_per_min: played as f64 / (run_ms / 6e4).max(1e-9),
            stage_ms: bp.stage_ms(),
        });
        rows.push(all);
    }

    let outcome = EvalOutcome {
        rows,
        timing,
        adapter: gpu.adapter_name(),
    };
    if let Some(dir) = out {
        write_outputs(dir.path(), req, &outcome, &models)?;
        dir.commit()?;
    }
    Ok(outcome)
}

fn build_planner<'m>(
    gpu: &'m Gpu,
    models: &'m Models,
    planner: &'m UNet,
    what: &Path,
    variant: Variant,
    opts: &PlanOptions,
    batch: usize,
) -> Result<BatchPlanner<'m>> {
    let name = what.display().to_string();
    BatchPlanner::new(
        gpu,
        models,
        planner,
        &name,
        variant.region_source(),
        opts,
        batch,
    )
}

/// Decodes each example's active region (when psi made it) and frames, and writes its GIF.
fn write_examples(
    gpu: &Gpu,
    models: &Models,
    dir: &Path,
    variant: Variant,
    task: &str,
    examples: &[Example],
) -> Result<()> {
    if examples.is_empty() {
        return Ok(());
    }
    let sub = dir.join("examples");
    std::fs::create_dir_all(&sub).map_err(|e| Error::file(&sub, e.to_string()))?;
    for ex in examples {
        let p = &ex.plan;
        let [f, l, h, w] = p.latents.shape[..]
            .try_into()
            .map_err(|_| Error::shape("examples", format!("latents {:?}", p.latents.shape)))?;
        let mut lat = p.latents.clone().reshape([f, l, h, w])?;
        let decode_region = ex.given_region.is_none() && p.active_region.is_some();
        if let (true, Some(o)) = (decode_region, &p.active_region) {
            let mut data = o.data.clone();
            data.extend_from_slice(&lat.data);
            lat = crate::tensor::HostTensor::new([f + 1, l, h, w], data)?;
        }
        let images = decode_latents(gpu, models, &lat)?;
        let first = usize::from(decode_region);
        let region = match (&ex.given_region, decode_region) {
            (Some(r), _) => Some(r.clone()),
            (None, true) => Some(tensor_to_rgb(&images, 0)),
            (None, false) => None,
        };
        let side = images.shape[3];
        let imgs = ExampleImages {
            side,
            x0: ex.x0.clone(),
            region,
            frames: (first..first + f)
                .map(|k| tensor_to_rgb(&images, k))
                .collect(),
        };
        let name = format!(
            "{}_{}_ep{:03}.gif",
            variant.name(),
            short_task(task).replace(' ', "-").to_lowercase(),
            ex.episode
        );
        write_gif(&sub.join(name), &imgs)?;
    }
    Ok(())
}

fn write_outputs(
    dir: &Path,
    req: &EvalRequest,
    outcome: &EvalOutcome,
    models: &Models,
) -> Result<()> {
    let io = |p: &Path, e: &dyn std::fmt::Display| Error::file(p, e.to_string());
    let lines: Vec<String> = outcome
        .rows
        .iter()
        .map(|r| serde_json::to_string(r).map_err(|e| Error::Invalid(e.to_string())))
        .collect::<Result<_>>()?;
    let results = dir.join("results.jsonl");
    std::fs::write(&results, lines.join("\n") + "\n").map_err(|e| io(&results, &e))?;

    let title = format!(
        "SUCCESS RATE, {} EPISODES PER TASK, {} STEPS",
        req.episodes, req.opts.steps
    );
    let chart = dir.join("success.png");
    bar_chart(&outcome.rows, &title, &SUCCESS)
        .save(&chart)
        .map_err(|e| io(&chart, &e))?;
    if outcome.rows.iter().any(|r| r.right_pick_rate.is_some()) {
        let title = format!(
            "RIGHT-OBJECT GRASPS, % OF STEPS, {} EPISODES PER TASK",
            req.episodes
        );
        let chart = dir.join("grasps.png");
        bar_chart(&outcome.rows, &title, &RIGHT_PICKS)
            .save(&chart)
            .map_err(|e| io(&chart, &e))?;
    }

    let report = json!({
        "suite": req.suite,
        "rules": req.rules,
        "actions": req.opts.actions,
        "episodes": req.episodes,
        "shard": req.shard.to_string(),
        "first_seed": TEST_SEED,
        "variants": req.variants.iter().map(|v| v.name()).collect::<Vec<_>>(),
        "steps": req.opts.steps,
        "guidance": req.opts.guidance,
        "seed": req.opts.seed,
        "batch": req.batch,
        "adapter": outcome.adapter,
        "image_size": models.image_size,
        "weights": models.sources(),
        "weight_files": models.provenance,
        "timing": outcome.timing,
        "rows": outcome.rows,
    });
    let path = dir.join("report.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| io(&path, &e))?;
    std::fs::write(&path, text + "\n").map_err(|e| io(&path, &e))
}
