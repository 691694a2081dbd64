//! Policy interface for evaluation, the oracle and random policies, and the evaluation loop.

use super::env::{Action, Env};
use super::oracle;
use super::render::Image;
use super::rng::Rng;
use super::rules::Rules;
use super::tasks::{Split, TaskId};
use crate::error::Result;

/// Frame and instruction in, an action chunk out; the environment executes the chunk open-loop
/// as one pick-and-place step, then the policy is asked again with the new observation.
pub trait Policy {
    fn act(&mut self, frame: &Image, instruction: &str) -> Vec<Action>;
}

/// The scripted oracle. It is privileged: at construction it takes a copy of the environment's
/// true state and afterwards keeps that copy in step by executing its own chunks on it. The
/// environment is deterministic and runs exactly those chunks, so the copy stays identical to
/// the real state without the evaluation loop sharing anything mutable with the policy. The
/// frame and instruction are ignored.
pub struct OraclePolicy {
    mirror: Env,
    noise: Option<(ActionNoise, Rng)>,
}

/// Gaussian errors added to the oracle's pick-and-place: the precision an action decoder must
/// reach, measured by how the oracle's success falls as they grow. Heights are left exact
/// because CLIPort's primitive descends until contact.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ActionNoise {
    /// Standard deviation (metres) of the error on each of x and y of the pick and the place.
    pub xy: f32,
    /// Standard deviation (radians) of the error on the turn between them.
    pub yaw: f32,
}

impl OraclePolicy {
    pub fn new(env: &Env) -> Self {
        OraclePolicy {
            mirror: env.clone(),
            noise: None,
        }
    }

    /// The oracle with `noise` on every step, drawn from a stream seeded by the scene's seed,
    /// so the same scene and noise give the same episode.
    pub fn noisy(env: &Env, noise: ActionNoise) -> Self {
        OraclePolicy {
            mirror: env.clone(),
            noise: Some((noise, Rng::for_name("oracle-noise", env.seed))),
        }
    }
}

impl Policy for OraclePolicy {
    fn act(&mut self, _frame: &Image, _instruction: &str) -> Vec<Action> {
        let Some(mut step) = oracle::plan_step(&self.mirror) else {
            return Vec::new();
        };
        if let Some((noise, rng)) = &mut self.noise {
            let p = &mut step.primitive;
            for xy in [&mut p.pick, &mut p.place] {
                xy[0] += noise.xy * rng.normal();
                xy[1] += noise.xy * rng.normal();
            }
            p.turn += noise.yaw * rng.normal();
        }
        let chunk = step.motion(&self.mirror).coarse();
        self.mirror.execute(&chunk);
        chunk
    }
}

/// Uniform random chunks of six actions in roughly the oracle's range of motion.
pub struct RandomPolicy {
    rng: Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        RandomPolicy {
            rng: Rng::new(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn act(&mut self, _frame: &Image, _instruction: &str) -> Vec<Action> {
        (0..super::phases::PHASES)
            .map(|_| {
                let r = &mut self.rng;
                [
                    r.range(-0.15, 0.15),
                    r.range(-0.15, 0.15),
                    r.range(-0.1, 0.1),
                    0.0,
                    0.0,
                    r.range(-0.5, 0.5),
                    if r.unit() < 0.5 { 1.0 } else { 0.0 },
                ]
            })
            .collect()
    }
}

/// Builds a policy for a freshly reset environment (the oracle copies its state from it).
pub type PolicyFactory<'a> = dyn FnMut(&Env) -> Box<dyn Policy> + 'a;

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TaskScore {
    pub task: String,
    pub rules: Rules,
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_reward: f64,
}

/// Runs `episodes` episodes of `task` with seeds `seed..seed+episodes`: reset, then observe,
/// act, execute until done or the task's step limit. Success = total reward > 0.99.
pub fn evaluate(
    task: TaskId,
    split: Split,
    seed: u64,
    episodes: usize,
    size: usize,
    rules: Rules,
    make: &mut PolicyFactory,
) -> Result<TaskScore> {
    let (mut successes, mut total) = (0usize, 0.0f64);
    for k in 0..episodes as u64 {
        let mut env = Env::reset(task, split, seed + k, rules)?;
        let mut policy = make(&env);
        while !env.done() {
            let frame = env.observe(size);
            let chunk = policy.act(&frame.image, env.instruction());
            env.execute(&chunk);
        }
        successes += usize::from(env.reward > 0.99);
        total += f64::from(env.reward);
    }
    let n = episodes.max(1) as f64;
    Ok(TaskScore {
        task: task.name(),
        rules,
        episodes,
        success_rate: successes as f64 / n,
        mean_reward: total / n,
    })
}
