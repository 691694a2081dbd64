//! The phases of one pick-and-place, shared by the scripted oracle and the pick-and-place
//! primitive: six phases of equal length
//! (approach, descend + suction on, lift, transfer + rotate, descend + release, retract), each a
//! smooth (smoothstep) interpolation between key poses. Because phases have equal length,
//! sampling the dense trajectory evenly every `PHASE_STEPS` lands exactly on the key poses, so
//! the 6 coarse actions (sums of dense deltas per phase) grasp and release exactly where the
//! dense motion did.

use super::env::Action;

pub const PHASES: usize = 6;
pub const PHASE_STEPS: usize = 8;
pub const DENSE_STEPS: usize = PHASES * PHASE_STEPS;
/// Travel height between pick and place; clears the tallest stack (pyramid top 0.122 m).
pub const HOVER: f32 = 0.16;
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
