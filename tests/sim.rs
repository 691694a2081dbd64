//! Tabletop suite: scoring, oracle, coarse replay, determinism, episode files, bad input.

mod common;

use ardup_gpu::sim::dataset::{self, CollectSpec, Episode};
use ardup_gpu::sim::env::Env;
use ardup_gpu::sim::oracle;
use ardup_gpu::sim::policy::{evaluate, OraclePolicy, Policy, RandomPolicy};
use ardup_gpu::sim::render::ARM_ID;
use ardup_gpu::sim::tasks::{all_tasks, resolve, Split, TaskId};

const SEEDS: u64 = 5;

fn tmp_dir(name: &str) -> common::Scratch {
    common::Scratch::dir(&format!("sim-{name}"))
}

#[test]
fn oracle_dense_demos_succeed_on_every_task() {
    for task in all_tasks() {
        for split in [Split::Train, Split::Test] {
            for seed in 0..SEEDS {
                let (eps, reward) = dataset::demonstrate(task, split, seed, 32).unwrap();
                assert!(
                    reward > 0.99,
                    "{} {split:?} seed {seed}: reward {reward}",
                    task.name()
                );
                assert!(!eps.is_empty());
            }
        }
    }
}

#[test]
fn oracle_policy_coarse_chunks_succeed_in_eval() {
    for task in all_tasks() {
        let mut make = |env: &Env| Box::new(OraclePolicy::new(env)) as Box<dyn Policy>;
        let s = evaluate(task, Split::Test, 100, SEEDS as usize, 32, &mut make).unwrap();
        assert_eq!(s.success_rate, 1.0, "{}: {s:?}", task.name());
        assert!((s.mean_reward - 1.0).abs() < 1e-6);
    }
}

#[test]
fn random_policy_rarely_succeeds() {
    let (tasks, split) = resolve("test").unwrap();
    for task in tasks {
        let mut make = |env: &Env| Box::new(RandomPolicy::new(env.seed)) as Box<dyn Policy>;
        let s = evaluate(task, split, 0, 10, 32, &mut make).unwrap();
        assert!(s.success_rate < 0.5, "{}: {s:?}", task.name());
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
        let (eps, _) = dataset::demonstrate(task, Split::Train, 7, 32).unwrap();
        let mut env = Env::reset(task, Split::Train, 7).unwrap();
        for ep in &eps {
            assert_eq!(ep.actions.len(), 6);
            assert_eq!(ep.dense.len(), oracle::DENSE_STEPS);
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
    }
}

#[test]
fn arm_is_visible_in_every_frame() {
    let (eps, _) = dataset::demonstrate(
        TaskId::parse("packing-seen-objects-seq").unwrap(),
        Split::Train,
        1,
        64,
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
}
