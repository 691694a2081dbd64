//! The environment: kinematic stepping with 7-d delta actions, task progress and reward.
//!
//! Action layout (BridgeData v2 delta end-effector): `[dx, dy, dz, droll, dpitch, dyaw,
//! suction]` in metres and radians. A step first moves the tool tip by the deltas, then applies
//! the suction command (`> 0.5` = on), so a suction toggle always happens at the end of a move:
//! a coarse action that sums many small moves still grasps and releases where the dense motion
//! ended. The suction cup points straight down, so roll and pitch are accepted but ignored.

use super::render::{render, Frame};
use super::tasks::{sample, Check, Scene, Split, TaskId};
use super::world::{wrap_sym, Held, Kind, World};
use crate::error::Result;

pub type Action = [f32; 7];

/// How far above or into an object's top surface the tool tip may be for a grasp to take.
pub const GRASP_ABOVE: f32 = 0.006;
pub const GRASP_BELOW: f32 = 0.012;
/// Yaw tolerance of pose goals (CLIPort: 15 degrees).
pub const YAW_TOL: f32 = 15.0 * std::f32::consts::PI / 180.0;
/// Fraction of an object's footprint that must lie inside a region.
pub const ZONE_FRACTION: f32 = 0.9;

#[derive(Debug, Clone)]
pub struct Env {
    pub task: TaskId,
    pub split: Split,
    pub seed: u64,
    pub world: World,
    pub scene: Scene,
    /// Sequential tasks: index of the goal being worked on.
    pub goal_index: usize,
    /// Pick-and-place steps (policy calls) taken.
    pub steps: usize,
    pub reward: f32,
    /// Ids of the objects picked up so far, in order.
    pub grasps: Vec<u8>,
}

impl Env {
    pub fn reset(task: TaskId, split: Split, seed: u64) -> Result<Env> {
        let scene = sample(task, split, seed)?;
        Ok(Env {
            task,
            split,
            seed,
            world: World::new(scene.objects.clone()),
            scene,
            goal_index: 0,
            steps: 0,
            reward: 0.0,
            grasps: Vec::new(),
        })
    }

    pub fn observe(&self, size: usize) -> Frame {
        render(&self.world, size)
    }

    /// The current instruction: per goal for sequential tasks, one for the episode otherwise.
    pub fn instruction(&self) -> &str {
        if self.scene.sequential {
            let k = self.goal_index.min(self.scene.goals.len() - 1);
            &self.scene.goals[k].instruction
        } else {
            &self.scene.instruction
        }
    }

    pub fn done(&self) -> bool {
        self.reward > 0.99 || self.steps >= self.scene.max_steps
    }

    /// One low-level action.
    pub fn step(&mut self, a: &Action) {
        let e = &mut self.world.effector;
        // Non-finite deltas (a broken policy) are treated as no motion rather than poisoning
        // the state.
        for (p, d) in e.pos.iter_mut().zip(&a[..3]) {
            *p += if d.is_finite() { *d } else { 0.0 };
        }
        e.pos[0] = e.pos[0].clamp(-0.05, 0.55);
        e.pos[1] = e.pos[1].clamp(-0.05, 0.55);
        e.pos[2] = e.pos[2].clamp(0.0, 0.3);
        if a[5].is_finite() {
            e.yaw += a[5];
        }
        self.carry();
        let on = a[6] > 0.5;
        match (on, self.world.held.is_some()) {
            (true, false) => self.grasp(),
            (false, true) => self.release(),
            _ => {}
        }
        self.world.effector.suction = on;
    }

    /// One pick-and-place step: runs the chunk, counts a step and scores it.
    pub fn execute(&mut self, chunk: &[Action]) -> f32 {
        for a in chunk {
            self.step(a);
        }
        self.steps += 1;
        self.score();
        self.reward
    }

    /// Moves the held object rigidly with the tool tip.
    fn carry(&mut self) {
        let Some(h) = self.world.held else { return };
        let e = self.world.effector;
        let rot = e.yaw - h.eff_yaw;
        let off = super::world::rotate(h.offset, rot);
        let o = &mut self.world.objects[h.index];
        o.pos = [e.pos[0] + off[0], e.pos[1] + off[1], e.pos[2] - h.dz];
        o.yaw = h.obj_yaw + rot;
    }

    /// Suction on: attach the topmost solid object under the tip whose top is in contact.
    fn grasp(&mut self) {
        let e = self.world.effector;
        let (x, y, z) = (e.pos[0], e.pos[1], e.pos[2]);
        let mut best: Option<(usize, f32)> = None;
        for (k, o) in self.world.objects.iter().enumerate() {
            if o.kind != Kind::Solid || !o.covers(x, y) {
                continue;
            }
            let top = o.top();
            if best.is_none_or(|(_, t)| top > t) {
                best = Some((k, top));
            }
        }
        let Some((k, top)) = best else { return };
        if z > top + GRASP_ABOVE || z < top - GRASP_BELOW {
            return;
        }
        let o = &self.world.objects[k];
        self.grasps.push(o.id);
        self.world.held = Some(Held {
            index: k,
            offset: [o.pos[0] - x, o.pos[1] - y],
            dz: z - o.pos[2],
            eff_yaw: e.yaw,
            obj_yaw: o.yaw,
        });
    }

    /// Suction off: the object drops onto whatever supports it (table, stack, container floor).
    fn release(&mut self) {
        let Some(h) = self.world.held.take() else {
            return;
        };
        let z = self.world.rest_z(h.index);
        self.world.objects[h.index].pos[2] = z;
    }

    pub fn goal_met(&self, k: usize) -> bool {
        let g = &self.scene.goals[k];
        let Some(i) = self.world.index_of(g.object) else {
            return false;
        };
        if self.world.held.is_some_and(|h| h.index == i) {
            return false;
        }
        let o = &self.world.objects[i];
        match &g.check {
            Check::InRegion { regions } => regions.iter().any(|&r| {
                let Some(ri) = self.world.index_of(r) else {
                    return false;
                };
                let region = &self.world.objects[ri];
                let pts = o.world_samples();
                let inside = pts.iter().filter(|p| region.inside(p[0], p[1])).count();
                inside as f32 >= ZONE_FRACTION * pts.len() as f32
                    && o.pos[2] <= region.pos[2] + super::world::FLOOR + 0.002
            }),
            Check::Pose { z, tol } => {
                let d = (o.pos[0] - g.target[0]).hypot(o.pos[1] - g.target[1]);
                let dyaw = wrap_sym(o.yaw - g.target[2], o.shape.symmetry()).abs();
                d <= *tol && (o.pos[2] - z).abs() <= 0.006 && dyaw <= YAW_TOL
            }
        }
    }

    /// CLIPort scoring: sequential tasks credit the current goal once met and move on; group
    /// tasks credit every goal met in the current state.
    fn score(&mut self) {
        let n = self.scene.goals.len();
        if self.scene.sequential {
            if self.goal_index < n && self.goal_met(self.goal_index) {
                self.goal_index += 1;
            }
            self.reward = self.goal_index as f32 / n as f32;
        } else {
            let met = (0..n).filter(|&k| self.goal_met(k)).count();
            self.reward = met as f32 / n as f32;
        }
    }

    /// Ids of the objects that an open goal moves: a pick of one of them is a pick of the right
    /// object (for group tasks, any of the group).
    pub fn wanted_objects(&self) -> Vec<u8> {
        self.open_goals()
            .into_iter()
            .map(|k| self.scene.goals[k].object)
            .collect()
    }

    /// Unmet goals in the order the oracle should take them.
    pub fn open_goals(&self) -> Vec<usize> {
        if self.scene.sequential {
            (self.goal_index..self.scene.goals.len()).take(1).collect()
        } else {
            (0..self.scene.goals.len())
                .filter(|&k| !self.goal_met(k))
                .collect()
        }
    }
}
