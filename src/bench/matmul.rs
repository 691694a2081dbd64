//! Matmul benchmarks: square products in f32 and f16 and a Linear-shaped product with bias, each
//! against a CPU sgemm of the same product in the same run.

use super::baseline::sgemm;
use super::{median, BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::matmul::Matmul;
use crate::ops::Op;
use crate::tensor::{DType, HostTensor, TensorDesc};

pub fn cases() -> Vec<BenchCase> {
    let mut cases: Vec<_> = [512, 1024, 2048]
        .into_iter()
        .map(|s| case(Matmul::default(), s, s, s, DType::F32))
        .collect();
    cases.push(case(Matmul::default(), 1024, 1024, 1024, DType::F16));
    cases.push(case(Matmul::linear(), 4096, 1280, 320, DType::F32));
    cases
}

fn case(op: Matmul, m: usize, n: usize, k: usize, dtype: DType) -> BenchCase {
    let shape = if op.trans_b {
        format!("[{m},{k}]x[{n},{k}]^T+bias {}", dtype.name())
    } else {
        format!("{m}x{k} @ {k}x{n} {}", dtype.name())
    };
    BenchCase {
        kernel: "matmul",
        shape,
        prepare: Box::new(move |gpu| {
            let mut descs = vec![
                TensorDesc::new([m, k], dtype),
                TensorDesc::new(if op.trans_b { [n, k] } else { [k, n] }, dtype),
            ];
            if op.bias {
                descs.push(TensorDesc::new([n], dtype));
            }
            let mut g = Graph::new();
            let ids: Vec<_> = ["a", "b", "bias"]
                .iter()
                .zip(&descs)
                .map(|(name, d)| g.input(name, d.clone()))
                .collect();
            let y = g.op("matmul", op, &ids)?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            let out = op.infer(&descs)?;
            Ok(Prepared::new(exec, op.cost(&descs, &out)))
        }),
        baseline: Some(Box::new(move || cpu_gflops(m, n, k, op.trans_b))),
        baseline_name: Some(BASELINE),
    }
}

/// CPU baseline for the same product in f32, in GFLOP/s (median of a few repetitions).
fn cpu_gflops(m: usize, n: usize, k: usize, trans_b: bool) -> f64 {
    let a = HostTensor::random([m, k], 1, 1.0).data;
    let b = HostTensor::random([k, n], 2, 1.0).data;
    let mut c = vec![0.0f32; m * n];
    let mut times: Vec<f64> = (0..5)
        .map(|_| {
            let t = std::time::Instant::now();
            sgemm(m, n, k, &a, &b, trans_b, &mut c);
            t.elapsed().as_secs_f64()
        })
        .collect();
    std::hint::black_box(&c);
    2.0 * (m * n * k) as f64 / median(&mut times) / 1e9
}

#[cfg(feature = "blas")]
const BASELINE: &str = "openblas";
#[cfg(not(feature = "blas"))]
const BASELINE: &str = "matrixmultiply";
