//! Scripted demonstrations. One pick-and-place ([`PickPlace`]) is six phases of equal length
//! (approach, descend + suction on, lift, transfer + rotate, descend + release, retract), each a
//! smooth (smoothstep) interpolation between key poses. Because phases have equal length,
//! sampling the dense trajectory evenly every `PHASE_STEPS` lands exactly on the key poses, so
//! the 6 coarse actions (sums of dense deltas per phase) grasp and release exactly where the
//! dense motion did.

use super::env::{Action, Env};
use super::primitive::PickPlace;
use super::world::{rotate, wrap_sym};

pub const PHASES: usize = 6;
pub const PHASE_STEPS: usize = 8;
pub const DENSE_STEPS: usize = PHASES * PHASE_STEPS;
/// Travel height between pick and place; clears the tallest stack (pyramid top 0.122 m).
pub const HOVER: f32 = 0.16;
/// Released this far above the resting height, so the drop settles it.
const RELEASE_GAP: f32 = 0.003;

/// One planned pick-and-place.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub goal: usize,
    /// Id of the object this step moves.
    pub object: u8,
    pub dense: Vec<Action>,
}

impl Plan {
    /// The coarse actions between the evenly sampled frames: sums of the dense deltas per
    /// segment, suction = state at the segment's end.
    pub fn coarse(&self) -> Vec<Action> {
        coarsen(&self.dense, PHASE_STEPS)
    }
}

pub fn coarsen(dense: &[Action], every: usize) -> Vec<Action> {
    dense
        .chunks(every)
        .map(|seg| {
            let mut a = [0.0f32; 7];
            for d in seg {
                for k in 0..6 {
                    a[k] += d[k];
                }
            }
            a[6] = seg.last().map_or(0.0, |d| d[6]);
            a
        })
        .collect()
}

/// Key pose: tool tip x, y, z, yaw and suction at the end of the phase.
pub type Key = ([f32; 3], f32, bool);

/// Plans the next pick-and-place from the true state (first open goal), or None when done.
pub fn plan(env: &Env) -> Option<Plan> {
    plan_step(env).map(|step| step.motion(env))
}

/// The next pick-and-place as CLIPort's action: which goal, which object, and the primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub goal: usize,
    pub object: u8,
    pub primitive: PickPlace,
}

impl Step {
    /// The step as motion from the tool's pose and suction state in `env`.
    pub fn motion(&self, env: &Env) -> Plan {
        let e = &env.world.effector;
        Plan {
            goal: self.goal,
            object: self.object,
            dense: self.primitive.dense(&e.pose(), e.suction),
        }
    }
}

/// [`plan`]'s choice before it is made into motion, so a caller can perturb the primitive.
pub fn plan_step(env: &Env) -> Option<Step> {
    let goal = *env.open_goals().first()?;
    let g = &env.scene.goals[goal];
    let w = &env.world;
    let i = w.index_of(g.object)?;
    let o = &w.objects[i];
    let grasp = o.to_world(o.shape.grasp_point());
    let pick_z = o.top();
    let dyaw = wrap_sym(g.target[2] - o.yaw, o.shape.symmetry());
    // Offset of the object centre from the cup, rotated with the cup by dyaw during transfer.
    let rel = rotate([o.pos[0] - grasp[0], o.pos[1] - grasp[1]], dyaw);
    let place = [g.target[0] - rel[0], g.target[1] - rel[1]];
    let rest = w.rest_z_at(i, g.target[0], g.target[1], o.yaw + dyaw);
    let place_z = rest + o.height + RELEASE_GAP;
    Some(Step {
        goal,
        object: g.object,
        primitive: PickPlace {
            pick: [grasp[0], grasp[1], pick_z],
            place: [place[0], place[1], place_z],
            turn: dyaw,
        },
    })
}

fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

pub fn densify(start: Key, keys: &[Key]) -> Vec<Action> {
    let mut out = Vec::with_capacity(keys.len() * PHASE_STEPS);
    let mut from = start;
    for &to in keys {
        let mut prev = (from.0, from.1);
        for s in 1..=PHASE_STEPS {
            let t = smooth(s as f32 / PHASE_STEPS as f32);
            let pos: [f32; 3] = std::array::from_fn(|k| from.0[k] + (to.0[k] - from.0[k]) * t);
            let yaw = from.1 + (to.1 - from.1) * t;
            // Suction changes only on the phase's last step, after its move.
            let suction = if s == PHASE_STEPS { to.2 } else { from.2 };
            out.push([
                pos[0] - prev.0[0],
                pos[1] - prev.0[1],
                pos[2] - prev.0[2],
                0.0,
                0.0,
                yaw - prev.1,
                if suction { 1.0 } else { 0.0 },
            ]);
            prev = (pos, yaw);
        }
        from = to;
    }
    out
}
