//! Attention benchmarks: transformer self-attention at 256 and 4096 tokens (4 heads x 64),
//! ADM-style temporal attention over a [1, 6, 256, 32, 32] clip (4 heads x 64), and the phi
//! UNet's spatial attention (6 frames, 2 heads x 32, 8x8 and 4x4 tokens) on both fused qkv
//! layouts.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::attention::{Attention, QkvOrder};
use crate::ops::Op;
use crate::tensor::TensorDesc;

pub fn cases() -> Vec<BenchCase> {
    let tokens = |t: usize| {
        case(
            format!("self [1, {t}, 4x64] f32"),
            Attention::tokens(4),
            vec![vec![1, t, 256]; 3],
        )
    };
    let adm = |t: usize, token_major: bool| {
        let (name, op, shape) = if token_major {
            (
                "tokens",
                Attention::adm_tokens(2, QkvOrder::Legacy),
                vec![6, t, 192],
            )
        } else {
            (
                "channels",
                Attention::adm(2, QkvOrder::Legacy),
                vec![6, 192, t],
            )
        };
        case(
            format!("adm qkv {name} {shape:?} 2 heads f32"),
            op,
            vec![shape],
        )
    };
    vec![
        tokens(256),
        tokens(4096),
        case(
            "temporal [1, 6, 256, 32, 32] 4 heads f32".into(),
            Attention::temporal(4),
            vec![vec![1, 6, 256, 32, 32]; 3],
        ),
        adm(64, false),
        adm(64, true),
        adm(16, false),
        adm(16, true),
    ]
}

fn case(name: String, op: Attention, shapes: Vec<Vec<usize>>) -> BenchCase {
    BenchCase {
        kernel: "attention",
        shape: name,
        prepare: Box::new(move |gpu| {
            let mut g = Graph::new();
            let descs: Vec<TensorDesc> =
                shapes.iter().map(|s| TensorDesc::f32(s.clone())).collect();
            let ids: Vec<_> = descs
                .iter()
                .enumerate()
                .map(|(i, d)| g.input(&format!("x{i}"), d.clone()))
                .collect();
            let y = g.op("attention", op, &ids)?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            let outs = op.infer(&descs)?;
            Ok(Prepared::new(exec, op.cost(&descs, &outs)))
        }),
        baseline: None,
        baseline_name: None,
    }
}
