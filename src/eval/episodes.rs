//! The closed loop of one (variant, task): up to B episodes advance together, each plan call
//! covering one pick-and-place step of every episode still running. After each step the
//! episode replans from its new observation (the paper replans between pick-and-place steps)
//! until the task is solved or its step budget is spent; a finished episode's slot is refilled
//! with the next seed.
//!
//! Per step the oracle is asked what it would do from the same state: its six coarse actions
//! are the task loss's ground truth, and the object it would move gives the ground-truth
//! active mask (for the `gt-ar` variant).

use std::collections::BTreeMap;

use super::stats::task_loss;
use crate::error::Result;
use crate::pipeline::batch::{SceneInput, ScenePlan};
use crate::shard::Shard;
use crate::sim::env::{Action, Env};
use crate::sim::oracle;
use crate::sim::primitive::PickPlace;
use crate::sim::render::{Frame, ARM_ID};
use crate::sim::rules::Rules;
use crate::sim::tasks::{Split, TaskId};
use crate::sim::world::wrap_sym;

/// Something that plans a batch of scenes: the GPU pipeline, or a scripted stand-in in tests.
pub trait ScenePlanner {
    /// Most scenes per call.
    fn batch(&self) -> usize;
    /// One plan per scene, in order. `states` are the true states behind the scenes, for
    /// privileged stand-ins such as [`OraclePlanner`]; the engine's planners see only scenes.
    fn plan_scenes(&mut self, scenes: &[SceneInput], states: &[&Env]) -> Result<Vec<StepPlan>>;
}

/// What a planner returns for one scene.
#[derive(Debug, Clone)]
pub struct StepPlan {
    pub actions: Vec<Action>,
    /// The latents behind the actions, when the planner has them (kept for example GIFs).
    pub plan: Option<ScenePlan>,
}

/// What to run.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    pub task: TaskId,
    pub split: Split,
    /// Scoring, budgets and pick primitive of the simulator.
    pub rules: Rules,
    /// Scene seeds are `first_seed..first_seed + episodes`.
    pub first_seed: u64,
    pub episodes: usize,
    /// The share of the episodes (by index) this process plays; the others are left out.
    pub shard: Shard,
    /// Seeds the planners' noise; combined with the scene seed and step.
    pub noise_seed: u64,
    pub image_size: usize,
    /// Whether scenes carry the ground-truth active-region image.
    pub give_region: bool,
    /// Episodes (by index) whose first plan is kept as an example.
    pub examples: usize,
    /// Episodes finished by an earlier run (the journal), by scene seed: taken as they are,
    /// not played again, except example episodes, which are replayed for their plan.
    pub finished: BTreeMap<u64, EpisodeResult>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub steps: usize,
    pub reward: f32,
    pub success: bool,
    /// Sum and count of per-step task losses (steps where the oracle had a plan).
    pub loss_sum: f64,
    pub loss_steps: usize,
    /// Steps that began with an open goal; of them, those whose first grasp took any object,
    /// and those whose first grasp took an object an open goal moves (the paper's "picks the
    /// right object"). Journals written before these existed read 0, so they drop out of the
    /// rates instead of lowering them.
    #[serde(default)]
    pub pick_steps: usize,
    #[serde(default)]
    pub picks: usize,
    #[serde(default)]
    pub right_picks: usize,
    /// Placement error (mm) of every goal object the episode moved and let go, at its end
    /// ([`Env::placement_errors_mm`]). None in journals written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_mm: Option<Vec<f32>>,
    /// Per step with an oracle plan and six executed actions: how far the pick-and-place read
    /// from them ([`PickPlace::from_actions`]) is from the oracle's own from the same state.
    /// For oracle-video, whose video is the oracle's, this is the action decoding's error; for
    /// a planner it also counts a different (perhaps as good) choice of object or spot. None in
    /// journals written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_oracle: Option<Vec<StepError>>,
}

/// One step's executed pick-and-place against the oracle's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepError {
    /// xy distance of the pick (mm).
    pub pick_mm: f32,
    /// xy distance of the place (mm).
    pub place_mm: f32,
    /// Turn difference (degrees), modulo the symmetry of the object the oracle moves.
    pub turn_deg: f32,
}

impl StepError {
    /// `actions` (six coarse actions from `start`) against the oracle's `step` in `env`; None
    /// unless there are exactly six actions and the oracle's object is still in the scene.
    pub fn of(env: &Env, step: &oracle::Step, actions: &[Action]) -> Option<StepError> {
        let actions: &[Action; crate::sim::phases::PHASES] = actions.try_into().ok()?;
        let start = env.world.effector.pose();
        let read = PickPlace::from_actions(&start, actions);
        let object = env.world.index_of(step.object)?;
        let symmetry = env.world.objects[object].shape.symmetry();
        let xy_mm = |a: [f32; 3], b: [f32; 3]| 1e3 * (a[0] - b[0]).hypot(a[1] - b[1]);
        let truth = &step.primitive;
        Some(StepError {
            pick_mm: xy_mm(read.pick, truth.pick),
            place_mm: xy_mm(read.place, truth.place),
            turn_deg: wrap_sym(read.turn - truth.turn, symmetry)
                .abs()
                .to_degrees(),
        })
    }
}

impl EpisodeResult {
    /// Whether `self`, played again, came out as `earlier` did: fields an older journal line
    /// lacks are not compared.
    pub fn replays(&self, earlier: &EpisodeResult) -> bool {
        let placement_same =
            earlier.placement_mm.is_none() || earlier.placement_mm == self.placement_mm;
        let errors_same = earlier.vs_oracle.is_none() || earlier.vs_oracle == self.vs_oracle;
        let strip = |r: &EpisodeResult| EpisodeResult {
            placement_mm: None,
            vs_oracle: None,
            ..r.clone()
        };
        placement_same && errors_same && strip(self) == strip(earlier)
    }
}

/// An example plan: the observation, the active-region image the planner was given (gt-ar),
/// and the plan.
#[derive(Debug, Clone)]
pub struct Example {
    pub episode: usize,
    pub x0: Vec<u8>,
    pub given_region: Option<Vec<u8>>,
    pub plan: ScenePlan,
}

struct Slot {
    index: usize,
    env: Env,
    loss_sum: f64,
    loss_steps: usize,
    pick_steps: usize,
    picks: usize,
    right_picks: usize,
    vs_oracle: Vec<StepError>,
}

/// Pixels of `object` in the frame, arm excluded, as 0/1.
pub fn object_mask(frame: &Frame, object: u8) -> Vec<u8> {
    frame
        .ids
        .iter()
        .map(|&i| u8::from(i == object && i != ARM_ID))
        .collect()
}

/// o = x0 * M + white * (1 - M) on RGB8 (the rule `ardup-gpu label` writes).
pub fn region_image(x0: &[u8], mask: &[u8]) -> Vec<u8> {
    (0..x0.len())
        .map(|k| if mask[k / 3] != 0 { x0[k] } else { 255 })
        .collect()
}

/// Noise seed of one plan: a SplitMix64 chain over (noise seed, scene seed, step), so each
/// plan's noise is fixed by what it plans for, not by batch order.
pub fn plan_seed(noise_seed: u64, scene_seed: u64, step: usize) -> u64 {
    let mut z = noise_seed;
    for v in [scene_seed, step as u64] {
        z = splitmix(z ^ splitmix(v));
    }
    z
}

fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One step's scene and the oracle's choice from the same state.
fn scene_of(spec: &EpisodeSpec, env: &Env) -> (SceneInput, Option<oracle::Step>) {
    let frame = env.observe(spec.image_size);
    let demo = oracle::plan_step(env);
    let region = spec.give_region.then(|| {
        let mask = demo
            .as_ref()
            .map(|p| object_mask(&frame, p.object))
            .unwrap_or_else(|| vec![0; frame.ids.len()]);
        region_image(&frame.image.data, &mask)
    });
    let scene = SceneInput {
        x0: frame.image.data,
        instruction: env.instruction().to_string(),
        region,
        seed: plan_seed(spec.noise_seed, env.seed, env.steps),
        start_pose: env.world.effector.pose(),
    };
    (scene, demo)
}

/// Runs every episode of `spec` not in `spec.finished`; `done` is called after each episode
/// played here (an error from it stops the run). Results, played or taken from
/// `spec.finished`, are in seed order.
pub fn run_episodes(
    spec: &EpisodeSpec,
    planner: &mut dyn ScenePlanner,
    done: &mut dyn FnMut(&EpisodeResult) -> Result<()>,
) -> Result<(Vec<EpisodeResult>, Vec<Example>)> {
    let batch = planner.batch().max(1);
    let mut results: Vec<Option<EpisodeResult>> = vec![None; spec.episodes];
    let mut examples = Vec::new();
    let mut next = 0usize;
    let mut active: Vec<Slot> = Vec::with_capacity(batch);
    loop {
        while active.len() < batch && next < spec.episodes {
            if !spec.shard.owns(next) {
                next += 1;
                continue;
            }
            let seed = spec.first_seed + next as u64;
            if let Some(r) = spec.finished.get(&seed).filter(|_| next >= spec.examples) {
                results[next] = Some(r.clone());
                next += 1;
                continue;
            }
            let env = Env::reset(spec.task, spec.split, seed, spec.rules)?;
            active.push(Slot {
                index: next,
                env,
                loss_sum: 0.0,
                loss_steps: 0,
                pick_steps: 0,
                picks: 0,
                right_picks: 0,
                vs_oracle: Vec::new(),
            });
            next += 1;
        }
        // An episode can be over before its first plan only if its scene is already solved.
        let (finished, running): (Vec<Slot>, Vec<Slot>) =
            active.into_iter().partition(|s| s.env.done());
        active = running;
        for s in finished {
            finish(s, &mut results, done)?;
        }
        if active.is_empty() {
            if next >= spec.episodes {
                break;
            }
            continue;
        }
        let (scenes, demos): (Vec<SceneInput>, Vec<Option<oracle::Step>>) =
            active.iter().map(|s| scene_of(spec, &s.env)).unzip();
        let states: Vec<&Env> = active.iter().map(|s| &s.env).collect();
        let plans = planner.plan_scenes(&scenes, &states)?;
        for ((slot, plan), (scene, demo)) in active
            .iter_mut()
            .zip(plans)
            .zip(scenes.into_iter().zip(demos))
        {
            if let Some(step) = &demo {
                let truth = step.motion(&slot.env).coarse();
                if let Some(l) = task_loss(&plan.actions, &truth) {
                    slot.loss_sum += l;
                    slot.loss_steps += 1;
                }
                slot.vs_oracle
                    .extend(StepError::of(&slot.env, step, &plan.actions));
            }
            let first_step = slot.env.steps == 0;
            let wanted = slot.env.wanted_objects();
            let grasps_before = slot.env.grasps.len();
            slot.env.execute(&plan.actions);
            if !wanted.is_empty() {
                slot.pick_steps += 1;
                if let Some(first) = slot.env.grasps.get(grasps_before) {
                    slot.picks += 1;
                    slot.right_picks += usize::from(wanted.contains(first));
                }
            }
            if first_step && slot.index < spec.examples {
                if let Some(p) = plan.plan {
                    examples.push(Example {
                        episode: slot.index,
                        x0: scene.x0,
                        given_region: scene.region,
                        plan: p,
                    });
                }
            }
        }
    }
    examples.sort_by_key(|e| e.episode);
    let results = results.into_iter().flatten().collect();
    Ok((results, examples))
}

fn finish(
    s: Slot,
    results: &mut [Option<EpisodeResult>],
    done: &mut dyn FnMut(&EpisodeResult) -> Result<()>,
) -> Result<()> {
    let r = EpisodeResult {
        seed: s.env.seed,
        steps: s.env.steps,
        reward: s.env.reward,
        success: s.env.reward > 0.99,
        loss_sum: s.loss_sum,
        loss_steps: s.loss_steps,
        pick_steps: s.pick_steps,
        picks: s.picks,
        right_picks: s.right_picks,
        placement_mm: Some(s.env.placement_errors_mm()),
        vs_oracle: Some(s.vs_oracle),
    };
    done(&r)?;
    results[s.index] = Some(r);
    Ok(())
}

/// The scripted oracle as a planner (privileged: it reads the true states). The eval loop's
/// own check: its task loss must be 0 and its success that of `sim eval --policy oracle`.
pub struct OraclePlanner {
    pub batch: usize,
}

impl ScenePlanner for OraclePlanner {
    fn batch(&self) -> usize {
        self.batch
    }

    fn plan_scenes(&mut self, _scenes: &[SceneInput], states: &[&Env]) -> Result<Vec<StepPlan>> {
        Ok(states
            .iter()
            .map(|env| StepPlan {
                actions: oracle::plan(env).map(|p| p.coarse()).unwrap_or_default(),
                plan: None,
            })
            .collect())
    }
}
