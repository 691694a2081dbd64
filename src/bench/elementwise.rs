//! Elementwise benchmarks: a large SiLU (bandwidth) and a graph of many tiny dependent ops (the
//! per-dispatch overhead inside one recorded pass).

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::elementwise::{Binary, BinaryKind, Unary, UnaryKind};
use crate::ops::{Cost, Op};
use crate::tensor::{DType, TensorDesc};

pub fn cases() -> Vec<BenchCase> {
    vec![silu(1 << 22), overhead(1000)]
}

fn silu(n: usize) -> BenchCase {
    BenchCase {
        kernel: "silu",
        shape: format!("[{n}] f32"),
        prepare: Box::new(move |gpu| {
            let mut g = Graph::new();
            let x = g.input("x", TensorDesc::f32([n]));
            let y = g.op("silu", Unary(UnaryKind::Silu), &[x])?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            let d = TensorDesc::f32([n]);
            let cost =
                Unary(UnaryKind::Silu).cost(std::slice::from_ref(&d), std::slice::from_ref(&d));
            Ok(Prepared::new(exec, cost))
        }),
        baseline: None,
        baseline_name: None,
    }
}

fn overhead(ops: usize) -> BenchCase {
    BenchCase {
        kernel: "dispatch_overhead",
        shape: format!("{ops} dependent adds of [64] in one pass"),
        prepare: Box::new(move |gpu| {
            let mut g = Graph::new();
            let mut x = g.input("x", TensorDesc::new([64], DType::F32));
            let one = g.input("one", TensorDesc::new([64], DType::F32));
            for i in 0..ops {
                x = g.op(&format!("add{i}"), Binary(BinaryKind::Add), &[x, one])?;
            }
            g.output("y", x);
            let exec = g.compile(gpu)?;
            Ok(Prepared::new(exec, Cost::default()))
        }),
        baseline: None,
        baseline_name: None,
    }
}
