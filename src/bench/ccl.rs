//! Connected-components benchmark: colour components of a 3x256x256 image.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::ccl::Ccl;
use crate::ops::Op;
use crate::tensor::TensorDesc;

pub fn cases() -> Vec<BenchCase> {
    vec![BenchCase {
        kernel: "ccl",
        shape: "1x3x256x256 colour, f32".into(),
        prepare: Box::new(|gpu| {
            let op = Ccl {
                thresh: 0.03,
                skip_zero: false,
            };
            let mut g = Graph::new();
            let x = g.input("x", TensorDesc::f32([1, 3, 256, 256]));
            let y = g.op("ccl", op, &[x])?;
            g.output("labels", y);
            let exec = g.compile(gpu)?;
            let d = TensorDesc::f32([1, 3, 256, 256]);
            let o = op.infer(std::slice::from_ref(&d))?;
            Ok(Prepared::new(exec, op.cost(&[d], &o)))
        }),
        baseline: None,
        baseline_name: None,
    }]
}
