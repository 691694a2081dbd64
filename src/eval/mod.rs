//! `ardup-gpu eval`: the paper's Tables 1/2 through the Rust engine. For each held-out task
//! and each planner variant (ARDuP with predicted active regions, the no-active-region
//! ablation, ground-truth active regions), episodes run closed-loop in the simulator: plan one
//! pick-and-place from the current frame and instruction, execute its six actions open-loop,
//! replan. Reported per (variant, task): success rate with a 95 % Wilson interval, mean reward
//! and the task loss (mean L1 between the IDM's actions and the oracle's from the same state).
//!
//! - [`variant`]: the variants and how each gets its active region;
//! - [`demo_video`]: the `oracle-video` ceiling (true future frames through the VAE and IDM);
//! - [`episodes`]: the batched closed loop over episodes ([`episodes::ScenePlanner`]);
//! - [`stats`]: Wilson interval, task loss;
//! - [`report`]: rows, JSON lines, the human table;
//! - [`chart`], [`glyphs`]: the PNG bar chart with a built-in bitmap font;
//! - [`examples`]: example plan GIFs;
//! - [`journal`]: the episode journal that lets a long evaluation resume after a stop;
//! - [`run`]: the whole command (checks, models, planners, output folder).
//!
//! Determinism: a plan's noise is seeded by (`--seed`, scene seed, step), never by batch
//! position, and no kernel mixes rows of a batch, so with the same seed, batch size and adapter
//! the table is bit-identical.

pub mod chart;
pub mod cputime;
pub mod demo_video;
pub mod episodes;
pub mod examples;
pub mod glyphs;
pub mod journal;
pub mod report;
pub mod run;
pub mod stats;
pub mod variant;

pub use report::Row;
pub use run::{default_batch, run, EvalOutcome, EvalRequest, VariantTiming, TEST_SEED};
pub use variant::Variant;
