//! Data-movement benchmarks: the UNet's upsample, concat and permute at a 32x32 latent level of
//! a 6-frame clip.

use super::{BenchCase, Prepared};
use crate::error::Result;
use crate::gpu::Gpu;
use crate::graph::Graph;
use crate::ops::tensor::{Concat, Permute, Upsample2x};
use crate::ops::{Cost, KernelPlan, Op};
use crate::tensor::{HostTensor, TensorDesc};

const SHAPE: [usize; 4] = [6, 128, 32, 32];

pub fn cases() -> Vec<BenchCase> {
    let shape = SHAPE;
    vec![
        case("upsample2x", format!("{shape:?} f32"), || {
            (Box::new(Upsample2x), 1)
        }),
        case("concat", format!("2 x {shape:?} f32 along C"), || {
            (Box::new(Concat { axis: 1 }), 2)
        }),
        case("permute", format!("{shape:?} f32 NCHW -> NHWC"), || {
            (
                Box::new(Permute {
                    perm: vec![0, 2, 3, 1],
                }),
                1,
            )
        }),
    ]
}

/// A case of one op with `inputs` inputs of [`SHAPE`]; `build` makes the op and says how many.
fn case(kernel: &'static str, label: String, build: fn() -> (Box<dyn Op>, usize)) -> BenchCase {
    BenchCase {
        kernel,
        shape: label,
        prepare: Box::new(move |gpu| {
            let (op, inputs) = build();
            let mut g = Graph::new();
            let ids: Vec<_> = (0..inputs)
                .map(|i| g.input(&format!("x{i}"), TensorDesc::f32(SHAPE)))
                .collect();
            let descs: Vec<_> = ids.iter().map(|v| g.desc(*v).clone()).collect();
            let outs = op.infer(&descs)?;
            let cost = op.cost(&descs, &outs);
            let y = g.op(kernel, BoxedOp(op), &ids)?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            Ok(Prepared::new(exec, cost))
        }),
        baseline: None,
        baseline_name: None,
    }
}

/// Lets the bench table hold different ops behind one constructor type.
#[derive(Debug)]
struct BoxedOp(Box<dyn Op>);

impl Op for BoxedOp {
    fn name(&self) -> &'static str {
        self.0.name()
    }
    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        self.0.infer(inputs)
    }
    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        self.0.plan(gpu, inputs, outputs)
    }
    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        self.0.cpu(inputs)
    }
    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        self.0.cost(inputs, outputs)
    }
}
