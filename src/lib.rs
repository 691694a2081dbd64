//! ardup-gpu: ARDuP (Active Region Video Diffusion for Universal Policies) on portable WGSL compute.
//!
//! Layers, bottom up: [`dtype`] (storage dtypes), [`gpu`] (device, buffers, pipelines,
//! profiling), [`tensor`] (GPU and host tensors), [`weights`] (the safetensors file format),
//! [`ops`] (one op family per file: shape rule, kernel launch, CPU reference), [`graph`] (static
//! graph builder, liveness memory plan, recorded executor), and the application layers on top
//! ([`sim`] the tabletop suite).

pub mod bench;
pub mod diffusion;
pub mod dtype;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod graph;
pub mod interrupt;
pub mod labels;
pub mod models;
pub(crate) mod nn;
pub mod ops;
pub mod pipeline;
pub mod shard;
pub mod sim;
pub mod tensor;
pub mod weights;

pub use error::{Error, Result};
