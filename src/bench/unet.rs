//! Whole-UNet benchmark cases with random weights: the ARDuP default planner config (phi,
//! 6 frames of 16x16 latents) and AVDC's Bridge UNet (models.md 2.2: 160 channels, mult
//! (1, 2, 4), 3 res blocks, attention at ds 4, 6 frames of 48x64 pixels), one evaluation each.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::models::unet::{UNet, UNetConfig, UNetInputs};
use crate::ops::Cost;
use crate::tensor::{DType, TensorDesc};

fn bridge() -> UNetConfig {
    UNetConfig {
        in_channels: 6,
        out_channels: 3,
        model_channels: 160,
        channel_mult: vec![1, 2, 4],
        num_res_blocks: 3,
        attention_ds: vec![4, 8],
        num_head_channels: 32,
        frames: 6,
        norm_groups: 32,
        text_emb_dim: 512,
        ..UNetConfig::default()
    }
}

/// Flops and bytes of every node, from the ops' own cost models.
fn graph_cost(g: &Graph) -> Cost {
    let mut total = Cost::default();
    for n in &g.nodes {
        let ins: Vec<TensorDesc> = n.inputs.iter().map(|v| g.desc(*v).clone()).collect();
        let outs: Vec<TensorDesc> = n.outputs.iter().map(|v| g.desc(*v).clone()).collect();
        let c = n.op.cost(&ins, &outs);
        total.flops += c.flops;
        total.bytes += c.bytes;
    }
    total
}

fn case(kernel: &'static str, cfg: UNetConfig, h: usize, w: usize) -> BenchCase {
    let shape = format!(
        "B=1 F={} {}x{}x{} mc={} f32",
        cfg.frames, cfg.in_channels, h, w, cfg.model_channels
    );
    BenchCase {
        kernel,
        shape,
        prepare: Box::new(move |gpu| {
            let unet = UNet::random(gpu, cfg.clone(), DType::F32, 7)?;
            let mut g = Graph::new();
            let x = g.input("x", TensorDesc::f32([1, cfg.frames, cfg.in_channels, h, w]));
            let t = g.input("t", TensorDesc::f32([1]));
            let e = g.input("text_emb", TensorDesc::f32([1, cfg.text_emb_dim]));
            let inputs = UNetInputs {
                x,
                x_cond: None,
                t,
                t_scale: 1.0,
                text_emb: (cfg.text_emb_dim > 0).then_some(e),
                text: None,
            };
            let y = unet.forward(gpu, &mut g, inputs, None)?;
            g.output("y", y);
            let cost = graph_cost(&g);
            let exec = g.compile(gpu)?;
            let m = exec.memory();
            eprintln!(
                "{kernel}: {} dispatches, peak device memory {:.1} MiB (weights {:.1} MiB, activations planned {:.1} MiB of {:.1} unplanned)",
                exec.dispatch_count(),
                m.peak_bytes() as f64 / 1048576.0,
                m.constant_bytes as f64 / 1048576.0,
                m.planned_bytes as f64 / 1048576.0,
                m.unplanned_bytes as f64 / 1048576.0
            );
            Ok(Prepared::new(exec, cost))
        }),
        baseline: None,
        baseline_name: None,
    }
}

pub fn cases() -> Vec<BenchCase> {
    let phi = UNetConfig {
        text_emb_dim: 384,
        ..UNetConfig::default()
    };
    // The active-region generator psi: one frame, base 64, [noisy o, x0] latents in.
    let psi = UNetConfig {
        in_channels: 8,
        model_channels: 64,
        frames: 1,
        temporal_conv: false,
        text_emb_dim: 384,
        cond: vec!["x_t".into(), "x0".into()],
        ..UNetConfig::default()
    };
    vec![
        case("unet_psi", psi, 16, 16),
        case("unet_phi", phi, 16, 16),
        case("unet_bridge", bridge(), 48, 64),
    ]
}
