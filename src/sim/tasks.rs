//! Task registry (names, suites, splits) and scene/goal generation for each task family.
//! Names and the train/test split mirror CLIPort's multi-task setting as used by UniPi/ARDuP.

use super::rng::Rng;
use super::rules::{self, Rules};
use super::world::{
    rotate, Color, Kind, Object, Piece, Shape, EVAL_COLORS, SEEN_PIECES, TRAIN_COLORS,
    UNSEEN_PIECES,
};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Family {
    PutBlockInBowl,
    PackingBoxesPairs,
    PackingObjectsGroup,
    PackingObjectsSeq,
    StackBlockPyramid,
    TowersOfHanoi,
    AssemblingKits,
    AlignBoxCorner,
    BlockInsertion,
}

/// Which colours or objects a task draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Variant {
    SeenColors,
    UnseenColors,
    SeenObjects,
    UnseenObjects,
    /// Tasks without a colour/object split.
    Fixed,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::SeenColors => "seen-colors",
            Variant::UnseenColors => "unseen-colors",
            Variant::SeenObjects => "seen-objects",
            Variant::UnseenObjects => "unseen-objects",
            Variant::Fixed => "fixed",
        }
    }
}

/// CLIPort's modes: `*-unseen-colors` tasks use train colours in train mode, eval colours in
/// test mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }

    pub fn parse(s: &str) -> Result<Split> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            _ => Err(Error::Invalid(format!(
                "unknown split {s:?}; valid splits: train, test"
            ))),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct TaskId {
    pub family: Family,
    pub variant: Variant,
}

const fn t(family: Family, variant: Variant) -> TaskId {
    TaskId { family, variant }
}

use Family as F;
use Variant as V;

/// CLIPort's 11 training tasks (UniPi appendix), with our object-packing stand-ins for the
/// Google-object tasks.
pub const TRAIN_SUITE: [TaskId; 11] = [
    t(F::PutBlockInBowl, V::UnseenColors),
    t(F::PackingObjectsSeq, V::UnseenObjects),
    t(F::AssemblingKits, V::UnseenColors),
    t(F::StackBlockPyramid, V::SeenColors),
    t(F::TowersOfHanoi, V::SeenColors),
    t(F::AssemblingKits, V::SeenColors),
    t(F::TowersOfHanoi, V::UnseenColors),
    t(F::StackBlockPyramid, V::UnseenColors),
    t(F::PackingObjectsSeq, V::SeenObjects),
    t(F::PackingBoxesPairs, V::SeenColors),
    t(F::PackingObjectsGroup, V::SeenObjects),
];

/// Held-out: Place Bowl, Pack Object, Pack Pair.
pub const TEST_SUITE: [TaskId; 3] = [
    t(F::PutBlockInBowl, V::SeenColors),
    t(F::PackingObjectsGroup, V::UnseenObjects),
    t(F::PackingBoxesPairs, V::UnseenColors),
];

/// Further CLIPort/Ravens tasks, in no suite.
pub const EXTRA_TASKS: [TaskId; 2] = [
    t(F::AlignBoxCorner, V::Fixed),
    t(F::BlockInsertion, V::Fixed),
];

pub const SUITES: [&str; 3] = ["train", "test", "all"];

pub fn all_tasks() -> Vec<TaskId> {
    TRAIN_SUITE
        .iter()
        .chain(&TEST_SUITE)
        .chain(&EXTRA_TASKS)
        .copied()
        .collect()
}

impl TaskId {
    pub fn name(&self) -> String {
        let v = self.variant.name();
        match self.family {
            F::PutBlockInBowl => format!("put-block-in-bowl-{v}"),
            F::PackingBoxesPairs => format!("packing-boxes-pairs-{v}"),
            F::PackingObjectsGroup => format!("packing-{v}-group"),
            F::PackingObjectsSeq => format!("packing-{v}-seq"),
            F::StackBlockPyramid => format!("stack-block-pyramid-seq-{v}"),
            F::TowersOfHanoi => format!("towers-of-hanoi-seq-{v}"),
            F::AssemblingKits => format!("assembling-kits-seq-{v}"),
            F::AlignBoxCorner => "align-box-corner".into(),
            F::BlockInsertion => "block-insertion".into(),
        }
    }

    pub fn parse(name: &str) -> Result<TaskId> {
        all_tasks()
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| Error::Invalid(format!("unknown task {name:?}; {}", valid_names())))
    }

    /// The default split of a task when collected on its own: held-out tasks default to test.
    pub fn default_split(&self) -> Split {
        if TEST_SUITE.contains(self) {
            Split::Test
        } else {
            Split::Train
        }
    }
}

fn valid_names() -> String {
    let tasks: Vec<String> = all_tasks().iter().map(TaskId::name).collect();
    format!(
        "valid suites: {}; valid tasks: {}",
        SUITES.join(", "),
        tasks.join(", ")
    )
}

/// A suite name or a single task name, with the split that suite implies.
pub fn resolve(name: &str) -> Result<(Vec<TaskId>, Split)> {
    match name {
        "train" => Ok((TRAIN_SUITE.to_vec(), Split::Train)),
        "test" => Ok((TEST_SUITE.to_vec(), Split::Test)),
        "all" => Ok((all_tasks(), Split::Train)),
        _ => TaskId::parse(name)
            .map(|t| (vec![t], t.default_split()))
            .map_err(|_| {
                Error::Invalid(format!("unknown suite or task {name:?}; {}", valid_names()))
            }),
    }
}

/// When a goal counts as achieved.
#[derive(Debug, Clone, PartialEq)]
pub enum Check {
    /// Strict: at least 90 % of the footprint inside any of the given bowls or boxes, resting
    /// on its floor.
    InRegion { regions: Vec<u8> },
    /// Strict: position (x, y, bottom z) within `tol`, yaw within 15 degrees modulo the
    /// shape's symmetry.
    Pose { z: f32, tol: f32 },
    /// CLIPort's pose match (`Task.is_match`): the object's centre within `eps` of the target
    /// in x and y only, or of any `anchors` object's centre (the bowls of Place Bowl); with
    /// `yaw`, its yaw within 15 degrees modulo the shape's symmetry.
    Match {
        eps: f32,
        anchors: Vec<u8>,
        yaw: bool,
    },
    /// CLIPort's zone metric: a 2 cm grid of points over the object's bounding box, counted
    /// inside the `zone` object's footprint in x and y and below `z_max` in the zone's frame;
    /// the fraction inside is partial credit, and 99 % meets the goal.
    Zone { zone: u8, z_max: f32 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Goal {
    pub object: u8,
    pub check: Check,
    /// Where the oracle puts the object (x, y, yaw); for region goals one free spot inside.
    pub target: [f32; 3],
    /// The step's instruction for sequential tasks.
    pub instruction: String,
}

/// A sampled task instance.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub objects: Vec<Object>,
    pub goals: Vec<Goal>,
    /// Sequential tasks check goals in order, one per step, each with its own instruction.
    pub sequential: bool,
    pub instruction: String,
    pub max_steps: usize,
}

/// Places footprints without overlap inside the workspace (rejection sampling from the seeded
/// RNG; the area near the arm's home along the bottom edge is kept free).
struct Placer<'a> {
    rng: &'a mut Rng,
    taken: Vec<[f32; 3]>,
    next_id: u8,
    objects: Vec<Object>,
}

const WS: [f32; 4] = [0.03, 0.47, 0.03, 0.41];

impl<'a> Placer<'a> {
    fn new(rng: &'a mut Rng) -> Self {
        Placer {
            rng,
            taken: Vec::new(),
            next_id: 1,
            objects: Vec::new(),
        }
    }

    fn spot(&mut self, r: f32) -> Result<[f32; 2]> {
        for _ in 0..2000 {
            let x = self.rng.range(WS[0] + r, WS[1] - r);
            let y = self.rng.range(WS[2] + r, WS[3] - r);
            let free = self
                .taken
                .iter()
                .all(|t| (t[0] - x).hypot(t[1] - y) > t[2] + r + 0.01);
            if free {
                self.taken.push([x, y, r]);
                return Ok([x, y]);
            }
        }
        Err(Error::Invalid(format!(
            "scene sampling found no free spot of radius {r} m after 2000 tries"
        )))
    }

    fn add(
        &mut self,
        kind: Kind,
        shape: Shape,
        rgb: [u8; 3],
        pos: [f32; 3],
        yaw: f32,
        height: f32,
    ) -> u8 {
        let id = self.next_id;
        self.next_id += 1;
        self.objects.push(Object {
            id,
            kind,
            shape,
            rgb,
            pos,
            yaw,
            height,
        });
        id
    }

    /// Adds an object at a fresh free spot with random yaw.
    fn scatter(&mut self, kind: Kind, shape: Shape, rgb: [u8; 3], height: f32) -> Result<u8> {
        let p = self.spot(shape.bound())?;
        let yaw = self.rng.range(-PI, PI);
        Ok(self.add(kind, shape, rgb, [p[0], p[1], 0.0], yaw, height))
    }
}

const BLOCK: f32 = 0.02;
const BLOCK_H: f32 = 0.04;

fn block() -> Shape {
    Shape::Rect {
        hx: BLOCK,
        hy: BLOCK,
    }
}

fn colours(task: TaskId, split: Split) -> &'static [Color] {
    match (task.variant, split) {
        (Variant::UnseenColors, Split::Test) => &EVAL_COLORS,
        _ => &TRAIN_COLORS,
    }
}

fn pieces(task: TaskId, split: Split) -> &'static [Piece] {
    match (task.variant, split) {
        (Variant::UnseenObjects, Split::Test) => &UNSEEN_PIECES,
        (Variant::UnseenObjects, Split::Train) => &UNSEEN_PIECES,
        _ => &SEEN_PIECES,
    }
}

fn brown(k: f32) -> [u8; 3] {
    let c = Color::Brown.rgb();
    [
        (c[0] as f32 * k).min(255.0) as u8,
        (c[1] as f32 * k).min(255.0) as u8,
        (c[2] as f32 * k).min(255.0) as u8,
    ]
}

/// The scene of (task, split, seed) under `rules`. The rules change the goals' checks and the
/// step budgets; Pack Pair's content also differs (CLIPort's tiled container under
/// `cliport`). Every other scene is the same under both.
pub fn sample(task: TaskId, split: Split, seed: u64, rules: Rules) -> Result<Scene> {
    let mut rng = Rng::for_name(&format!("{}/{}", task.name(), split.name()), seed);
    if task.family == F::PackingBoxesPairs && rules == Rules::Cliport {
        return packing_pairs_tiled(&mut rng, colours(task, split));
    }
    let p = Placer::new(&mut rng);
    let mut scene = match task.family {
        F::PutBlockInBowl => put_block_in_bowl(p, colours(task, split), rules),
        F::PackingBoxesPairs => packing_pairs(p, colours(task, split)),
        F::PackingObjectsGroup => packing_objects(p, pieces(task, split), false, rules),
        F::PackingObjectsSeq => packing_objects(p, pieces(task, split), true, rules),
        F::StackBlockPyramid => pyramid(p, colours(task, split), rules),
        F::TowersOfHanoi => hanoi(p, colours(task, split), rules),
        F::AssemblingKits => kits(p, colours(task, split), rules),
        F::AlignBoxCorner => align_box_corner(p, rules),
        F::BlockInsertion => block_insertion(p, rules),
    }?;
    scene.max_steps = budget(task.family, scene.goals.len(), rules);
    Ok(scene)
}

/// Pick-and-place steps an episode may take: CLIPort's `max_steps` of each task file under
/// `cliport` (see [`rules::rule_table`]), goals + 1 under `strict`.
pub fn budget(family: Family, goals: usize, rules: Rules) -> usize {
    match (rules, family) {
        (Rules::Strict, _) => goals + 1,
        (Rules::Cliport, F::PackingBoxesPairs) => 20,
        (Rules::Cliport, F::StackBlockPyramid) => 12,
        (Rules::Cliport, F::TowersOfHanoi) => 14,
        (Rules::Cliport, F::AssemblingKits) => goals,
        (Rules::Cliport, F::AlignBoxCorner | F::BlockInsertion) => 3,
        (Rules::Cliport, _) => goals + 1,
    }
}

/// "Object inside the container": footprint containment (strict) or the zone metric.
fn zone_goal(object: u8, zone: u8, target: [f32; 3], instruction: &str, rules: Rules) -> Goal {
    let check = match rules {
        Rules::Strict => Check::InRegion {
            regions: vec![zone],
        },
        Rules::Cliport => Check::Zone {
            zone,
            z_max: rules::ZONE_Z_MAX,
        },
    };
    Goal {
        object,
        check,
        target,
        instruction: instruction.into(),
    }
}

/// "Object at a pose": position, resting height and yaw (strict) or CLIPort's pose match
/// (1 cm in x and y, yaw modulo the shape's symmetry).
fn pose_goal(
    object: u8,
    target: [f32; 3],
    z: f32,
    tol: f32,
    instruction: String,
    rules: Rules,
) -> Goal {
    let check = match rules {
        Rules::Strict => Check::Pose { z, tol },
        Rules::Cliport => Check::Match {
            eps: rules::POS_EPS,
            anchors: Vec::new(),
            yaw: true,
        },
    };
    Goal {
        object,
        check,
        target,
        instruction,
    }
}

/// A scene of goals met in any order; [`sample`] sets the budget.
fn group(objects: Vec<Object>, goals: Vec<Goal>, instruction: String) -> Result<Scene> {
    Ok(Scene {
        objects,
        goals,
        sequential: false,
        instruction,
        max_steps: 0,
    })
}

/// A scene of goals met in order, each with its own instruction; [`sample`] sets the budget.
fn sequence(objects: Vec<Object>, goals: Vec<Goal>) -> Result<Scene> {
    let instruction = goals[0].instruction.clone();
    Ok(Scene {
        objects,
        goals,
        sequential: true,
        instruction,
        max_steps: 0,
    })
}

/// "put the {pick} blocks in a {place} bowl": 1-3 bowls of one colour, 1..bowls blocks of
/// another, plus distractor blocks and bowls in other colours.
fn put_block_in_bowl(mut p: Placer, cols: &[Color], rules: Rules) -> Result<Scene> {
    let pick = p.rng.choose(cols, 2);
    let (block_c, bowl_c) = (pick[0], pick[1]);
    let n_bowls = p.rng.int(1, 3);
    let n_blocks = p.rng.int(1, n_bowls);
    let bowl = Shape::Disc { r: 0.04 };
    let mut bowls = Vec::new();
    for _ in 0..n_bowls {
        bowls.push(p.scatter(Kind::Bowl, bowl, bowl_c.rgb(), 0.03)?);
    }
    let mut blocks = Vec::new();
    for _ in 0..n_blocks {
        blocks.push(p.scatter(Kind::Solid, block(), block_c.rgb(), BLOCK_H)?);
    }
    for _ in 0..4 {
        if p.rng.unit() < 0.5 {
            let c = p.rng.choose(&without(cols, &[block_c]), 1)[0];
            p.scatter(Kind::Solid, block(), c.rgb(), BLOCK_H)?;
        } else {
            let c = p.rng.choose(&without(cols, &[bowl_c]), 1)[0];
            p.scatter(Kind::Bowl, bowl, c.rgb(), 0.03)?;
        }
    }
    let instr = bowl_instruction(block_c, n_blocks, bowl_c);
    let goals = bowl_goals(&p.objects, &blocks, &bowls, &instr, rules);
    group(p.objects, goals, instr)
}

fn bowl_instruction(block: Color, blocks: usize, bowl: Color) -> String {
    let noun = if blocks == 1 { "block" } else { "blocks" };
    format!("put the {} {noun} in a {} bowl", block.name(), bowl.name())
}

/// Block k into bowl k; any of the bowls counts.
fn bowl_goals(
    objects: &[Object],
    blocks: &[u8],
    bowls: &[u8],
    instr: &str,
    rules: Rules,
) -> Vec<Goal> {
    blocks
        .iter()
        .zip(bowls)
        .map(|(&b, &w)| {
            let o = &objects[w as usize - 1];
            let check = match rules {
                Rules::Strict => Check::InRegion {
                    regions: bowls.to_vec(),
                },
                // Blocks have symmetry 0 in CLIPort's goal ("(block_id, (0, None))").
                Rules::Cliport => Check::Match {
                    eps: rules::BOWL_POS_EPS,
                    anchors: bowls.to_vec(),
                    yaw: false,
                },
            };
            Goal {
                object: b,
                check,
                target: [o.pos[0], o.pos[1], o.yaw],
                instruction: instr.into(),
            }
        })
        .collect()
}

/// How an alternative instruction differs from the task's own on the same scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Probe {
    /// Block and bowl colours exchanged ("green block in a gray bowl" becomes "gray block in a
    /// green bowl"): nearly the same sentence to a pooled text embedding, other objects.
    Swap,
    /// A distractor block's colour named instead of the instructed one, same bowls.
    OtherBlock,
}

impl Probe {
    pub fn name(self) -> &'static str {
        match self {
            Probe::Swap => "swap",
            Probe::OtherBlock => "other-block",
        }
    }
}

/// The same scene under another instruction that sends another object (`Probe` says how the
/// sentence changed), for measuring whether a model takes *which* object from the text rather
/// than guessing it from the scene: a demonstration of it starts from the same first frame as
/// the task's own. Place Bowl scenes only (their distractors are blocks and bowls of other
/// colours); a swap where the scene holds the objects for it, else another block colour; None
/// for other tasks and scenes without a usable distractor.
pub fn alternative(task: TaskId, scene: &Scene, rules: Rules) -> Option<(Scene, Probe)> {
    if task.family != F::PutBlockInBowl {
        return None;
    }
    let goal = scene.goals.first()?;
    let block_c = Color::of_rgb(scene.objects[goal.object as usize - 1].rgb)?;
    let moved: Vec<u8> = scene.goals.iter().map(|g| g.object).collect();
    let bowls_of = |c: Color| -> Vec<u8> {
        let f = |o: &&Object| o.kind == Kind::Bowl && o.rgb == c.rgb();
        scene.objects.iter().filter(f).map(|o| o.id).collect()
    };
    let blocks_of = |c: Color| -> Vec<u8> {
        let f = |o: &&Object| o.kind == Kind::Solid && o.rgb == c.rgb() && !moved.contains(&o.id);
        scene.objects.iter().filter(f).map(|o| o.id).collect()
    };
    let bowl_c = Color::of_rgb(
        scene.objects[match &goal.check {
            Check::Match { anchors, .. } => *anchors.first()?,
            Check::InRegion { regions } => *regions.first()?,
            _ => return None,
        } as usize
            - 1]
        .rgb,
    )?;
    let fits = |blocks: &[u8], bowls: &[u8]| !blocks.is_empty() && blocks.len() <= bowls.len();
    let (blocks, bowls, block, bowl, probe) = {
        let (sb, sw) = (blocks_of(bowl_c), bowls_of(block_c));
        if fits(&sb, &sw) {
            (sb, sw, bowl_c, block_c, Probe::Swap)
        } else {
            let others: Vec<Color> = scene
                .objects
                .iter()
                .filter(|o| o.kind == Kind::Solid && !moved.contains(&o.id))
                .filter_map(|o| Color::of_rgb(o.rgb))
                .collect();
            let pick = others
                .into_iter()
                .find(|&c| fits(&blocks_of(c), &bowls_of(bowl_c)))?;
            (
                blocks_of(pick),
                bowls_of(bowl_c),
                pick,
                bowl_c,
                Probe::OtherBlock,
            )
        }
    };
    let instr = bowl_instruction(block, blocks.len(), bowl);
    let goals = bowl_goals(&scene.objects, &blocks, &bowls, &instr, rules);
    Some((
        Scene {
            objects: scene.objects.clone(),
            goals,
            sequential: false,
            instruction: instr,
            max_steps: budget(task.family, blocks.len(), rules),
        },
        probe,
    ))
}

fn without(cols: &[Color], drop: &[Color]) -> Vec<Color> {
    cols.iter().copied().filter(|c| !drop.contains(c)).collect()
}

/// A brown box with a 2x2 grid of free cells; returns the id and the cell centres (world).
fn packing_box(p: &mut Placer, cell: f32) -> Result<(u8, Vec<[f32; 3]>)> {
    let h = cell + super::world::WALL;
    let shape = Shape::Rect { hx: h, hy: h };
    let id = p.scatter(Kind::Container, shape, Color::Brown.rgb(), 0.05)?;
    let o = p.objects[id as usize - 1].clone();
    let cells = [[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]]
        .iter()
        .map(|c| {
            let w = o.to_world([c[0] * cell, c[1] * cell]);
            [w[0], w[1], o.yaw]
        })
        .collect();
    Ok((id, cells))
}

/// "pack all the {c1} and {c2} blocks into the brown box": randomly sized blocks.
fn packing_pairs(mut p: Placer, cols: &[Color]) -> Result<Scene> {
    let cols = without(cols, &[Color::Brown]);
    let (bx, cells) = packing_box(&mut p, 0.055)?;
    let pick = p.rng.choose(&cols, 2);
    let n = p.rng.int(2, 4);
    let mut targets = Vec::new();
    for k in 0..n + 2 {
        let c = if k < n {
            pick[k % 2]
        } else {
            p.rng.choose(&without(&cols, &pick), 1)[0]
        };
        let shape = Shape::Rect {
            hx: p.rng.range(0.014, 0.022),
            hy: p.rng.range(0.014, 0.022),
        };
        let h = p.rng.range(0.025, 0.04);
        let id = p.scatter(Kind::Solid, shape, c.rgb(), h)?;
        if k < n {
            targets.push(id);
        }
    }
    let instr = format!(
        "pack all the {} and {} blocks into the brown box",
        pick[0].name(),
        pick[1].name()
    );
    let goals = targets
        .iter()
        .zip(cells)
        .map(|(&id, cell)| zone_goal(id, bx, cell, &instr, Rules::Strict))
        .collect();
    group(p.objects, goals, instr)
}

/// CLIPort's Pack Pair geometry (`packing_boxes_pairs.py`), scaled to this suite's table:
/// container side range, the tiling's inset from the container's edge, the gap between tiles
/// and the smallest tile the k-d split makes (CLIPort: 0.05-0.30 m, 0.01, 0.01, 0.05).
const PAIR_SIDE: [f32; 2] = [0.06, 0.16];
const PAIR_INSET: f32 = 0.01;
const PAIR_GAP: f32 = 0.006;
const PAIR_MIN_TILE: f32 = 0.03;
/// Container and box height (CLIPort: both 5 cm).
const PAIR_HEIGHT: f32 = 0.05;
const PAIR_DISTRACTORS: usize = 4;
/// Scenes whose boxes do not all find a free spot are drawn again from the same stream.
const PAIR_ATTEMPTS: usize = 40;

/// Splits `b` (min x, min y, max x, max y) like CLIPort's `KDTree`: an axis longer than twice
/// the smallest tile is cut at a uniform point at least one smallest tile from each end, with
/// a gap; the leaves are the tiles.
fn kd_tiles(rng: &mut Rng, b: [f32; 4], out: &mut Vec<[f32; 4]>) {
    let size = [b[2] - b[0], b[3] - b[1]];
    let can: Vec<usize> = (0..2).filter(|&a| size[a] > 2.0 * PAIR_MIN_TILE).collect();
    if can.is_empty() {
        out.push(b);
        return;
    }
    let axis = can[rng.int(0, can.len() - 1)];
    let cut = rng.unit() * (size[axis] - 2.0 * PAIR_MIN_TILE) + b[axis] + PAIR_MIN_TILE;
    let mut low = b;
    low[2 + axis] = cut - PAIR_GAP / 2.0;
    let mut high = b;
    high[axis] = cut + PAIR_GAP / 2.0;
    kd_tiles(rng, low, out);
    kd_tiles(rng, high, out);
}

/// Pack Pair under CLIPort's rules: a container of random size tiled by boxes, every box in
/// one of the two instructed colours and scattered on the table, four distractor boxes (sizes
/// of random tiles) in other colours; goal: all boxes inside the container by the zone metric.
fn packing_pairs_tiled(rng: &mut Rng, cols: &[Color]) -> Result<Scene> {
    let mut last = None;
    for _ in 0..PAIR_ATTEMPTS {
        match try_packing_pairs_tiled(Placer::new(rng), cols) {
            Ok(scene) => return Ok(scene),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| Error::Invalid("pack pair: no attempt made".into())))
}

fn try_packing_pairs_tiled(mut p: Placer, cols: &[Color]) -> Result<Scene> {
    let cols = without(cols, &[Color::Brown]);
    let (sx, sy) = (
        p.rng.range(PAIR_SIDE[0], PAIR_SIDE[1]),
        p.rng.range(PAIR_SIDE[0], PAIR_SIDE[1]),
    );
    let shape = Shape::Rect {
        hx: sx / 2.0,
        hy: sy / 2.0,
    };
    let bx = p.scatter(Kind::Container, shape, Color::Brown.rgb(), PAIR_HEIGHT)?;
    let container = p.objects[bx as usize - 1].clone();
    let mut tiles = Vec::new();
    let root = [PAIR_INSET, PAIR_INSET, sx - PAIR_INSET, sy - PAIR_INSET];
    kd_tiles(p.rng, root, &mut tiles);
    let relevant = p.rng.choose(&cols, tiles.len().min(2));
    let distractor_cols = without(&cols, &relevant);
    let tile_shape = |t: &[f32; 4]| Shape::Rect {
        hx: (t[2] - t[0]) / 2.0,
        hy: (t[3] - t[1]) / 2.0,
    };
    let mut goals = Vec::new();
    for t in &tiles {
        let c = relevant[p.rng.int(0, relevant.len() - 1)];
        let id = p.scatter(Kind::Solid, tile_shape(t), c.rgb(), PAIR_HEIGHT)?;
        // The tile's centre in the container's frame (its corner at the origin in CLIPort).
        let local = [(t[0] + t[2] - sx) / 2.0, (t[1] + t[3] - sy) / 2.0];
        let w = container.to_world(local);
        goals.push(Goal {
            object: id,
            check: Check::Zone {
                zone: bx,
                z_max: rules::PACK_PAIR_Z_MAX,
            },
            target: [w[0], w[1], container.yaw],
            instruction: String::new(),
        });
    }
    for _ in 0..PAIR_DISTRACTORS {
        let t = tiles[p.rng.int(0, tiles.len() - 1)];
        let c = distractor_cols[p.rng.int(0, distractor_cols.len() - 1)];
        p.scatter(Kind::Solid, tile_shape(&t), c.rgb(), PAIR_HEIGHT)?;
    }
    let names: Vec<&str> = relevant.iter().map(|c| c.name()).collect();
    let instr = format!(
        "pack all the {} blocks into the brown box",
        names.join(" and ")
    );
    for g in &mut goals {
        g.instruction = instr.clone();
    }
    let mut scene = group(p.objects, goals, instr)?;
    scene.max_steps = budget(F::PackingBoxesPairs, scene.goals.len(), Rules::Cliport);
    Ok(scene)
}

const PIECE_SCALE: f32 = 0.025;

/// Group: "pack all the {obj} objects in the brown box" (one shape twice, a distractor shape
/// twice). Seq: "pack the {obj} in the brown box", three shapes in turn plus a distractor.
fn packing_objects(mut p: Placer, set: &[Piece], seq: bool, rules: Rules) -> Result<Scene> {
    let (bx, cells) = packing_box(&mut p, 0.06)?;
    let kinds = p.rng.choose(set, if seq { 4 } else { 2 });
    let order: Vec<Piece> = if seq {
        kinds.clone()
    } else {
        vec![kinds[0], kinds[0], kinds[1], kinds[1]]
    };
    let n_targets = if seq { 3 } else { 2 };
    let mut ids = Vec::new();
    for &k in &order {
        let shape = Shape::Piece {
            piece: k,
            scale: PIECE_SCALE,
        };
        ids.push(p.scatter(Kind::Solid, shape, k.own_color().rgb(), 0.03)?);
    }
    let group_instr = format!("pack all the {} objects in the brown box", kinds[0].name());
    let goals: Vec<Goal> = (0..n_targets)
        .map(|k| {
            let instr = if seq {
                format!("pack the {} in the brown box", order[k].name())
            } else {
                group_instr.clone()
            };
            zone_goal(ids[k], bx, cells[k], &instr, rules)
        })
        .collect();
    if seq {
        sequence(p.objects, goals)
    } else {
        group(p.objects, goals, group_instr)
    }
}

/// Six blocks into a 3-2-1 pyramid on a three-shade brown base.
fn pyramid(mut p: Placer, cols: &[Color], rules: Rules) -> Result<Scene> {
    let c = p.rng.choose(cols, 6);
    let base = p.spot(0.09)?;
    let yaw = p.rng.range(-PI, PI);
    let slot = |lx: f32| {
        let d = rotate([lx, 0.0], yaw);
        [base[0] + d[0], base[1] + d[1]]
    };
    let shades = [1.35, 1.0, 0.65];
    for (k, s) in shades.iter().enumerate() {
        let w = slot((k as f32 - 1.0) * 0.045);
        let sq = Shape::Rect {
            hx: 0.022,
            hy: 0.022,
        };
        p.add(Kind::Slab, sq, brown(*s), [w[0], w[1], 0.0], yaw, 0.002);
    }
    let mut ids = Vec::new();
    for col in &c {
        ids.push(p.scatter(Kind::Solid, block(), col.rgb(), BLOCK_H)?);
    }
    let rows = [
        (-0.045, 0),
        (0.0, 0),
        (0.045, 0),
        (-0.0225, 1),
        (0.0225, 1),
        (0.0, 2),
    ];
    let names = ["lightest", "middle", "darkest"];
    let mut goals = Vec::new();
    for (k, &(lx, row)) in rows.iter().enumerate() {
        let w = slot(lx);
        let instr = match k {
            0..=2 => format!(
                "put the {} block on the {} brown block",
                c[k].name(),
                names[k]
            ),
            3 | 4 => format!(
                "put the {} block on the {} and {} blocks",
                c[k].name(),
                c[k - 3].name(),
                c[k - 2].name()
            ),
            _ => format!(
                "put the {} block on the {} and {} blocks",
                c[5].name(),
                c[3].name(),
                c[4].name()
            ),
        };
        let z = 0.002 + row as f32 * BLOCK_H;
        goals.push(pose_goal(ids[k], [w[0], w[1], yaw], z, 0.015, instr, rules));
    }
    sequence(p.objects, goals)
}

/// Three disks on a stand with three pegs, moved from the lighter side to the darker side.
fn hanoi(mut p: Placer, cols: &[Color], rules: Rules) -> Result<Scene> {
    let c = p.rng.choose(cols, 3);
    let centre = p.spot(0.12)?;
    let yaw = p.rng.range(-PI, PI);
    let peg = |k: usize| {
        let d = rotate([(k as f32 - 1.0) * 0.075, 0.0], yaw);
        [centre[0] + d[0], centre[1] + d[1]]
    };
    let stand = Shape::Rect {
        hx: 0.115,
        hy: 0.04,
    };
    p.add(
        Kind::Slab,
        stand,
        brown(0.9),
        [centre[0], centre[1], 0.0],
        yaw,
        0.01,
    );
    for (k, s) in [1.3, 1.0, 0.7].iter().enumerate() {
        let w = peg(k);
        let sq = Shape::Rect {
            hx: 0.036,
            hy: 0.036,
        };
        p.add(Kind::Mark, sq, brown(*s), [w[0], w[1], 0.01], yaw, 0.0);
        p.add(
            Kind::Mark,
            Shape::Disc { r: 0.005 },
            [40, 34, 30],
            [w[0], w[1], 0.01],
            yaw,
            0.0,
        );
    }
    const H: f32 = 0.012;
    let radii = [0.033, 0.027, 0.021];
    let start = peg(0);
    let disks: Vec<u8> = (0..3)
        .map(|k| {
            let shape = Shape::Ring {
                r: radii[k],
                inner: 0.0065,
            };
            let z = 0.01 + k as f32 * H;
            p.add(
                Kind::Solid,
                shape,
                c[k].rgb(),
                [start[0], start[1], z],
                0.0,
                H,
            )
        })
        .collect();
    // Optimal 3-disk solution from peg 0 to peg 2: (disk, to peg); disk 2 is the smallest.
    let moves = [(2, 2), (1, 1), (2, 1), (0, 2), (2, 0), (1, 2), (2, 2)];
    let mut stacks: [Vec<usize>; 3] = [vec![0, 1, 2], vec![], vec![]];
    let places = [
        "the lighter brown side",
        "the middle of the stand",
        "the darker brown side",
    ];
    let mut goals = Vec::new();
    for &(d, to) in &moves {
        for s in stacks.iter_mut() {
            s.retain(|&x| x != d);
        }
        let z = 0.01 + stacks[to].len() as f32 * H;
        stacks[to].push(d);
        let w = peg(to);
        let instr = format!("move the {} ring to {}", c[d].name(), places[to]);
        goals.push(pose_goal(
            disks[d],
            [w[0], w[1], 0.0],
            z,
            0.012,
            instr,
            rules,
        ));
    }
    sequence(p.objects, goals)
}

/// A kit board with three shaped holes; "put the {colour} {shape} in the {shape} hole".
fn kits(mut p: Placer, cols: &[Color], rules: Rules) -> Result<Scene> {
    let shapes = p.rng.choose(&[SEEN_PIECES, UNSEEN_PIECES].concat(), 3);
    let c = p.rng.choose(cols, 3);
    let centre = p.spot(0.11)?;
    let yaw = p.rng.range(-PI, PI);
    let board = Shape::Rect { hx: 0.1, hy: 0.04 };
    p.add(
        Kind::Slab,
        board,
        [205, 190, 160],
        [centre[0], centre[1], 0.0],
        yaw,
        0.004,
    );
    let scale = 0.022;
    let mut holes = Vec::new();
    for (k, &s) in shapes.iter().enumerate() {
        let d = rotate([(k as f32 - 1.0) * 0.066, 0.0], yaw);
        let hyaw = p.rng.range(-PI, PI);
        let w = [centre[0] + d[0], centre[1] + d[1]];
        let shape = Shape::Piece { piece: s, scale };
        p.add(
            Kind::Mark,
            shape,
            [70, 62, 52],
            [w[0], w[1], 0.004],
            hyaw,
            0.0,
        );
        holes.push([w[0], w[1], hyaw]);
    }
    let mut goals = Vec::new();
    for k in 0..3 {
        let shape = Shape::Piece {
            piece: shapes[k],
            scale: scale * 0.95,
        };
        let id = p.scatter(Kind::Solid, shape, c[k].rgb(), 0.02)?;
        let name = shapes[k].name();
        let instr = format!("put the {} {name} in the {name} hole", c[k].name());
        goals.push(pose_goal(id, holes[k], 0.004, 0.012, instr, rules));
    }
    sequence(p.objects, goals)
}

/// A randomly sized box to align with an L-shaped corner marker.
fn align_box_corner(mut p: Placer, rules: Rules) -> Result<Scene> {
    let (hx, hy) = (p.rng.range(0.025, 0.045), p.rng.range(0.02, 0.035));
    // Reserve the whole target footprint, then put the corner marker at its corner.
    let centre = p.spot(0.06)?;
    let yaw = p.rng.range(-PI, PI);
    let d = rotate([hx, hy], yaw);
    let corner = [centre[0] - d[0], centre[1] - d[1]];
    let (len, w) = (0.05, 0.004);
    let green = Color::Green.rgb();
    let arms = [
        ([len / 2.0, -w / 2.0], [len / 2.0, w / 2.0]),
        ([-w / 2.0, len / 2.0], [w / 2.0, len / 2.0]),
    ];
    for (c, half) in arms {
        let d = rotate([c[0] - w, c[1] - w], yaw);
        let shape = Shape::Rect {
            hx: half[0],
            hy: half[1],
        };
        p.add(
            Kind::Mark,
            shape,
            green,
            [corner[0] + d[0], corner[1] + d[1], 0.0],
            yaw,
            0.0,
        );
    }
    let id = p.scatter(
        Kind::Solid,
        Shape::Rect { hx, hy },
        Color::Brown.rgb(),
        0.03,
    )?;
    let instr = "pick up the randomly sized box and align one of its corners to the L-shaped marker on the tabletop".to_string();
    let goals = vec![pose_goal(
        id,
        [centre[0], centre[1], yaw],
        0.0,
        0.01,
        instr.clone(),
        rules,
    )];
    group(p.objects, goals, instr)
}

/// Ravens' block insertion: an L-shaped block into its fixture.
fn block_insertion(mut p: Placer, rules: Rules) -> Result<Scene> {
    let centre = p.spot(0.06)?;
    let yaw = p.rng.range(-PI, PI);
    let plate = Shape::Rect {
        hx: 0.045,
        hy: 0.045,
    };
    p.add(
        Kind::Slab,
        plate,
        Color::Green.rgb(),
        [centre[0], centre[1], 0.0],
        yaw,
        0.006,
    );
    let l = Shape::Piece {
        piece: Piece::LetterL,
        scale: 0.035,
    };
    p.add(
        Kind::Mark,
        l,
        [30, 70, 30],
        [centre[0], centre[1], 0.006],
        yaw,
        0.0,
    );
    let block = Shape::Piece {
        piece: Piece::LetterL,
        scale: 0.033,
    };
    let id = p.scatter(Kind::Solid, block, Color::Red.rgb(), 0.03)?;
    let instr = "insert the red L-shaped block into the green fixture".to_string();
    let goals = vec![pose_goal(
        id,
        [centre[0], centre[1], yaw],
        0.006,
        0.01,
        instr.clone(),
        rules,
    )];
    group(p.objects, goals, instr)
}
