//! KL-VAE and TAESD against the PyTorch reference fixtures (tests/fixtures/README.md), the
//! channel-chunked path against the plain one, the sd-vae-ft-mse 512x512 plan against the
//! adapter limits, and weight/shape errors.

mod common;

use std::path::Path;

use ardup_gpu::models::net::{read_safetensors, Tensors};
use ardup_gpu::models::taesd::{Taesd, TaesdConfig};
use ardup_gpu::models::vae::{Half, Vae, VaeConfig, VaeOptions};
use ardup_gpu::tensor::{DType, HostTensor};
use common::gpu;

fn fixture(rel: &str) -> (Tensors, std::collections::BTreeMap<String, String>) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel);
    read_safetensors(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn config_json(meta: &std::collections::BTreeMap<String, String>) -> serde_json::Value {
    serde_json::from_str(&meta["config"]).expect("config JSON")
}

fn vae_weights() -> (VaeConfig, Tensors) {
    let (w, meta) = fixture("vae/weights.safetensors");
    (
        VaeConfig::from_json(&config_json(&meta)).expect("config"),
        w,
    )
}

/// Weights as if stored in f16 and widened at load (the "f16 weights" column of the report).
fn f16_rounded(w: &Tensors) -> Tensors {
    w.iter()
        .map(|(k, t)| (k.clone(), t.rounded(DType::F16)))
        .collect()
}

/// (max |a - b|, max |a - b| / max(|b|, 1e-3)), the fixtures README's error measures.
fn errors(got: &HostTensor, want: &HostTensor) -> (f32, f32) {
    assert_eq!(got.shape, want.shape);
    got.data
        .iter()
        .zip(&want.data)
        .fold((0.0f32, 0.0f32), |(a, r), (g, w)| {
            let d = (g - w).abs();
            let d = if d.is_nan() { f32::INFINITY } else { d };
            (a.max(d), r.max(d / w.abs().max(1e-3)))
        })
}

fn max_abs(t: &HostTensor) -> f32 {
    t.data.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Runs `graph` with one input and returns the named outputs.
fn run_graph(
    graph: ardup_gpu::graph::Graph,
    input: (&str, &HostTensor),
) -> std::collections::BTreeMap<String, HostTensor> {
    let g = gpu();
    let exec = graph.compile(g).expect("compile");
    exec.set_input(g, input.0, input.1).expect("input");
    exec.run(g).expect("run");
    exec.download_outputs(g)
        .expect("download")
        .into_iter()
        .collect()
}

/// Tolerances per storage mode, stated with the checks below.
#[derive(Debug, Clone, Copy)]
enum Mode {
    F32,
    F16Weights,
    F16Storage,
}

impl Mode {
    fn all() -> Vec<Mode> {
        let mut m = vec![Mode::F32, Mode::F16Weights];
        if common::dtypes().contains(&DType::F16) {
            m.push(Mode::F16Storage);
        }
        m
    }

    fn dtype(self) -> DType {
        match self {
            Mode::F16Storage => DType::F16,
            _ => DType::F32,
        }
    }

    fn weights(self, w: &Tensors) -> Tensors {
        match self {
            Mode::F32 => w.clone(),
            _ => f16_rounded(w),
        }
    }

    /// Checks `got` against the f32-weight reference `want`; inner tensors (`output` false)
    /// skip the relative bound, which the README states for module outputs only (inner layers
    /// have elements near 0 where 1e-3 relative is below f32 summation noise).
    fn check(self, got: &HostTensor, want: &HostTensor, ctx: &str) {
        let output = !ctx.starts_with("inner.");
        let (abs, rel) = errors(got, want);
        let scale = max_abs(want);
        eprintln!("{ctx} {self:?}: max abs {abs:.3e}, max rel {rel:.3e} (|ref| max {scale:.3})");
        match self {
            // The README's conv-net tolerance: f32 arithmetic in another summation order.
            Mode::F32 => assert!(
                abs <= 1e-4 && (rel <= 1e-3 || !output),
                "{ctx}: abs {abs} rel {rel}"
            ),
            // Weights rounded to f16 (relative error 2^-11 each) against the f32-weight
            // reference: the perturbation, not the kernels, dominates; a few 1e-3 of the
            // output scale through ~20 layers.
            Mode::F16Weights => assert!(abs <= 1e-2 * scale.max(1.0), "{ctx}: abs {abs}"),
            // f16 activations too (the README suggests ~1e-2 relative): every layer's output
            // is rounded to 11 bits, so the bound is on the output scale.
            Mode::F16Storage => assert!(abs <= 3e-2 * scale.max(1.0), "{ctx}: abs {abs}"),
        }
    }
}

#[test]
fn parity_vae_encoder() {
    let (cfg, w) = vae_weights();
    let (io, _) = fixture("vae_encoder/io.safetensors");
    let image = &io["input.image"];
    let [n, _, h, wd] = [
        image.shape[0],
        image.shape[1],
        image.shape[2],
        image.shape[3],
    ];
    for mode in Mode::all() {
        let opts = VaeOptions {
            dtype: mode.dtype(),
            ..Default::default()
        };
        let vae = Vae::new(cfg.clone(), mode.weights(&w), opts).expect("load");
        let graph = vae
            .graph(gpu(), Half::Encoder, n, h, wd, true, false)
            .expect("graph");
        let out = run_graph(graph, ("image", image));
        for name in ["latent", "mean", "logvar"] {
            mode.check(
                &out[name],
                &io[&format!("output.{name}")],
                &format!("encoder {name}"),
            );
        }
        for name in [
            "encoder.conv_in",
            "encoder.down_blocks.0",
            "encoder.mid_block.attentions.0",
            "encoder.mid_block",
            "quant_conv",
        ] {
            let key = format!("inner.{name}");
            mode.check(&out[&key], &io[&key], &key);
        }
    }
}

#[test]
fn parity_vae_decoder() {
    let (cfg, w) = vae_weights();
    let (io, _) = fixture("vae_decoder/io.safetensors");
    let z = &io["input.latent"];
    let f = cfg.factor();
    for mode in Mode::all() {
        let opts = VaeOptions {
            dtype: mode.dtype(),
            ..Default::default()
        };
        let vae = Vae::new(cfg.clone(), mode.weights(&w), opts).expect("load");
        let (n, h, wd) = (z.shape[0], z.shape[2] * f, z.shape[3] * f);
        let graph = vae
            .graph(gpu(), Half::Decoder, n, h, wd, true, false)
            .expect("graph");
        let out = run_graph(graph, ("latent", z));
        mode.check(&out["image"], &io["output.image"], "decoder image");
        for name in [
            "post_quant_conv",
            "decoder.conv_in",
            "decoder.mid_block",
            "decoder.up_blocks.0",
            "decoder.up_blocks.1",
        ] {
            let key = format!("inner.{name}");
            mode.check(&out[&key], &io[&key], &key);
        }
    }
}

#[test]
fn parity_taesd_decoder() {
    let (w, meta) = fixture("taesd_decoder/weights.safetensors");
    let cfg = TaesdConfig::from_json(&config_json(&meta)).expect("config");
    let (io, _) = fixture("taesd_decoder/io.safetensors");
    let z = &io["input.latent"];
    for mode in Mode::all() {
        let taesd = Taesd::new(cfg.clone(), mode.weights(&w), mode.dtype()).expect("load");
        let graph = taesd
            .graph(gpu(), z.shape[0], z.shape[2], z.shape[3], true)
            .expect("graph");
        let out = run_graph(graph, ("latent", z));
        mode.check(&out["image"], &io["output.image"], "taesd image");
        for l in [0, 2, 3] {
            let key = format!("inner.decoder.layers.{l}");
            mode.check(&out[&key], &io[&key], &key);
        }
    }
}
