//! Scoring rules as a named choice: CLIPort's task rules (the default, so the table can be held
//! against the paper's, which CLIPort's task code scored) or this suite's older, stricter ones
//! (kept so the journals written under them still reproduce their tables).
//!
//! The two differ in four places: what counts as a goal met (pose match and zone metric the
//! way `cliport/tasks/task.py` computes them, against footprint containment plus a resting
//! height), the step budgets, Pack Pair's content (a container tiled by boxes, budget 20,
//! against 2-4 loose blocks), and the grasp (CLIPort's pick primitive descends until contact,
//! against a 12 mm below to 6 mm above window around the top). [`rule_table`] lists every
//! value beside CLIPort's, with the file and line it comes from.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Rules {
    /// CLIPort's task rules, budgets and pick primitive.
    #[default]
    Cliport,
    /// The suite's rules before CLIPort's were adopted (the committed strict journals).
    Strict,
}

pub const ALL_RULES: [Rules; 2] = [Rules::Cliport, Rules::Strict];

impl Rules {
    pub fn name(self) -> &'static str {
        match self {
            Rules::Cliport => "cliport",
            Rules::Strict => "strict",
        }
    }

    pub fn parse(s: &str) -> Result<Rules> {
        ALL_RULES
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown rules {s:?}; valid rules: {}",
                    ALL_RULES.map(Rules::name).join(", ")
                ))
            })
    }

    /// Journal lines written before rules were recorded were scored by the strict rules.
    pub fn legacy() -> Rules {
        Rules::Strict
    }
}

impl std::fmt::Display for Rules {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// CLIPort's default pose tolerance (`task.py`: `pos_eps = 0.01`).
pub const POS_EPS: f32 = 0.01;
/// Place Bowl's (`put_block_in_bowl.py`: `pos_eps = 0.05`).
pub const BOWL_POS_EPS: f32 = 0.05;
/// `task.py`: `rot_eps = np.deg2rad(15)`.
pub const ROT_EPS: f32 = 15.0 * std::f32::consts::PI / 180.0;
/// A goal step is complete when its reward is within 0.01 of its maximum (`task.py`, reward).
pub const GOAL_DONE: f32 = 0.99;
/// Pitch of the zone metric's point grid over an object's bounding box (`task.py`,
/// `get_box_object_points` / `get_mesh_object_points`: `np.arange(.., .., 0.02)`).
pub const ZONE_PITCH: f32 = 0.02;
/// Zone height bound in the zone's frame: the workspace's 0.3 m by default, 0.0525 m for Pack
/// Pair "to discourage stuffing everything into the brown box" (`packing_boxes_pairs.py`).
pub const ZONE_Z_MAX: f32 = 0.3;
pub const PACK_PAIR_Z_MAX: f32 = 0.0525;
/// How far the cup descends looking for contact when suction turns on. CLIPort's primitive
/// descends from 0.32 m above the pick pose without bound; here the action sets the height,
/// so the descent is bounded well below the demonstrations' travel height (0.16 m) so that
/// suction switched on in transit does not reach down to whatever is below.
pub const CONTACT_REACH: f32 = 0.05;

/// One line of the rules table: a rule of one task, CLIPort's value with where it comes
/// from, this suite's value under each rule set, and why this suite differs where it must.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RuleLine {
    pub task: &'static str,
    pub rule: &'static str,
    pub cliport: &'static str,
    /// `file.py:line` in cliport/cliport (commit 2be5c47).
    pub source: &'static str,
    pub here_cliport: &'static str,
    pub here_strict: &'static str,
    /// Empty where `--rules cliport` follows CLIPort.
    pub differs: &'static str,
}

const fn line(
    task: &'static str,
    rule: &'static str,
    cliport: &'static str,
    source: &'static str,
    here_cliport: &'static str,
    here_strict: &'static str,
    differs: &'static str,
) -> RuleLine {
    RuleLine {
        task,
        rule,
        cliport,
        source,
        here_cliport,
        here_strict,
        differs,
    }
}

const SAME: &str = "";
const SMALL_TABLE: &str = "the suite's table is a 0.5 m square seen at 64 px (7.8 mm/px), objects inside 0.44 x 0.38 m: about a third of CLIPort's 0.5 x 1.0 m, so sizes are scaled down";

/// Every rule of every task family, as `sim tasks` prints it.
pub fn rule_table() -> Vec<RuleLine> {
    vec![
        line("all", "success", "reward > 0.99 (done)", "task.py:247", "reward > 0.99", "reward > 0.99", SAME),
        line("all", "reported", "mean reward, partial credit per object", "eval.py:142", "success rate and mean reward", "success rate and mean reward", SAME),
        line("all", "pick", "descend until contact, suction on contact", "primitives.py:36-46", "suction on: the cup descends up to 5 cm to the first surface under it and grasps it if it is a solid object", "tip within 12 mm below to 6 mm above the object's top", "the action carries the height, so the descent is bounded (5 cm)"),
        line("all", "place", "descend until contact, release", "primitives.py:57-63", "suction off: the object drops onto what lies below", "same", "no physics: a dropped object rests on the highest support under its footprint"),
        line("all", "physics", "PyBullet", "environment.py:220", "kinematic: no tipping, sliding or collisions", "same", "no physics engine"),
        line("all", "held object", "released by every primitive", "primitives.py:63", "counts as not placed while held", "same", "a chunk of six actions may end with suction on"),
        line("Place Bowl", "goal met", "block centre within pos_eps of a bowl, xy only, no yaw (symmetry 0)", "put_block_in_bowl.py:17,48,51", "within 0.05 m of a bowl centre, xy only", ">= 90 % of the footprint in the bowl's inner disc, resting on its floor", SAME),
        line("Place Bowl", "bowl", "bowl.urdf, about 11.5-11.8 cm across", "put_block_in_bowl.py:31", "8 cm across (inner disc 6.4 cm)", "same", SMALL_TABLE),
        line("Place Bowl", "scene", "1-3 bowls, 1..bowls blocks, 6 distractors", "put_block_in_bowl.py:23-24,65", "1-3 bowls, 1..bowls blocks, 4 distractors", "same", SMALL_TABLE),
        line("Place Bowl", "budget", "blocks + 1", "put_block_in_bowl.py:57", "blocks + 1", "blocks + 1", SAME),
        line("Pack Object", "goal met", "zone: 2 cm grid over each object's bounding box, >= 99 % of points within the box in xy (z < 0.3), partial credit = point fraction", "task.py:193-214,221; packing_google_objects.py:472-474", "the same zone metric over the flat object's bounding box", ">= 90 % of the footprint inside the box's inner square, flat on its floor", SAME),
        line("Pack Object", "box", "0.20-0.35 m square, 5 cm tall", "packing_google_objects.py:207", "13.6 cm square, 5 cm tall", "same", SMALL_TABLE),
        line("Pack Object", "objects", "Google scanned meshes; 2 of the instructed kind, 2 of a distractor kind", "packing_google_objects.py:451-455", "flat shapes 5 cm across (unseen set in test); 2 targets, 2 distractors", "same", "no meshes: flat stand-ins"),
        line("Pack Object", "budget", "targets + 1 (3)", "packing_google_objects.py:478", "targets + 1 (3)", "targets + 1 (3)", SAME),
        line("Pack Pair", "scene", "container 0.05-0.30 m per side tiled by boxes (k-d split, 5 cm minimum, 1 cm gaps), boxes in the two instructed colours, 4 distractor boxes", "packing_boxes_pairs.py:28,38-81,95-139", "container 0.06-0.16 m per side tiled by boxes (k-d split, 3 cm minimum, 6 mm gaps), same colours and 4 distractors", "2-4 loose blocks (2.8-4.4 cm) in an 11 cm box, 2 distractors", SMALL_TABLE),
        line("Pack Pair", "goal met", "zone over all target boxes, >= 99 % of points, z < 0.0525 in the zone's frame", "packing_boxes_pairs.py:22,147-150", "the same zone metric", ">= 90 % of each block's footprint inside the box, flat on its floor", SAME),
        line("Pack Pair", "budget", "20", "packing_boxes_pairs.py:17", "20", "targets + 1", SAME),
        line("stack-block-pyramid-seq", "goal met", "pose within 1 cm xy, 15 degrees (symmetry 90)", "task.py:30-31,254-270; stack_block_pyramid_seq.py:44", "pose within 1 cm xy, 15 degrees modulo the shape's symmetry", "1.5 cm, resting height within 6 mm, 15 degrees", SAME),
        line("stack-block-pyramid-seq", "budget", "12", "stack_block_pyramid_seq.py:15", "12", "7", SAME),
        line("towers-of-hanoi-seq", "goal met", "pose within 1 cm xy, no yaw (symmetry 0)", "towers_of_hanoi_seq.py:72", "pose within 1 cm xy", "1.2 cm, resting height within 6 mm", SAME),
        line("towers-of-hanoi-seq", "budget", "14", "towers_of_hanoi_seq.py:15", "14", "8", SAME),
        line("assembling-kits-seq", "goal met", "pose within 1 cm, 15 degrees (per-shape symmetry)", "assembling_kits_seq.py:135,143", "pose within 1 cm xy, 15 degrees modulo the shape's symmetry", "1.2 cm, resting height within 6 mm, 15 degrees", SAME),
        line("assembling-kits-seq", "scene", "5 objects", "assembling_kits_seq.py:59", "3 objects", "same", SMALL_TABLE),
        line("assembling-kits-seq", "budget", "objects (no spare step)", "assembling_kits_seq.py:148", "objects (3)", "objects + 1", SAME),
        line("packing-objects-seq", "goal met", "zone per object in turn, >= 99 % of points", "packing_google_objects.py:339-343", "the same zone metric", ">= 90 % of the footprint inside, flat on the floor", SAME),
        line("packing-objects-seq", "budget", "objects + 1", "packing_google_objects.py:346", "objects + 1", "objects + 1", SAME),
        line("align-box-corner", "budget", "3", "align_box_corner.py:15", "3", "2", SAME),
        line("block-insertion", "budget", "3", "block_insertion.py:15", "3", "2", SAME),
    ]
}
