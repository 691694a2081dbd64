//! Tabletop suite: scoring, oracle, coarse replay, determinism, episode files, bad input.

mod common;

use ardup_gpu::sim::dataset::{self, CollectSpec, Episode};
use ardup_gpu::sim::env::Env;
use ardup_gpu::sim::phases;
use ardup_gpu::sim::policy::{evaluate, OraclePolicy, Policy, RandomPolicy};
use ardup_gpu::sim::render::ARM_ID;
use ardup_gpu::sim::rules::{Rules, ALL_RULES};
use ardup_gpu::sim::tasks::{all_tasks, resolve, Check, Split, TaskId};
use ardup_gpu::sim::world::{Kind, Shape, FLOOR, WALL};

const SEEDS: u64 = 5;

fn tmp_dir(name: &str) -> common::Scratch {
    common::Scratch::dir(&format!("sim-{name}"))
}

#[test]
fn oracle_dense_demos_succeed_on_every_task() {
    for rules in ALL_RULES {
        for task in all_tasks() {
            for split in [Split::Train, Split::Test] {
                for seed in 0..SEEDS {
                    let (eps, reward) = dataset::demonstrate(task, split, seed, 32, rules).unwrap();
                    assert!(
                        reward > 0.99,
                        "{} {split:?} seed {seed} {rules}: reward {reward}",
                        task.name()
                    );
                    assert!(!eps.is_empty());
                }
            }
        }
    }
}

#[test]
fn oracle_policy_coarse_chunks_succeed_in_eval() {
    for rules in ALL_RULES {
        for task in all_tasks() {
            let mut make = |env: &Env| Box::new(OraclePolicy::new(env)) as Box<dyn Policy>;
            let s = evaluate(task, Split::Test, 100, SEEDS as usize, 32, rules, &mut make).unwrap();
            assert_eq!(s.success_rate, 1.0, "{} {rules}: {s:?}", task.name());
            assert!((s.mean_reward - 1.0).abs() < 1e-6);
        }
    }
}

#[test]
fn a_noisy_oracle_is_repeatable_and_fails_where_the_task_needs_precision() {
    use ardup_gpu::sim::policy::ActionNoise;
    let pair = TaskId::parse("packing-boxes-pairs-unseen-colors").unwrap();
    let bowl = TaskId::parse("put-block-in-bowl-seen-colors").unwrap();
    let score = |task, noise: ActionNoise| {
        let mut make = |env: &Env| Box::new(OraclePolicy::noisy(env, noise)) as Box<dyn Policy>;
        evaluate(task, Split::Test, 10000, 20, 32, Rules::Cliport, &mut make).unwrap()
    };
    let none = ActionNoise { xy: 0.0, yaw: 0.0 };
    let coarse = ActionNoise {
        xy: 0.006,
        yaw: 10f32.to_radians(),
    };
    assert_eq!(score(pair, none).success_rate, 1.0);
    let noisy = score(pair, coarse);
    assert_eq!(noisy, score(pair, coarse), "same scenes, same noise");
    // Pack Pair's tiles leave 6 mm between boxes: a few mm of error already spoils packing.
    assert!(noisy.success_rate < 0.5, "{noisy:?}");
    // A bowl 8 cm across (CLIPort's 5 cm pose match) takes the same error in its stride.
    assert!(score(bowl, coarse).success_rate >= 0.9);
}

#[test]
fn random_policy_rarely_succeeds() {
    let (tasks, split) = resolve("test").unwrap();
    for rules in ALL_RULES {
        for &task in &tasks {
            let mut make = |env: &Env| Box::new(RandomPolicy::new(env.seed)) as Box<dyn Policy>;
            let s = evaluate(task, split, 0, 10, 32, rules, &mut make).unwrap();
            assert!(s.success_rate < 0.5, "{} {rules}: {s:?}", task.name());
        }
    }
}

fn collect_into(dir: &std::path::Path, suite: &str, instances: usize) -> dataset::Index {
    let (tasks, split) = resolve(suite).unwrap();
    let spec = CollectSpec {
        suite,
        tasks,
        split,
        instances,
        seed: 3,
        size: 32,
        rules: Rules::Cliport,
        shard: ardup_gpu::shard::Shard::WHOLE,
        instructions: Default::default(),
        out: dir,
    };
    dataset::collect(&spec, &mut |_| {}).unwrap()
}

#[test]
fn same_seed_gives_byte_identical_episode_files() {
    let (a, b) = (tmp_dir("det-a"), tmp_dir("det-b"));
    let ia = collect_into(&a, "train", 11);
    let ib = collect_into(&b, "train", 11);
    assert_eq!(ia, ib);
    assert!(
        ia.episodes > 11,
        "multi-step tasks give several episodes per instance"
    );
    for name in ia.files.iter().map(String::as_str).chain(["index.json"]) {
        let (x, y) = (
            std::fs::read(a.join(name)).unwrap(),
            std::fs::read(b.join(name)).unwrap(),
        );
        assert!(x == y, "{name} differs between runs");
    }
    let leftovers = std::fs::read_dir(&a).unwrap().filter(|e| {
        e.as_ref()
            .unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".tmp")
    });
    assert_eq!(leftovers.count(), 0);
}

/// Replaying the 6 stored coarse actions of every step, in order, in a fresh environment from
/// the same seed reaches each step's recorded reward.
#[test]
fn replaying_coarse_actions_reproduces_each_step() {
    for task in all_tasks() {
        let (eps, _) = dataset::demonstrate(task, Split::Train, 7, 32, Rules::Cliport).unwrap();
        let mut env = Env::reset(task, Split::Train, 7, Rules::Cliport).unwrap();
        for ep in &eps {
            assert_eq!(ep.actions.len(), 6);
            assert_eq!(ep.dense.len(), phases::DENSE_STEPS);
            assert_eq!(
                ep.actions[1][6], 1.0,
                "suction on at the end of the descent"
            );
            assert_eq!(
                ep.actions[4][6], 0.0,
                "released at the end of the place descent"
            );
            let r = env.execute(&ep.actions);
            assert!(
                (r - ep.meta.reward_after).abs() < 1e-6 && r > ep.meta.reward_before,
                "{} step {}: replay reward {r}, recorded {}",
                task.name(),
                ep.meta.step,
                ep.meta.reward_after
            );
        }
        assert!(env.reward > 0.99, "{}", task.name());
    }
}

#[test]
fn episode_files_round_trip_with_consistent_masks() {
    let dir = tmp_dir("roundtrip");
    let index = collect_into(&dir, "test", 3);
    assert_eq!(index.tasks.len(), 3);
    assert_eq!(index.action_stats.count, index.episodes * 6);
    for name in &index.files {
        let ep = Episode::load(&dir.join(name)).unwrap();
        let s = ep.meta.size;
        assert_eq!(ep.frames.len(), 7 * s * s * 3);
        let moved = ep.meta.moved[0];
        let mask_px = ep.active_mask.iter().filter(|&&m| m == 1).count();
        assert!(mask_px > 0, "{name}: the moved object is visible in x0");
        for (m, id) in ep.active_mask.iter().zip(&ep.object_ids) {
            assert_eq!(
                *m == 1,
                *id == moved,
                "{name}: mask = pixels of the moved object"
            );
        }
        assert!(ep.object_ids.contains(&ARM_ID), "{name}: the arm is in x0");
        assert!(!ep.meta.instruction.is_empty());
        // One symmetry order per moved object, as the world's shape gives it.
        assert_eq!(ep.meta.moved_symmetry.len(), ep.meta.moved.len(), "{name}");
        assert!(ep.meta.moved_symmetry.iter().all(|&k| k <= 6), "{name}");
    }
    // Blocks (square) turn into themselves every quarter turn, bowls under any turn.
    let metas: Vec<_> = index
        .files
        .iter()
        .map(|n| Episode::load(&dir.join(n)).unwrap().meta)
        .collect();
    let bowl_task = metas
        .iter()
        .find(|m| m.task.starts_with("put-block-in-bowl"))
        .expect("a Place Bowl episode");
    assert_eq!(bowl_task.moved_symmetry, vec![4], "a square block moves");
}

#[test]
fn arm_is_visible_in_every_frame() {
    let (eps, _) = dataset::demonstrate(
        TaskId::parse("packing-seen-objects-seq").unwrap(),
        Split::Train,
        1,
        64,
        Rules::Cliport,
    )
    .unwrap();
    for ep in &eps {
        for f in 0..7 {
            let img = ep.frame(f);
            // The arm's grey (128, 132, 140) appears in every frame.
            let grey = img.data.chunks(3).filter(|p| p == &[128, 132, 140]).count();
            assert!(grey > 0, "frame {f} of step {} lacks the arm", ep.meta.step);
        }
    }
}

#[test]
fn corrupted_or_truncated_files_name_file_and_tensor() {
    let dir = tmp_dir("corrupt");
    let index = collect_into(&dir, "put-block-in-bowl-seen-colors", 1);
    let path = dir.join(&index.files[0]);
    let bytes = std::fs::read(&path).unwrap();

    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).unwrap();
    let err = Episode::load(&truncated).unwrap_err().to_string();
    assert!(err.contains("truncated.safetensors"), "{err}");

    // Same header, a tensor renamed: the error names the missing tensor.
    let renamed = dir.join("renamed.safetensors");
    let mut patched = bytes.clone();
    let at = find(&bytes, b"\"active_mask\"").unwrap();
    patched[at + 9] = b'o';
    std::fs::write(&renamed, &patched).unwrap();
    let err = Episode::load(&renamed).unwrap_err().to_string();
    assert!(
        err.contains("renamed.safetensors") && err.contains("active_mask"),
        "{err}"
    );

    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"not a file").unwrap();
    let err = Episode::load(&garbage).unwrap_err().to_string();
    assert!(err.contains("garbage.safetensors"), "{err}");
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[test]
fn unknown_names_list_the_valid_ones() {
    let err = resolve("trian").unwrap_err().to_string();
    assert!(
        err.contains("train") && err.contains("put-block-in-bowl-seen-colors"),
        "{err}"
    );
    let err = TaskId::parse("hanoi").unwrap_err().to_string();
    assert!(err.contains("towers-of-hanoi-seq-seen-colors"), "{err}");
}

fn cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_ardup-gpu"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cli_collect_refuses_non_empty_folder_unless_forced_and_eval_prints_json() {
    let dir = tmp_dir("cli");
    std::fs::write(dir.join("keep.txt"), "x").unwrap();
    let d = dir.to_str().unwrap();
    let base = [
        "sim",
        "collect",
        "--suite",
        "block-insertion",
        "--episodes",
        "2",
        "--size",
        "32",
        "--out",
        d,
    ];
    let out = cli(&base);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--force"));
    let out = cli(&[&base[..], &["--force"]].concat());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.join("keep.txt").exists() && dir.join("index.json").exists());

    let out = cli(&[
        "sim",
        "eval",
        "--policy",
        "oracle",
        "--suite",
        "test",
        "--episodes",
        "2",
        "--size",
        "32",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 3);
    for r in rows {
        assert_eq!(r["success_rate"], 1.0);
        assert_eq!(r["episodes"], 2);
        assert!(r["task"].is_string() && r["mean_reward"].is_number());
    }
    let out = cli(&["sim", "eval", "--suite", "nope"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("valid suites"));
    let out = cli(&["sim", "eval", "--policy", "random", "--noise-mm", "3"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("perturb the oracle"));
}

// ---- Rules: CLIPort's (the default) against the strict ones ----

fn place_bowl(rules: Rules) -> Env {
    Env::reset(
        TaskId::parse("put-block-in-bowl-seen-colors").unwrap(),
        Split::Test,
        10_000,
        rules,
    )
    .unwrap()
}

/// Moves goal 0's object to (x, y, bottom z) with yaw 0.
fn put(env: &mut Env, x: f32, y: f32, z: f32) -> usize {
    let i = env.world.index_of(env.scene.goals[0].object).unwrap();
    let o = &mut env.world.objects[i];
    o.pos = [x, y, z];
    o.yaw = 0.0;
    i
}

fn anchor_of(env: &Env) -> [f32; 3] {
    let anchor = match &env.scene.goals[0].check {
        Check::Match { anchors, .. } | Check::InRegion { regions: anchors } => anchors[0],
        other => panic!("unexpected check {other:?}"),
    };
    env.world.objects[env.world.index_of(anchor).unwrap()].pos
}

#[test]
fn place_bowl_under_cliport_rules_is_a_5_cm_xy_pose_match() {
    for (offset, z, cliport, strict) in [
        (0.0, FLOOR, true, true),
        // On the table beside the bowl's inner disc: CLIPort checks x and y only.
        (0.045, 0.0, true, false),
        (0.055, 0.0, false, false),
    ] {
        for (rules, want) in [(Rules::Cliport, cliport), (Rules::Strict, strict)] {
            let mut env = place_bowl(rules);
            let b = anchor_of(&env);
            put(&mut env, b[0] + offset, b[1], z);
            assert_eq!(env.goal_met(0), want, "{rules} offset {offset}");
        }
    }
}

#[test]
fn zone_metric_gives_partial_credit_by_bounding_box_points() {
    let task = TaskId::parse("packing-unseen-objects-group").unwrap();
    let mut env = Env::reset(task, Split::Test, 10_000, Rules::Cliport).unwrap();
    let Check::Zone { zone, .. } = env.scene.goals[0].check else {
        panic!("Pack Object scores by the zone metric");
    };
    let zi = env.world.index_of(zone).unwrap();
    env.world.objects[zi].yaw = 0.0;
    let c = env.world.objects[zi].clone();
    let Shape::Rect { hx, .. } = c.shape else {
        panic!("box")
    };
    // A 5 cm flat piece, 3 cm tall: np.arange over its box gives 3 x 3 x 2 = 18 points,
    // at -25, -5 and +15 mm in x.
    put(&mut env, c.pos[0], c.pos[1], FLOOR);
    assert_eq!(env.goal_credit(0), (18.0, 18.0));
    assert!(env.goal_met(0));
    // Centre 10 mm inside the box's edge: the +15 mm column is outside, so 12 of 18.
    put(&mut env, c.pos[0] + hx - 0.010, c.pos[1], FLOOR);
    assert_eq!(env.goal_credit(0), (12.0, 18.0));
    assert!(!env.goal_met(0));
    let reward = env.execute(&[]);
    let (other, of) = env.goal_credit(1);
    assert!(
        (reward - (12.0 + other) / (18.0 + of)).abs() < 1e-6,
        "{reward}"
    );
    // Strict rules: containment of the footprint, all or nothing.
    let mut strict = Env::reset(task, Split::Test, 10_000, Rules::Strict).unwrap();
    strict.world.objects[zi].yaw = 0.0;
    put(&mut strict, c.pos[0] + hx - 0.010, c.pos[1], FLOOR);
    assert_eq!(strict.goal_credit(0), (0.0, 1.0));
}

#[test]
fn cliport_pick_descends_to_contact_and_strict_needs_the_top() {
    const ON: [f32; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    for (above, cliport, strict) in [
        (0.003, true, true),
        (0.03, true, false),
        (0.07, false, false),
    ] {
        for (rules, want) in [(Rules::Cliport, cliport), (Rules::Strict, strict)] {
            let mut env = place_bowl(rules);
            let i = env.world.index_of(env.scene.goals[0].object).unwrap();
            let o = env.world.objects[i].clone();
            env.world.effector.pos = [o.pos[0], o.pos[1], o.top() + above];
            env.step(&ON);
            assert_eq!(env.world.held.is_some(), want, "{rules}, {above} m above");
            if want {
                assert_eq!(env.world.held.unwrap().index, i);
                // The cup comes back up with it: lifting 5 cm lifts the block to hang below.
                env.step(&[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0]);
                let b = &env.world.objects[i];
                let want_z = env.world.effector.pos[2] - o.height;
                assert!(
                    (b.pos[2] - want_z).abs() < 0.004,
                    "{rules}: {} vs {want_z}",
                    b.pos[2]
                );
            }
        }
    }
    // Over an empty bowl's floor the cup touches the bowl, which is not graspable.
    let mut env = place_bowl(Rules::Cliport);
    let b = anchor_of(&env);
    let wanted = env.scene.goals[0].object;
    let free = !env
        .world
        .objects
        .iter()
        .any(|o| o.id != wanted && o.kind == Kind::Solid && o.covers(b[0], b[1]));
    assert!(free, "the scene's first bowl starts empty");
    env.world.effector.pos = [b[0], b[1], FLOOR + 0.02];
    env.step(&ON);
    assert!(env.world.held.is_none());
}

/// Leaves of the tiling in the container's frame, as (min x, min y, max x, max y).
fn tile_in_box(env: &Env, k: usize) -> [f32; 4] {
    let g = &env.scene.goals[k];
    let Check::Zone { zone, .. } = g.check else {
        panic!("zone goal")
    };
    let c = &env.world.objects[env.world.index_of(zone).unwrap()];
    let o = &env.world.objects[env.world.index_of(g.object).unwrap()];
    let Shape::Rect { hx, hy } = o.shape else {
        panic!("box")
    };
    let l = c.to_local(g.target[0], g.target[1]);
    [l[0] - hx, l[1] - hy, l[0] + hx, l[1] + hy]
}

#[test]
fn pack_pair_under_cliport_rules_tiles_a_container_with_boxes() {
    let task = TaskId::parse("packing-boxes-pairs-unseen-colors").unwrap();
    let mut counts = Vec::new();
    for seed in 10_000..10_200 {
        let env = Env::reset(task, Split::Test, seed, Rules::Cliport).unwrap();
        assert_eq!(env.scene.max_steps, 20);
        let n = env.scene.goals.len();
        counts.push(n);
        let Check::Zone { zone, z_max } = env.scene.goals[0].check else {
            panic!("zone goal")
        };
        assert_eq!(z_max, 0.0525);
        let c = &env.world.objects[env.world.index_of(zone).unwrap()];
        let Shape::Rect { hx, hy } = c.shape else {
            panic!("container")
        };
        let tiles: Vec<[f32; 4]> = (0..n).map(|k| tile_in_box(&env, k)).collect();
        for (a, t) in tiles.iter().enumerate() {
            assert!(
                t[0] > -hx + WALL && t[1] > -hy + WALL && t[2] < hx - WALL && t[3] < hy - WALL,
                "seed {seed}: tile {t:?} outside the {hx} x {hy} box's walls"
            );
            for u in &tiles[a + 1..] {
                let apart = t[2] <= u[0] || u[2] <= t[0] || t[3] <= u[1] || u[3] <= t[1];
                assert!(apart, "seed {seed}: tiles {t:?} and {u:?} overlap");
            }
        }
        // Every target is in a colour the instruction names; 4 distractor boxes in others.
        let targets: Vec<u8> = env.scene.goals.iter().map(|g| g.object).collect();
        let solids: Vec<_> = env
            .world
            .objects
            .iter()
            .filter(|o| o.kind == Kind::Solid)
            .collect();
        assert_eq!(solids.len(), n + 4, "seed {seed}");
        let named: Vec<[u8; 3]> = ardup_gpu::sim::world::EVAL_COLORS
            .iter()
            .filter(|c| env.instruction().contains(&format!(" {} ", c.name())))
            .map(|c| c.rgb())
            .collect();
        for o in solids {
            let target = targets.contains(&o.id);
            assert_eq!(
                named.contains(&o.rgb),
                target,
                "seed {seed}: {}",
                env.instruction()
            );
        }
    }
    counts.sort();
    let (median, max) = (counts[counts.len() / 2], counts[counts.len() - 1]);
    println!(
        "pack pair targets over 200 scenes: median {median}, max {max}, min {}",
        counts[0]
    );
    assert!(
        (3..=6).contains(&median) && max <= 18,
        "median {median}, max {max}"
    );
}

#[test]
fn budgets_follow_the_task_files_under_cliport_rules() {
    let budget = |name: &str, rules| {
        let t = TaskId::parse(name).unwrap();
        Env::reset(t, t.default_split(), 4, rules)
            .unwrap()
            .scene
            .max_steps
    };
    assert_eq!(
        budget("stack-block-pyramid-seq-seen-colors", Rules::Cliport),
        12
    );
    assert_eq!(
        budget("stack-block-pyramid-seq-seen-colors", Rules::Strict),
        7
    );
    assert_eq!(
        budget("towers-of-hanoi-seq-seen-colors", Rules::Cliport),
        14
    );
    assert_eq!(budget("assembling-kits-seq-seen-colors", Rules::Cliport), 3);
    assert_eq!(budget("packing-unseen-objects-group", Rules::Cliport), 3);
    assert_eq!(
        budget("packing-boxes-pairs-seen-colors", Rules::Cliport),
        20
    );
    let strict = Env::reset(
        TaskId::parse("packing-boxes-pairs-seen-colors").unwrap(),
        Split::Train,
        4,
        Rules::Strict,
    )
    .unwrap();
    assert_eq!(strict.scene.max_steps, strict.scene.goals.len() + 1);
}

#[test]
fn oracle_placements_are_measured_from_the_goal() {
    for (name, most_mm) in [
        ("put-block-in-bowl-seen-colors", 1.0),
        ("stack-block-pyramid-seq-seen-colors", 1.0),
        // Packing: distance from the container's centre, up to a tile's offset.
        ("packing-boxes-pairs-unseen-colors", 80.0),
    ] {
        let task = TaskId::parse(name).unwrap();
        let mut env = Env::reset(task, task.default_split(), 3, Rules::Cliport).unwrap();
        assert!(env.placement_errors_mm().is_empty(), "nothing moved yet");
        let mut policy = OraclePolicy::new(&env);
        while !env.done() {
            let frame = env.observe(32);
            let chunk = policy.act(&frame.image, env.instruction());
            env.execute(&chunk);
        }
        let errors = env.placement_errors_mm();
        assert_eq!(errors.len(), env.scene.goals.len(), "{name}");
        assert!(errors.iter().all(|&e| e < most_mm), "{name}: {errors:?}");
    }
}

#[test]
fn cli_names_rules_and_their_sources() {
    let out = cli(&["sim", "tasks"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for s in [
        "put_block_in_bowl.py:17",
        "packing_boxes_pairs.py:17",
        "primitives.py:36-46",
    ] {
        assert!(text.contains(s), "sim tasks lacks {s}");
    }
    let out = cli(&["sim", "eval", "--rules", "cliprt", "--episodes", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("valid rules: cliport, strict"), "{err}");
    assert_eq!(Rules::parse("strict").unwrap(), Rules::Strict);
    assert!(Rules::parse("").is_err());
}

/// Negative numbers get their reason (not clap's "unexpected argument"), sizes that scale
/// memory or time have upper bounds, and a replay refuses an extension it cannot write.
#[test]
fn cli_numbers_are_bounded_and_negative_ones_refused_with_the_reason() {
    for (args, want) in [
        (&["eval", "--steps", "-1"][..], "must be at least 1, got -1"),
        (
            &["plan", "--guidance", "-1", "--out", "x"][..],
            "must be in 0..=100, got -1",
        ),
        (
            &["sim", "eval", "--episodes", "0"][..],
            "must be at least 1, got 0",
        ),
        (
            &["sim", "eval", "--episodes", "-1"][..],
            "must be at least 1, got -1",
        ),
        (
            &["label", "ds", "--grid", "100000"][..],
            "must be at most 512",
        ),
        (&["label", "ds", "--tau", "-1"][..], "must be in 0..=1000"),
        (&["eval", "--batch", "100000"][..], "must be at most 256"),
        (
            &["eval", "--seed", "-3"][..],
            "a seed is a whole number from 0",
        ),
        (
            &["sim", "replay", "ep", "--scale", "0", "--out", "e.gif"][..],
            "at least 1",
        ),
        (
            &["sim", "replay", "ep", "--out", "e.jpg"][..],
            "writes a .gif",
        ),
    ] {
        let out = cli(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!err.contains("unexpected argument"), "{args:?}: {err}");
    }
}

/// A collection that fails part way (here: the second episode's name is taken by a folder, as
/// a full disk would fail a write) leaves neither its first episode, nor a temporary, nor an
/// index behind.
#[test]
fn a_failed_collection_leaves_nothing_half_written() {
    let dir = tmp_dir("collect-fail");
    let blocker = dir.join("block-insertion-s000001-p00.safetensors");
    std::fs::create_dir_all(blocker.join("occupied")).unwrap();
    let spec = CollectSpec {
        suite: "block-insertion",
        tasks: vec![TaskId::parse("block-insertion").unwrap()],
        split: Split::Train,
        instances: 2,
        seed: 0,
        size: 16,
        rules: Rules::Cliport,
        shard: ardup_gpu::shard::Shard::WHOLE,
        instructions: Default::default(),
        out: &dir,
    };
    let err = dataset::collect(&spec, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("block-insertion-s000001-p00.safetensors"),
        "{err}"
    );
    let left: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(
        left,
        vec!["block-insertion-s000001-p00.safetensors"],
        "{left:?}"
    );
}

/// `sim collect --shard I/N` on N machines, then `sim merge`: the same files, byte for byte,
/// as one unsharded collection (index.json included); an incomplete set of shards is refused.
#[test]
fn sharded_collection_merges_into_the_unsharded_dataset() {
    use ardup_gpu::shard::Shard;
    let whole = tmp_dir("shard-whole");
    collect_into(&whole, "train", 7);
    let parts: Vec<common::Scratch> = (1..=3).map(|i| tmp_dir(&format!("shard-{i}"))).collect();
    for (i, dir) in parts.iter().enumerate() {
        let (tasks, split) = resolve("train").unwrap();
        let spec = CollectSpec {
            suite: "train",
            tasks,
            split,
            instances: 7,
            seed: 3,
            size: 32,
            rules: Rules::Cliport,
            shard: Shard {
                index: i + 1,
                count: 3,
            },
            instructions: Default::default(),
            out: dir,
        };
        let ix = dataset::collect(&spec, &mut |_| {}).unwrap();
        assert_eq!(ix.instances, [3, 2, 2][i]);
    }
    let merged = tmp_dir("shard-merged");
    let dirs: Vec<std::path::PathBuf> = parts.iter().rev().map(|d| d.to_path_buf()).collect();
    dataset::merge(&dirs, &merged).unwrap();
    let names = |d: &std::path::Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        v.sort();
        v
    };
    assert_eq!(names(&merged), names(&whole));
    for n in names(&whole) {
        let same =
            std::fs::read(whole.join(&n)).unwrap() == std::fs::read(merged.join(&n)).unwrap();
        assert!(same, "{n} differs from the unsharded collection");
    }
    let e = dataset::merge(&dirs[..2], &tmp_dir("shard-partial"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("is missing"), "{e}");
}

/// SIGTERM during `sim collect` removes the episodes it wrote (no index.json yet, so they are
/// no dataset) and exits 130: the folder is left as it was, empty.
#[test]
fn a_signalled_collect_leaves_no_partial_dataset() {
    let dir = tmp_dir("sigterm");
    let out = dir.join("data");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_ardup-gpu"))
        .args([
            "sim",
            "collect",
            "--suite",
            "train",
            "--episodes",
            "1000000",
            "--out",
        ])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let episodes = |p: &std::path::Path| {
        std::fs::read_dir(p).map_or(0, |d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().ends_with(".safetensors"))
                .count()
        })
    };
    let (code, stderr) = common::sigterm_when(child, "5 episodes", || episodes(&out) >= 5);
    assert_eq!(code, Some(130), "{stderr}");
    let left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn alternative_instructions_send_other_objects_from_the_same_first_frame() {
    use ardup_gpu::sim::tasks::{alternative, sample, Probe};
    use ardup_gpu::sim::world::Color;
    let task = TaskId::parse("put-block-in-bowl-seen-colors").unwrap();
    let mut kinds = Vec::new();
    for rules in ALL_RULES {
        for seed in 0..40 {
            let scene = sample(task, Split::Test, seed, rules).unwrap();
            let Some((alt, probe)) = alternative(task, &scene, rules) else {
                continue;
            };
            kinds.push(probe);
            assert_eq!(
                alt.objects, scene.objects,
                "seed {seed}: the objects are the scene's own"
            );
            assert_ne!(alt.instruction, scene.instruction);
            let colour = |id: u8| Color::of_rgb(alt.objects[id as usize - 1].rgb).unwrap();
            let named = colour(alt.goals[0].object);
            assert!(
                alt.instruction
                    .starts_with(&format!("put the {} block", named.name())),
                "seed {seed}: {:?} moves a {} block",
                alt.instruction,
                named.name()
            );
            for g in &alt.goals {
                assert!(scene.goals.iter().all(|o| o.object != g.object));
                assert_eq!(colour(g.object), named);
            }
            if probe == Probe::Swap {
                let (b, w) = (&scene.instruction, &alt.instruction);
                let words = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
                let (b, w) = (words(b), words(w));
                assert_eq!(
                    (b[2].as_str(), b[6].as_str()),
                    (w[6].as_str(), w[2].as_str()),
                    "{b:?} / {w:?}"
                );
            }
            let env = Env::with_scene(task, Split::Test, seed, rules, alt.clone());
            let (eps, reward) = dataset::demonstrate_in(env, 32).unwrap();
            assert!(
                reward > 0.99,
                "seed {seed} {rules}: the oracle fails the alternative ({reward})"
            );
            let (own, _) = dataset::demonstrate(task, Split::Test, seed, 32, rules).unwrap();
            assert_eq!(eps[0].frames[..32 * 32 * 3], own[0].frames[..32 * 32 * 3]);
            assert_ne!(eps[0].active_mask, own[0].active_mask);
        }
    }
    assert!(
        kinds.contains(&Probe::Swap) && kinds.contains(&Probe::OtherBlock),
        "{kinds:?}"
    );
    let other = TaskId::parse("packing-unseen-objects-group").unwrap();
    let scene = sample(other, Split::Test, 0, Rules::Cliport).unwrap();
    assert!(alternative(other, &scene, Rules::Cliport).is_none());
}

#[test]
fn an_alternative_collection_marks_its_probes_and_counts_what_it_skipped() {
    let dir = tmp_dir("alternative");
    let (tasks, split) = resolve("test").unwrap();
    let spec = CollectSpec {
        suite: "test",
        tasks,
        split,
        instances: 6,
        seed: 10_000,
        size: 16,
        rules: Rules::Cliport,
        shard: ardup_gpu::shard::Shard::WHOLE,
        instructions: dataset::Instructions::Alternative,
        out: &dir,
    };
    let ix = dataset::collect(&spec, &mut |_| {}).unwrap();
    assert_eq!(ix.instructions, dataset::Instructions::Alternative);
    let skipped: usize = ix.tasks.iter().map(|t| t.without_alternative).sum();
    // Only Place Bowl has alternatives: the four Pack Object and Pack Pair instances are skipped.
    assert!(skipped >= 4, "{:?}", ix.tasks);
    assert!(!ix.files.is_empty());
    for f in &ix.files {
        let ep = Episode::load(&dir.join(f)).unwrap();
        assert!(ep.meta.probe.is_some() && ep.meta.task.starts_with("put-block-in-bowl"));
    }
    let text = std::fs::read_to_string(dir.join("index.json")).unwrap();
    assert!(text.contains("\"instructions\": \"alternative\""));
}
