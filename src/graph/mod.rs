//! Static graphs: build with shape inference ([`Graph`]), plan memory by liveness
//! ([`plan::MemoryPlan`]), and execute with bind groups made once and every dispatch recorded into
//! one compute pass ([`Executable`]); [`run_op`] runs one op eagerly through such a graph.

mod builder;
mod eager;
mod executor;
pub mod plan;

pub use builder::{Graph, ValueId};
pub use eager::run_op;
pub use executor::{Executable, MemoryReport};
