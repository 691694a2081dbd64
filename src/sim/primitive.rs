//! The pick-and-place primitive: CLIPort's action (a pick pose and a place pose) as this
//! suite's six coarse phases (approach, descend + suction on, lift, transfer + turn, descend +
//! release, retract). The scripted oracle plans with it, and a plan's decoded video can be read
//! back into it ([`PickPlace::from_poses`]): the IDM then only has to say where the two poses
//! are, and every frame that shows the tool over the pick (three of them) or over the place
//! (two) is a reading of the same point, so their mean is steadier than any one frame.

use super::env::Action;
use super::phases::{coarsen, densify, Key, HOVER, PHASES, PHASE_STEPS};
use super::world::HOME;

/// `[x, y, z, roll, pitch, yaw]` of the tool tip, metres and radians.
pub type Pose = [f32; 6];

/// Frames (1-based, after each phase) that show the tool at the pick's xy: approach, grasp,
/// lift; and at the place's: transfer, release.
const PICK_FRAMES: [usize; 3] = [1, 2, 3];
const PLACE_FRAMES: [usize; 2] = [4, 5];
const GRASP_FRAME: usize = 2;
const RELEASE_FRAME: usize = 5;

/// One pick-and-place, as CLIPort's primitive takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PickPlace {
    /// Tool tip where suction turns on.
    pub pick: [f32; 3],
    /// Tool tip where suction turns off.
    pub place: [f32; 3],
    /// Turn of the tool (radians) between the pick and the place.
    pub turn: f32,
}

impl PickPlace {
    /// The six key poses (tip, yaw, suction at the end of each phase) from a tool at
    /// `start_yaw`: travel at [`HOVER`], retract to HOME with yaw 0.
    pub fn keys(&self, start_yaw: f32) -> [Key; PHASES] {
        let (p, q) = (self.pick, self.place);
        let placed_yaw = start_yaw + self.turn;
        [
            ([p[0], p[1], HOVER], start_yaw, false),
            (p, start_yaw, true),
            ([p[0], p[1], HOVER], start_yaw, true),
            ([q[0], q[1], HOVER], placed_yaw, true),
            (q, placed_yaw, false),
            (HOME, 0.0, false),
        ]
    }

    /// The dense motion (`PHASES * PHASE_STEPS` small steps) from `start`, suction in its
    /// `suction` state until the first phase ends.
    pub fn dense(&self, start: &Pose, suction: bool) -> Vec<Action> {
        let from = ([start[0], start[1], start[2]], start[5], suction);
        densify(from, &self.keys(start[5]))
    }

    /// The six coarse actions from `start`, one per phase, as the environment executes a plan.
    pub fn actions(&self, start: &Pose) -> Vec<Action> {
        coarsen(&self.dense(start, false), PHASE_STEPS)
    }

    /// Reads the primitive from the tool poses at the six frames after each phase: the pick's
    /// xy is the mean over [`PICK_FRAMES`], its height the grasp frame's; the place's xy the
    /// mean over [`PLACE_FRAMES`], its height the release frame's; the turn the mean yaw of the
    /// place frames less `start`'s. Suction and the travel heights are the primitive's own.
    pub fn from_poses(start: &Pose, poses: &[Pose; PHASES]) -> PickPlace {
        let mean = |frames: &[usize], k: usize| {
            frames.iter().map(|&f| poses[f - 1][k]).sum::<f32>() / frames.len() as f32
        };
        PickPlace {
            pick: [
                mean(&PICK_FRAMES, 0),
                mean(&PICK_FRAMES, 1),
                poses[GRASP_FRAME - 1][2],
            ],
            place: [
                mean(&PLACE_FRAMES, 0),
                mean(&PLACE_FRAMES, 1),
                poses[RELEASE_FRAME - 1][2],
            ],
            turn: mean(&PLACE_FRAMES, 5) - start[5],
        }
    }

    /// [`from_poses`](Self::from_poses) on the poses that six coarse actions reach from
    /// `start` (each pose the previous plus the action's deltas).
    pub fn from_actions(start: &Pose, actions: &[Action; PHASES]) -> PickPlace {
        let mut pose = *start;
        let poses = actions.map(|a| {
            for (p, d) in pose.iter_mut().zip(a) {
                *p += d;
            }
            pose
        });
        PickPlace::from_poses(start, &poses)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::HOME_POSE;

    fn example() -> PickPlace {
        PickPlace {
            pick: [0.12, 0.31, 0.021],
            place: [0.36, 0.22, 0.047],
            turn: 0.7,
        }
    }

    #[test]
    fn actions_pass_through_the_keys_and_end_at_home() {
        let pp = example();
        let acts = pp.actions(&HOME_POSE);
        assert_eq!(acts.len(), PHASES);
        let suction: Vec<f32> = acts.iter().map(|a| a[6]).collect();
        assert_eq!(suction, [0.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        let mut pose = HOME_POSE;
        for (a, key) in acts.iter().zip(pp.keys(HOME_POSE[5])) {
            for (p, d) in pose.iter_mut().zip(a) {
                *p += d;
            }
            for k in 0..3 {
                assert!((pose[k] - key.0[k]).abs() < 1e-5, "{pose:?} vs {key:?}");
            }
            assert!((pose[5] - key.1).abs() < 1e-5);
        }
    }

    #[test]
    fn reading_its_own_actions_back_gives_the_primitive() {
        let start = [0.2, 0.4, 0.18, 0.0, 0.0, -0.3];
        let pp = example();
        let acts: [Action; PHASES] = pp.actions(&start).try_into().unwrap();
        let back = PickPlace::from_actions(&start, &acts);
        for k in 0..3 {
            assert!((back.pick[k] - pp.pick[k]).abs() < 1e-5);
            assert!((back.place[k] - pp.place[k]).abs() < 1e-5);
        }
        assert!((back.turn - pp.turn).abs() < 1e-5);
    }

    #[test]
    fn the_pick_is_the_mean_of_the_frames_over_it() {
        let mut poses: [Pose; PHASES] = example()
            .actions(&HOME_POSE)
            .iter()
            .fold((HOME_POSE, Vec::new()), |(mut p, mut v), a| {
                for (q, d) in p.iter_mut().zip(a) {
                    *q += d;
                }
                v.push(p);
                (p, v)
            })
            .1
            .try_into()
            .unwrap();
        // One frame reads the pick 9 mm off in x: the decoded pick moves by a third of that.
        poses[0][0] += 0.009;
        let pp = PickPlace::from_poses(&HOME_POSE, &poses);
        assert!((pp.pick[0] - (0.12 + 0.003)).abs() < 1e-5, "{pp:?}");
        assert!((pp.place[0] - 0.36).abs() < 1e-5);
    }
}
