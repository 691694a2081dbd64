//! Sampler benchmarks: a DDIM step with fused CFG and noise on an SD-sized latent batch, with
//! the noise as an input and generated in the same graph.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::random::RandomNormal;
use crate::ops::sampler::{DdimStep, Objective};
use crate::ops::Op;
use crate::tensor::{DType, TensorDesc};

const SHAPE: [usize; 4] = [6, 4, 32, 32];

pub fn cases() -> Vec<BenchCase> {
    vec![case(false), case(true)]
}

fn case(with_rng: bool) -> BenchCase {
    let op = DdimStep {
        alpha_bar_t: 0.5,
        alpha_bar_prev: 0.6,
        eta_sigma: 0.3,
        objective: Objective::Eps,
        clip_x0: None,
        guidance: Some(7.5),
        write_x0: false,
    };
    let shape = SHAPE.to_vec();
    BenchCase {
        kernel: if with_rng { "ddim_cfg_rng" } else { "ddim_cfg" },
        shape: format!("{shape:?} f32"),
        prepare: Box::new(move |gpu| {
            let d = TensorDesc::f32(shape.clone());
            let mut g = Graph::new();
            let x = g.input("x", d.clone());
            let c = g.input("cond", d.clone());
            let u = g.input("uncond", d.clone());
            let z = if with_rng {
                let rng = RandomNormal::new(shape.clone(), DType::F32, 1, 0);
                g.op("noise", rng, &[])?
            } else {
                g.input("noise", d.clone())
            };
            let y = g.op("ddim", op, &[x, c, u, z])?;
            g.output("x_prev", y);
            let exec = g.compile(gpu)?;
            let ins = vec![d.clone(); 4];
            let cost = op.cost(&ins, std::slice::from_ref(&d));
            Ok(Prepared::new(exec, cost))
        }),
        baseline: None,
        baseline_name: None,
    }
}
