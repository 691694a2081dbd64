//! Tabletop manipulation suite (CLIPort-style tasks), pure Rust and deterministic.
//!
//! - [`world`]: table, colours, shapes, objects, effector, support geometry;
//! - [`render`]: CPU rasteriser for the top-down camera (RGB + object-id map);
//! - [`env`]: kinematic stepping with 7-d delta actions, scoring;
//! - [`rules`]: CLIPort's task rules or the suite's stricter ones, as a named choice;
//! - [`tasks`]: task registry, suites, scene and goal sampling;
//! - [`oracle`]: scripted pick-and-place demonstrations;
//! - [`primitive`]: the pick-and-place primitive (pick pose, place pose) as six coarse actions;
//! - [`policy`]: the policy trait, oracle and random policies, evaluation loop;
//! - [`dataset`]: episode files (safetensors) and collection with `index.json`.
//!
//! A task instance (task, split, seed) is one scene; multi-step tasks (Hanoi, pyramid, kits,
//! packing) take several pick-and-place steps, and each step is its own episode file: the
//! planner plans one pick-and-place and replans from the new observation.

pub mod dataset;
pub mod env;
pub mod oracle;
pub mod phases;
pub mod policy;
pub mod primitive;
pub mod render;
pub mod rng;
pub mod rules;
pub mod tasks;
pub mod world;

/// Image sizes the suite accepts (square).
pub const MIN_SIZE: usize = 16;
pub const MAX_SIZE: usize = 512;
