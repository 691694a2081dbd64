//! Static graphs: build with shape inference ([`Graph`]), plan memory by liveness
//! ([`plan::MemoryPlan`]), and execute with bind groups made once and every dispatch recorded into
//! one compute pass ([`Executable`]).

mod builder;
mod executor;
pub mod plan;

pub use builder::{Graph, ValueId};
pub use executor::{Executable, MemoryReport};
