//! Norm benchmarks: the SD UNet/VAE group norm, the AVDC clip group norm with SiLU, and MiniLM's
//! layer norm.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::norm::{GroupNorm, GroupNormMode, LayerNorm};
use crate::ops::Op;
use crate::tensor::TensorDesc;

pub fn cases() -> Vec<BenchCase> {
    let gn_image = GroupNorm::new(32, 1e-6);
    let gn_clip = GroupNorm::new(32, 1e-5)
        .with_silu(true)
        .with_mode(GroupNormMode::Clip { frames: 6 });
    vec![
        case("group_norm", gn_image, vec![6, 128, 64, 64], 128, true),
        case(
            "group_norm_clip_silu",
            gn_clip,
            vec![1, 6, 128, 32, 32],
            128,
            true,
        ),
        case(
            "layer_norm",
            LayerNorm::new(1e-12),
            vec![4096, 384],
            384,
            true,
        ),
    ]
}

fn case(
    kernel: &'static str,
    op: impl Op + Clone + 'static,
    shape: Vec<usize>,
    channels: usize,
    affine: bool,
) -> BenchCase {
    BenchCase {
        kernel,
        shape: format!("{shape:?} f32"),
        prepare: Box::new(move |gpu| {
            let mut g = Graph::new();
            let mut descs = vec![TensorDesc::f32(shape.clone())];
            let mut ids = vec![g.input("x", descs[0].clone())];
            if affine {
                for name in ["gamma", "beta"] {
                    descs.push(TensorDesc::f32([channels]));
                    ids.push(g.input(name, TensorDesc::f32([channels])));
                }
            }
            let y = g.op(kernel, op.clone(), &ids)?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            let out = op.infer(&descs)?;
            Ok(Prepared::new(exec, op.cost(&descs, &out)))
        }),
        baseline: None,
        baseline_name: None,
    }
}
