//! One op run eagerly: a graph of that op alone, its inputs bound in place, compiled and run
//! once. What the tests and one-off callers use; models build their graphs whole.

use crate::error::Result;
use crate::gpu::Gpu;
use crate::ops::Op;
use crate::tensor::Tensor;

use super::Graph;

/// Runs one op on the GPU (inputs are bound in place; outputs are fresh tensors).
pub fn run_op(gpu: &Gpu, op: impl Op + 'static, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
    let mut g = Graph::new();
    let ids: Vec<_> = inputs
        .iter()
        .enumerate()
        .map(|(i, t)| g.constant(&format!("in{i}"), (*t).clone()))
        .collect();
    let outs = g.op_multi(op.name(), op, &ids)?;
    for (i, o) in outs.iter().enumerate() {
        g.output(&format!("out{i}"), *o);
    }
    let exec = g.compile(gpu)?;
    exec.run(gpu)?;
    Ok(exec.outputs().into_iter().map(|(_, t)| t).collect())
}
