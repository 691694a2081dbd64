//! Scripted demonstrations: the next pick-and-place ([`PickPlace`]) from the true state, as
//! dense motion through the key poses of [`super::phases`].

use super::env::{Action, Env};
use super::phases::{coarsen, PHASE_STEPS};
use super::primitive::PickPlace;
use super::world::{rotate, wrap_sym};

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
