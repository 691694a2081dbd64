//! Episode files and dataset collection.
//!
//! One file per pick-and-place step, `{task}-s{seed:06}-p{step:02}.safetensors`, holding
//! - `frames`        u8  [7, H, W, 3]: x0 and the 6 frames after each coarse action,
//! - `actions`       f32 [6, 7]: coarse actions between those frames (sums of dense deltas,
//!   suction = state at the segment end); executing them from x0's state redoes the step,
//! - `dense_actions` f32 [48, 7]: the oracle's dense trajectory (8 per segment),
//! - `active_mask`   u8  [H, W]: 1 on pixels of the object this step moves, in x0, arm excluded,
//! - `object_ids`    u8  [H, W]: per-pixel object ids in x0 (0 table, 255 arm),
//!
//! and one metadata entry `episode` holding a JSON object (see [`EpisodeMeta`]). A single JSON
//! string is used because safetensors writes its metadata map in hash order, which would make
//! files differ between runs. Python: `safetensors.numpy.load_file(p)` for the tensors and
//! `json.loads(safe_open(p, "np").metadata()["episode"])` for the metadata.

use super::env::{Action, Env};
use super::oracle;
use super::phases::{PHASES, PHASE_STEPS};
use super::render::{Frame, ARM_ID};
use super::rules::Rules;
use super::tasks::{alternative, sample, Probe, Split, TaskId};
use crate::error::{Error, Result};
use crate::shard::Shard;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "ardup-sim-episode";
pub const VERSION: u32 = 1;
pub const FRAMES: usize = PHASES + 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub format: String,
    pub version: u32,
    pub task: String,
    pub family_variant: String,
    pub split: String,
    pub seed: u64,
    /// The rules the scene was sampled and scored under (files written before rules existed
    /// read `strict`).
    #[serde(default = "Rules::legacy")]
    pub rules: Rules,
    /// Index of this pick-and-place within the task instance, and how many the instance has.
    pub step: usize,
    pub steps_total: usize,
    pub instruction: String,
    pub size: usize,
    /// Object ids moved in this step (the active region).
    pub moved: Vec<u8>,
    /// Rotational symmetry order of each moved object (a turn by 2 pi / k looks the same; 0 =
    /// round, any turn): what an IDM needs to score a yaw modulo the object's symmetry. Empty
    /// in files written before it existed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub moved_symmetry: Vec<u32>,
    /// Task reward before and after this step.
    pub reward_before: f32,
    pub reward_after: f32,
    /// Set when the instruction is not the task's own but an alternative on the same scene
    /// (`sim collect --instructions alternative`), and how it differs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe: Option<Probe>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub frames: Vec<u8>,
    pub actions: Vec<Action>,
    pub dense: Vec<Action>,
    pub active_mask: Vec<u8>,
    pub object_ids: Vec<u8>,
}

/// Runs the oracle on one task instance; one episode per pick-and-place, and the final reward.
pub fn demonstrate(
    task: TaskId,
    split: Split,
    seed: u64,
    size: usize,
    rules: Rules,
) -> Result<(Vec<Episode>, f32)> {
    demonstrate_in(Env::reset(task, split, seed, rules)?, size)
}

/// [`demonstrate`] from a given environment (a scene with other goals, say).
pub fn demonstrate_in(mut env: Env, size: usize) -> Result<(Vec<Episode>, f32)> {
    let (task, split, seed, rules) = (env.task, env.split, env.seed, env.rules);
    let mut eps = Vec::new();
    let mut staged = Vec::new();
    while !env.done() {
        let Some(plan) = oracle::plan(&env) else {
            break;
        };
        let x0 = env.observe(size);
        let instruction = env.instruction().to_string();
        let before = env.reward;
        let symmetry = env
            .world
            .index_of(plan.object)
            .map_or(1, |i| env.world.objects[i].shape.symmetry());
        let mut frames = x0.image.data.clone();
        frames.extend(play_coarse_frames(&mut env, &plan, size));
        // The dense actions ran above; an empty chunk just closes the step and scores it.
        let after = env.execute(&[]);
        staged.push((plan, x0, frames, instruction, before, after, symmetry));
    }
    let total = staged.len();
    for (step, (plan, x0, frames, instruction, before, after, symmetry)) in
        staged.into_iter().enumerate()
    {
        eps.push(Episode {
            meta: EpisodeMeta {
                format: FORMAT.into(),
                version: VERSION,
                task: task.name(),
                family_variant: format!("{:?}/{}", task.family, task.variant.name()),
                split: split.name().into(),
                seed,
                rules,
                step,
                steps_total: total,
                instruction,
                size,
                moved: vec![plan.object],
                moved_symmetry: vec![symmetry],
                reward_before: before,
                reward_after: after,
                probe: None,
            },
            active_mask: mask_of(&x0, plan.object),
            object_ids: x0.ids,
            frames,
            actions: plan.coarse(),
            dense: plan.dense,
        });
    }
    Ok((eps, env.reward))
}

/// Runs the plan's dense actions and returns the frame (RGB8) after each coarse segment: the
/// six frames a demonstration records after x0. The step is not scored (see `Env::execute`).
pub fn play_coarse_frames(env: &mut Env, plan: &oracle::Plan, size: usize) -> Vec<u8> {
    let mut frames = Vec::new();
    for seg in plan.dense.chunks(PHASE_STEPS) {
        for a in seg {
            env.step(a);
        }
        frames.extend_from_slice(&env.observe(size).image.data);
    }
    frames
}

fn mask_of(x0: &Frame, object: u8) -> Vec<u8> {
    x0.ids
        .iter()
        .map(|&i| u8::from(i == object && i != ARM_ID))
        .collect()
}

pub fn file_name(meta: &EpisodeMeta) -> String {
    format!(
        "{}-s{:06}-p{:02}.safetensors",
        meta.task, meta.seed, meta.step
    )
}

fn f32_bytes(a: &[Action]) -> Vec<u8> {
    a.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
}

impl Episode {
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let s = self.meta.size;
        let act = f32_bytes(&self.actions);
        let dense = f32_bytes(&self.dense);
        let tensors = vec![
            (
                "frames",
                view(Dtype::U8, vec![FRAMES, s, s, 3], &self.frames)?,
            ),
            (
                "actions",
                view(Dtype::F32, vec![self.actions.len(), 7], &act)?,
            ),
            (
                "dense_actions",
                view(Dtype::F32, vec![self.dense.len(), 7], &dense)?,
            ),
            (
                "active_mask",
                view(Dtype::U8, vec![s, s], &self.active_mask)?,
            ),
            ("object_ids", view(Dtype::U8, vec![s, s], &self.object_ids)?),
        ];
        let meta = serde_json::to_string(&self.meta).map_err(|e| Error::Invalid(e.to_string()))?;
        let info = HashMap::from([("episode".to_string(), meta)]);
        safetensors::serialize(tensors, Some(info))
            .map_err(|e| Error::Invalid(format!("serialising episode: {e}")))
    }

    /// Writes to a temporary name in the same folder, then renames, so a crash never leaves a
    /// half-written episode under its final name.
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    pub fn load(path: &Path) -> Result<Episode> {
        let bytes =
            std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
        Self::from_bytes(&bytes).map_err(|m| Error::file(path, m))
    }

    fn from_bytes(bytes: &[u8]) -> std::result::Result<Episode, String> {
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format!("not a safetensors file: {e}"))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| format!("corrupted or truncated safetensors: {e}"))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("episode"))
            .ok_or("metadata entry `episode` missing")?;
        let meta: EpisodeMeta =
            serde_json::from_str(json).map_err(|e| format!("metadata `episode`: {e}"))?;
        if meta.format != FORMAT || meta.version != VERSION {
            return Err(format!(
                "format {:?} v{} is not {FORMAT} v{VERSION}",
                meta.format, meta.version
            ));
        }
        let s = meta.size;
        let frames = tensor(&st, "frames", Dtype::U8, &[FRAMES, s, s, 3])?;
        let actions = actions(&tensor(&st, "actions", Dtype::F32, &[PHASES, 7])?);
        let dense = actions_any(&st, "dense_actions")?;
        let active_mask = tensor(&st, "active_mask", Dtype::U8, &[s, s])?;
        let object_ids = tensor(&st, "object_ids", Dtype::U8, &[s, s])?;
        Ok(Episode {
            meta,
            frames,
            actions,
            dense,
            active_mask,
            object_ids,
        })
    }

    /// Frame `k` as an RGB image.
    pub fn frame(&self, k: usize) -> super::render::Image {
        let s = self.meta.size;
        let n = s * s * 3;
        super::render::Image {
            width: s,
            height: s,
            data: self.frames[k * n..(k + 1) * n].to_vec(),
        }
    }
}

fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
    TensorView::new(dtype, shape, data).map_err(|e| Error::Invalid(format!("episode tensor: {e}")))
}

fn tensor(
    st: &SafeTensors,
    name: &str,
    dtype: Dtype,
    shape: &[usize],
) -> std::result::Result<Vec<u8>, String> {
    let t = st
        .tensor(name)
        .map_err(|e| format!("tensor `{name}`: {e}"))?;
    if t.dtype() != dtype || t.shape() != shape {
        return Err(format!(
            "tensor `{name}`: expected {dtype:?} {shape:?}, found {:?} {:?}",
            t.dtype(),
            t.shape()
        ));
    }
    Ok(t.data().to_vec())
}

fn actions_any(st: &SafeTensors, name: &str) -> std::result::Result<Vec<Action>, String> {
    let t = st
        .tensor(name)
        .map_err(|e| format!("tensor `{name}`: {e}"))?;
    if t.dtype() != Dtype::F32 || t.shape().len() != 2 || t.shape()[1] != 7 {
        return Err(format!(
            "tensor `{name}`: expected F32 [N, 7], found {:?} {:?}",
            t.dtype(),
            t.shape()
        ));
    }
    Ok(actions(t.data()))
}

fn actions(bytes: &[u8]) -> Vec<Action> {
    bytes
        .chunks_exact(28)
        .map(|c| {
            std::array::from_fn(|k| {
                f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])
            })
        })
        .collect()
}

/// Writes `bytes` to a temporary name beside `path`, then renames it into place; on any
/// failure (a full disk) the temporary is removed, so nothing half-written stays behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let _interrupt = crate::interrupt::Guard::register(&tmp);
    let written = std::fs::write(&tmp, bytes)
        .map_err(|e| Error::file(&tmp, format!("cannot write: {e}")))
        .and_then(|()| {
            std::fs::rename(&tmp, path).map_err(|e| {
                Error::file(path, format!("cannot rename from {}: {e}", tmp.display()))
            })
        });
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Per-dimension statistics of the coarse actions, for normalisation. Roll and pitch are always
/// 0 (top-down suction), so their std is 0: normalise with a floor on std.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionStats {
    pub count: usize,
    pub mean: [f64; 7],
    pub std: [f64; 7],
    pub min: [f64; 7],
    pub max: [f64; 7],
}

#[derive(Debug, Default, Clone)]
struct StatsAcc {
    n: usize,
    sum: [f64; 7],
    sq: [f64; 7],
    min: [f64; 7],
    max: [f64; 7],
}

impl StatsAcc {
    fn add(&mut self, a: &Action) {
        for (k, &x) in a.iter().enumerate() {
            let v = f64::from(x);
            if self.n == 0 {
                self.min[k] = v;
                self.max[k] = v;
            }
            self.sum[k] += v;
            self.sq[k] += v * v;
            self.min[k] = self.min[k].min(v);
            self.max[k] = self.max[k].max(v);
        }
        self.n += 1;
    }

    fn finish(&self) -> ActionStats {
        let n = self.n.max(1) as f64;
        let mean = std::array::from_fn(|k| self.sum[k] / n);
        let std =
            std::array::from_fn(|k| (self.sq[k] / n - (self.sum[k] / n).powi(2)).max(0.0).sqrt());
        ActionStats {
            count: self.n,
            mean,
            std,
            min: self.min,
            max: self.max,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskCount {
    pub task: String,
    pub instances: usize,
    pub episodes: usize,
    /// Instances whose demonstration did not reach reward > 0.99 (not written; CLIPort keeps
    /// only successful demos).
    pub rejected: usize,
    /// `--instructions alternative`: instances whose scene has no alternative instruction
    /// (not written).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub without_alternative: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Which instruction each collected scene is demonstrated under.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Instructions {
    /// The task's own.
    #[default]
    Task,
    /// [`alternative`]'s: another object named on the same scene, so that with a `Task`
    /// collection of the same seeds every first episode has a twin with the same first frame
    /// and another instruction and active region (the grounding probe).
    Alternative,
}

impl Instructions {
    pub fn parse(s: &str) -> Result<Instructions> {
        match s {
            "task" => Ok(Instructions::Task),
            "alternative" => Ok(Instructions::Alternative),
            _ => Err(Error::Invalid(format!(
                "instructions {s:?}: expected `task` or `alternative`"
            ))),
        }
    }

    fn is_task(&self) -> bool {
        *self == Instructions::Task
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Index {
    pub format: String,
    pub version: u32,
    pub suite: String,
    pub split: String,
    pub seed: u64,
    #[serde(default = "Rules::legacy")]
    pub rules: Rules,
    pub size: usize,
    pub instances: usize,
    pub episodes: usize,
    pub rejected: usize,
    pub tasks: Vec<TaskCount>,
    pub action_stats: ActionStats,
    pub files: Vec<String>,
    /// Set in a shard's index (`sim collect --shard`); `sim merge` of all shards gives the
    /// unsharded index, without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    #[serde(default, skip_serializing_if = "Instructions::is_task")]
    pub instructions: Instructions,
}

pub struct CollectSpec<'a> {
    pub suite: &'a str,
    pub tasks: Vec<TaskId>,
    pub split: Split,
    pub instances: usize,
    pub seed: u64,
    pub size: usize,
    pub rules: Rules,
    /// The instances (by index) this run collects.
    pub shard: Shard,
    pub instructions: Instructions,
    pub out: &'a Path,
}

/// Collects `instances` task instances round-robin over the tasks (instance i: task i mod n,
/// seed = seed + i) and writes their episodes and `index.json`. `progress` is called after
/// each instance. On an error (a full disk) the episode files this call wrote are removed
/// again, and so they are on SIGINT/SIGTERM (registered with [`crate::interrupt`] until the
/// index is written): a folder holds a whole dataset with its index, or none of it.
pub fn collect(spec: &CollectSpec, progress: &mut dyn FnMut(usize)) -> Result<Index> {
    let mut files = Vec::new();
    let mut guards = Vec::new();
    let result = collect_into(spec, progress, &mut files, &mut guards);
    if result.is_err() {
        for f in &files {
            let _ = std::fs::remove_file(spec.out.join(f));
        }
    }
    // Newest first, so each unregistration is O(1).
    while guards.pop().is_some() {}
    result
}

fn collect_into(
    spec: &CollectSpec,
    progress: &mut dyn FnMut(usize),
    files: &mut Vec<String>,
    guards: &mut Vec<crate::interrupt::Guard>,
) -> Result<Index> {
    let mut counts: Vec<TaskCount> = spec
        .tasks
        .iter()
        .map(|t| TaskCount {
            task: t.name(),
            instances: 0,
            episodes: 0,
            rejected: 0,
            without_alternative: 0,
        })
        .collect();
    let mut stats = StatsAcc::default();
    for i in (0..spec.instances).filter(|&i| spec.shard.owns(i)) {
        let ti = i % spec.tasks.len();
        let seed = spec.seed + i as u64;
        let (task, split, rules) = (spec.tasks[ti], spec.split, spec.rules);
        counts[ti].instances += 1;
        let (eps, reward) = match spec.instructions {
            Instructions::Task => demonstrate(task, split, seed, spec.size, rules)?,
            Instructions::Alternative => {
                let Some((scene, probe)) =
                    alternative(task, &sample(task, split, seed, rules)?, rules)
                else {
                    counts[ti].without_alternative += 1;
                    progress(i + 1);
                    continue;
                };
                let env = Env::with_scene(task, split, seed, rules, scene);
                let (mut eps, reward) = demonstrate_in(env, spec.size)?;
                eps.iter_mut().for_each(|e| e.meta.probe = Some(probe));
                (eps, reward)
            }
        };
        if reward <= 0.99 {
            counts[ti].rejected += 1;
        } else {
            for ep in &eps {
                let name = file_name(&ep.meta);
                guards.push(crate::interrupt::Guard::register(&spec.out.join(&name)));
                ep.save(&spec.out.join(&name))?;
                ep.actions.iter().for_each(|a| stats.add(a));
                files.push(name);
            }
            counts[ti].episodes += eps.len();
        }
        progress(i + 1);
    }
    let index = Index {
        format: "ardup-sim-index".into(),
        version: VERSION,
        suite: spec.suite.into(),
        split: spec.split.name().into(),
        seed: spec.seed,
        rules: spec.rules,
        size: spec.size,
        instances: counts.iter().map(|c| c.instances).sum(),
        episodes: files.len(),
        rejected: counts.iter().map(|c| c.rejected).sum(),
        tasks: counts,
        action_stats: stats.finish(),
        files: files.clone(),
        shard: (!spec.shard.is_whole()).then_some(spec.shard),
        instructions: spec.instructions,
    };
    let json = serde_json::to_string_pretty(&index).map_err(|e| Error::Invalid(e.to_string()))?;
    write_atomic(&spec.out.join("index.json"), json.as_bytes())?;
    Ok(index)
}

/// Reads a dataset folder's `index.json`.
pub fn read_index(dir: &Path) -> Result<Index> {
    let path = dir.join("index.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| Error::file(&path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| Error::file(&path, format!("not a dataset index: {e}")))
}

/// Merges the folders of every shard of one `sim collect` (`--shard 1/N` .. `N/N`, same
/// suite, split, seed, size and rules) into `out`: the episode files copied, and one index,
/// byte for byte the one an unsharded run writes (files and action statistics in instance
/// order). `out` must exist and be empty of episode files.
pub fn merge(shards: &[PathBuf], out: &Path) -> Result<Index> {
    let indexes: Vec<Index> = shards
        .iter()
        .map(|d| read_index(d))
        .collect::<Result<_>>()?;
    let first = indexes
        .first()
        .ok_or_else(|| Error::Invalid("sim merge: no shard folders given".into()))?;
    let count = first.shard.map_or(1, |s| s.count);
    let mut seen = vec![false; count];
    for (dir, ix) in shards.iter().zip(&indexes) {
        let same = ix.suite == first.suite
            && ix.split == first.split
            && ix.seed == first.seed
            && ix.size == first.size
            && ix.rules == first.rules
            && ix.instructions == first.instructions
            && ix
                .tasks
                .iter()
                .map(|t| &t.task)
                .eq(first.tasks.iter().map(|t| &t.task));
        if !same {
            return Err(Error::file(
                dir,
                format!(
                    "a shard of another collection (suite {} split {} seed {} size {} rules {}, \
                     against {} {} {} {} {} in {})",
                    ix.suite,
                    ix.split,
                    ix.seed,
                    ix.size,
                    ix.rules,
                    first.suite,
                    first.split,
                    first.seed,
                    first.size,
                    first.rules,
                    shards[0].display()
                ),
            ));
        }
        let s = ix.shard.ok_or_else(|| {
            Error::file(
                dir,
                "not a shard (its index names no --shard); nothing to merge",
            )
        })?;
        if s.count != count || seen[s.index - 1] {
            return Err(Error::file(
                dir,
                format!("shard {s} given twice or of another split than {count} shards"),
            ));
        }
        seen[s.index - 1] = true;
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(Error::Invalid(format!(
            "sim merge: shard {}/{count} is missing",
            missing + 1
        )));
    }
    // Instance order: seeds are `seed + instance`, steps in order within an instance.
    let mut files: Vec<(u64, usize, String, &Path)> = Vec::new();
    for (dir, ix) in shards.iter().zip(&indexes) {
        for f in &ix.files {
            let ep = Episode::load(&dir.join(f))?;
            files.push((ep.meta.seed, ep.meta.step, f.clone(), dir.as_path()));
        }
    }
    files.sort();
    let mut stats = StatsAcc::default();
    for (_, _, name, dir) in &files {
        let ep = Episode::load(&dir.join(name))?;
        ep.actions.iter().for_each(|a| stats.add(a));
        let to = out.join(name);
        std::fs::copy(dir.join(name), &to)
            .map_err(|e| Error::file(&to, format!("cannot copy: {e}")))?;
    }
    let tasks = first
        .tasks
        .iter()
        .map(|t| {
            let of = |f: fn(&TaskCount) -> usize| -> usize {
                indexes
                    .iter()
                    .flat_map(|ix| ix.tasks.iter().filter(|u| u.task == t.task))
                    .map(f)
                    .sum()
            };
            TaskCount {
                task: t.task.clone(),
                instances: of(|u| u.instances),
                episodes: of(|u| u.episodes),
                rejected: of(|u| u.rejected),
                without_alternative: of(|u| u.without_alternative),
            }
        })
        .collect::<Vec<_>>();
    let index = Index {
        format: first.format.clone(),
        version: first.version,
        suite: first.suite.clone(),
        split: first.split.clone(),
        seed: first.seed,
        rules: first.rules,
        size: first.size,
        instances: indexes.iter().map(|ix| ix.instances).sum(),
        episodes: files.len(),
        rejected: indexes.iter().map(|ix| ix.rejected).sum(),
        tasks,
        action_stats: stats.finish(),
        files: files.into_iter().map(|f| f.2).collect(),
        shard: None,
        instructions: first.instructions,
    };
    let json = serde_json::to_string_pretty(&index).map_err(|e| Error::Invalid(e.to_string()))?;
    write_atomic(&out.join("index.json"), json.as_bytes())?;
    Ok(index)
}
