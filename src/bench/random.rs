//! Noise-generation benchmarks: an SD-sized latent batch and 16M values in f32 and f16.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::random::RandomNormal;
use crate::ops::Op;
use crate::tensor::DType;

pub fn cases() -> Vec<BenchCase> {
    vec![
        case(vec![6, 4, 32, 32], DType::F32),
        case(vec![1 << 24], DType::F32),
        case(vec![1 << 24], DType::F16),
    ]
}

fn case(shape: Vec<usize>, dtype: DType) -> BenchCase {
    BenchCase {
        kernel: "random_normal",
        shape: format!("{shape:?} {}", dtype.name()),
        prepare: Box::new(move |gpu| {
            let op = RandomNormal::new(shape.clone(), dtype, 42, 7);
            let out = op.infer(&[])?;
            let cost = op.cost(&[], &out);
            let mut g = Graph::new();
            let y = g.op("noise", op, &[])?;
            g.output("noise", y);
            let exec = g.compile(gpu)?;
            Ok(Prepared::new(exec, cost))
        }),
        baseline: None,
        baseline_name: None,
    }
}
