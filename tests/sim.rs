//! Tabletop suite: scoring, oracle, coarse replay, determinism, episode files, bad input.

use ardup_gpu::sim::dataset::{self, CollectSpec, Episode};
use ardup_gpu::sim::env::Env;
use ardup_gpu::sim::oracle;
use ardup_gpu::sim::policy::{evaluate, OraclePolicy, Policy, RandomPolicy};
use ardup_gpu::sim::render::ARM_ID;
use ardup_gpu::sim::tasks::{all_tasks, resolve, Split, TaskId};
use std::path::PathBuf;

const SEEDS: u64 = 5;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ardup-sim-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn oracle_dense_demos_succeed_on_every_task() {
    for task in all_tasks() {
        for split in [Split::Train, Split::Test] {
            for seed in 0..SEEDS {
                let (eps, reward) = dataset::demonstrate(task, split, seed, 32).unwrap();
                assert!(reward > 0.99, "{} {split:?} seed {seed}: reward {reward}", task.name());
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
