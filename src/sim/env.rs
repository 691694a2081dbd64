//! The environment: kinematic stepping with 7-d delta actions, task progress and reward.
//!
//! Action layout (BridgeData v2 delta end-effector): `[dx, dy, dz, droll, dpitch, dyaw,
//! suction]` in metres and radians. A step first moves the tool tip by the deltas, then applies
//! the suction command (`> 0.5` = on), so a suction toggle always happens at the end of a move:
//! a coarse action that sums many small moves still grasps and releases where the dense motion
//! ended. The suction cup points straight down, so roll and pitch are accepted but ignored.

use super::render::{render, Frame};
use super::rules::{self, Rules};
use super::tasks::{sample, Check, Goal, Scene, Split, TaskId};
use super::world::{wrap_sym, Held, Kind, Object, World};
use crate::error::Result;

pub type Action = [f32; 7];

/// Strict rules: how far above or into an object's top surface the tool tip may be for a
/// grasp to take.
pub const GRASP_ABOVE: f32 = 0.006;
pub const GRASP_BELOW: f32 = 0.012;
/// Strict rules: yaw tolerance of pose goals (15 degrees, as CLIPort's).
pub const YAW_TOL: f32 = 15.0 * std::f32::consts::PI / 180.0;
/// Strict rules: fraction of an object's footprint that must lie inside a region.
pub const ZONE_FRACTION: f32 = 0.9;

#[derive(Debug, Clone)]
pub struct Env {
    pub task: TaskId,
    pub split: Split,
    pub seed: u64,
    /// Scoring, budgets and the pick primitive.
    pub rules: Rules,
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
    pub fn reset(task: TaskId, split: Split, seed: u64, rules: Rules) -> Result<Env> {
        let scene = sample(task, split, seed, rules)?;
        Ok(Env::with_scene(task, split, seed, rules, scene))
    }

    /// An episode on a given scene of (task, split, seed): [`sample`]'s, or one with other
    /// goals such as [`super::tasks::alternative`]'s.
    pub fn with_scene(task: TaskId, split: Split, seed: u64, rules: Rules, scene: Scene) -> Env {
        Env {
            task,
            split,
            seed,
            rules,
            world: World::new(scene.objects.clone()),
            scene,
            goal_index: 0,
            steps: 0,
            reward: 0.0,
            grasps: Vec::new(),
        }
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

    /// Suction on: attach what the cup touches. Strict rules: the topmost solid object under
    /// the tip whose top is within the grasp window. CLIPort's rules: the cup descends up to
    /// [`rules::CONTACT_REACH`] to the first surface under it and grasps it if it belongs to a
    /// solid object (its pick primitive descends until contact); the cup then returns to the
    /// commanded height with the object.
    fn grasp(&mut self) {
        let e = self.world.effector;
        let (x, y, z) = (e.pos[0], e.pos[1], e.pos[2]);
        let (k, contact) = match self.rules {
            Rules::Strict => {
                let Some((k, top)) = self.topmost_solid(x, y) else {
                    return;
                };
                if z > top + GRASP_ABOVE || z < top - GRASP_BELOW {
                    return;
                }
                (k, z)
            }
            Rules::Cliport => {
                let Some((k, surface)) = self.first_surface(x, y) else {
                    return;
                };
                if z > surface + rules::CONTACT_REACH || self.world.objects[k].kind != Kind::Solid {
                    return;
                }
                (k, z.min(surface))
            }
        };
        let o = &self.world.objects[k];
        self.grasps.push(o.id);
        self.world.held = Some(Held {
            index: k,
            offset: [o.pos[0] - x, o.pos[1] - y],
            dz: contact - o.pos[2],
            eff_yaw: e.yaw,
            obj_yaw: o.yaw,
        });
    }

    fn topmost_solid(&self, x: f32, y: f32) -> Option<(usize, f32)> {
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
        best
    }

    /// The highest supporting surface under (x, y) and the object it belongs to (None over
    /// the bare table).
    fn first_surface(&self, x: f32, y: f32) -> Option<(usize, f32)> {
        let mut best: Option<(usize, f32)> = None;
        for (k, o) in self.world.objects.iter().enumerate() {
            if let Some(s) = o.support_at(x, y) {
                if best.is_none_or(|(_, t)| s > t) {
                    best = Some((k, s));
                }
            }
        }
        best
    }

    /// Suction off: the object drops onto whatever supports it (table, stack, container floor).
    fn release(&mut self) {
        let Some(h) = self.world.held.take() else {
            return;
        };
        let z = self.world.rest_z(h.index);
        self.world.objects[h.index].pos[2] = z;
    }

    /// Whether goal `k` is met: its credit complete (CLIPort: within 0.01 of its maximum).
    pub fn goal_met(&self, k: usize) -> bool {
        let (got, of) = self.goal_credit(k);
        of > 0.0 && got >= rules::GOAL_DONE * of
    }

    /// Goal `k`'s credit as (earned, possible): 0 or 1 of 1 for pose goals and strict
    /// containment, points inside the zone of all points for CLIPort's zone metric. A held
    /// object earns nothing (CLIPort's primitive always releases before it scores).
    pub fn goal_credit(&self, k: usize) -> (f32, f32) {
        let g = &self.scene.goals[k];
        let Some(i) = self.world.index_of(g.object) else {
            return (0.0, 1.0);
        };
        let o = &self.world.objects[i];
        let held = self.world.held.is_some_and(|h| h.index == i);
        if let Check::Zone { zone, z_max } = &g.check {
            let points = o.zone_points();
            let total = points.len().max(1) as f32;
            let Some(z) = self.world.index_of(*zone).filter(|_| !held) else {
                return (0.0, total);
            };
            let zone = &self.world.objects[z];
            let inside = points.iter().filter(|p| in_zone(zone, **p, *z_max)).count();
            return (inside as f32, total);
        }
        let met = !held && self.pose_met(g, o);
        (f32::from(u8::from(met)), 1.0)
    }

    fn pose_met(&self, g: &Goal, o: &Object) -> bool {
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
            Check::Match { eps, yaw, .. } => {
                let yaw_ok = !*yaw
                    || wrap_sym(o.yaw - g.target[2], o.shape.symmetry()).abs() < rules::ROT_EPS;
                let near = |t: [f32; 2]| (o.pos[0] - t[0]).hypot(o.pos[1] - t[1]) < *eps;
                yaw_ok && self.reference_points(g).into_iter().any(near)
            }
            Check::Zone { .. } => false,
        }
    }

    /// Where goal `g` wants its object, as the points its placement error is measured to:
    /// the current centres of its bowls or container, or its target pose.
    fn reference_points(&self, g: &Goal) -> Vec<[f32; 2]> {
        let anchors: &[u8] = match &g.check {
            Check::InRegion { regions } => regions,
            Check::Match { anchors, .. } => anchors,
            Check::Zone { zone, .. } => std::slice::from_ref(zone),
            Check::Pose { .. } => &[],
        };
        if anchors.is_empty() {
            return vec![[g.target[0], g.target[1]]];
        }
        anchors
            .iter()
            .filter_map(|&a| self.world.index_of(a))
            .map(|i| {
                let p = self.world.objects[i].pos;
                [p[0], p[1]]
            })
            .collect()
    }

    /// Placement error in millimetres of every goal object the episode has moved (grasped at
    /// least once) and let go: the distance of its centre, in x and y, from the nearest of its
    /// goal's reference points (bowl centres for Place Bowl, the container's centre for the
    /// packing tasks, the target pose otherwise), whatever the tolerance.
    pub fn placement_errors_mm(&self) -> Vec<f32> {
        self.scene
            .goals
            .iter()
            .filter_map(|g| {
                let i = self.world.index_of(g.object)?;
                let moved = self.grasps.contains(&g.object);
                let held = self.world.held.is_some_and(|h| h.index == i);
                if !moved || held {
                    return None;
                }
                let p = self.world.objects[i].pos;
                self.reference_points(g)
                    .into_iter()
                    .map(|t| (p[0] - t[0]).hypot(p[1] - t[1]) * 1000.0)
                    .min_by(f32::total_cmp)
            })
            .collect()
    }

    /// CLIPort scoring (`Task.reward`): sequential tasks score the current goal, credit it
    /// once met and move on; group tasks score every goal in the current state, points pooled
    /// over the goals for the zone metric.
    fn score(&mut self) {
        let n = self.scene.goals.len();
        if self.scene.sequential {
            if self.goal_index < n {
                let (got, of) = self.goal_credit(self.goal_index);
                if of > 0.0 && got >= rules::GOAL_DONE * of {
                    self.goal_index += 1;
                    self.reward = self.goal_index as f32 / n as f32;
                } else {
                    self.reward = (self.goal_index as f32 + got / of.max(1e-9)) / n as f32;
                }
            }
        } else {
            let (got, of) = (0..n)
                .map(|k| self.goal_credit(k))
                .fold((0.0, 0.0), |(a, b), (g, o)| (a + g, b + o));
            self.reward = if of > 0.0 { got / of } else { 0.0 };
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

/// CLIPort's zone test of one point (`Task.reward`, zone metric): strictly inside the zone's
/// footprint in the zone's x and y, and below `z_max` above the zone's centre height.
fn in_zone(zone: &Object, p: [f32; 3], z_max: f32) -> bool {
    let l = zone.to_local(p[0], p[1]);
    let (hx, hy) = match zone.shape {
        super::world::Shape::Rect { hx, hy } => (hx, hy),
        s => (s.bound(), s.bound()),
    };
    let z = p[2] - (zone.pos[2] + zone.height / 2.0);
    l[0] > -hx && l[0] < hx && l[1] > -hy && l[1] < hy && z < z_max
}
