//! KL-VAE and TAESD against the PyTorch reference fixtures (tests/fixtures/README.md), the
//! channel-chunked path against the plain one, the sd-vae-ft-mse 512x512 plan against the
//! adapter limits, and weight/shape errors.

mod common;

const TAPS: Build = Build {
    taps: true,
    dry: false,
};

use std::path::Path;

use ardup_gpu::models::taesd::{Taesd, TaesdConfig};
use ardup_gpu::models::vae::{Build, Half, Vae, VaeConfig, VaeOptions};
use ardup_gpu::models::weights::Tensors;
use ardup_gpu::models::WeightFile;
use ardup_gpu::tensor::{DType, HostTensor};
use common::{gpu, Rng};

fn fixture_path(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// Every tensor of a fixture file, and its parsed config (null if none).
fn fixture(rel: &str) -> (Tensors, serde_json::Value) {
    let wf = WeightFile::open(fixture_path(rel)).unwrap_or_else(|e| panic!("{e}"));
    let t = wf
        .keys()
        .map(|k| (k.to_string(), wf.tensor(k).expect("tensor")))
        .collect();
    (t, wf.meta().config.clone().unwrap_or_default())
}

fn vae_weights() -> (VaeConfig, Tensors) {
    let (w, meta) = fixture("vae/weights.safetensors");
    (VaeConfig::from_json(&meta).expect("config"), w)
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
            .graph(gpu(), Half::Encoder, n, h, wd, TAPS)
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
            .graph(gpu(), Half::Decoder, n, h, wd, TAPS)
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
    let cfg = TaesdConfig::from_json(&meta).expect("config");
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

/// A small random VAE (odd latent channels, 2 levels, groups 4) with its per-tensor limit
/// lowered so the full-resolution activations split into 2 or 4 channel chunks: the chunked
/// graph must match the plain one (exact in exact arithmetic; f32 sums in another order).
#[test]
fn vae_channel_chunks_match_unchunked() {
    let cfg = VaeConfig {
        block_out_channels: vec![8, 8, 16],
        layers_per_block: 1,
        latent_channels: 3,
        norm_num_groups: 4,
        ..VaeConfig::sd_vae_ft_mse()
    };
    let mut rng = Rng::new(7);
    let (n, h, w) = (1, 4 * rng.range(3, 5), 4 * rng.range(3, 5));
    let image = HostTensor::random([n, 3, h, w], 11, 1.0);
    let plain = Vae::random(cfg.clone(), 3, VaeOptions::default()).expect("vae");
    // 8 channels at full resolution (32 hw bytes) are the largest activations: they split in
    // 2 chunks under 16 hw bytes, while the mid block's q|k|v (12 hw bytes) stays whole.
    let limit = (16 * h * w) as u64;
    let chunked = Vae::random(
        cfg.clone(),
        3,
        VaeOptions {
            max_binding_bytes: Some(limit),
            ..Default::default()
        },
    )
    .expect("vae");
    let enc = |v: &Vae| {
        let g = v
            .graph(gpu(), Half::Encoder, n, h, w, Build::default())
            .expect("graph");
        (g.node_count(), run_graph(g, ("image", &image)))
    };
    let (plain_nodes, a) = enc(&plain);
    let (chunked_nodes, b) = enc(&chunked);
    assert!(
        chunked_nodes > plain_nodes,
        "the lowered limit must split something"
    );
    // f32, a handful of layers, reordered sums: a few ulps of values of order 1.
    common::assert_close(
        &b["latent"],
        &a["latent"],
        1e-5,
        1e-4,
        "chunked encoder latent",
    );
    common::assert_close(
        &b["logvar"],
        &a["logvar"],
        1e-5,
        1e-4,
        "chunked encoder logvar",
    );
    let z = &a["latent"];
    let dec = |v: &Vae| {
        let g = v
            .graph(gpu(), Half::Decoder, n, h, w, Build::default())
            .expect("graph");
        (g.node_count(), run_graph(g, ("latent", z)))
    };
    let (plain_nodes, a) = dec(&plain);
    let (chunked_nodes, b) = dec(&chunked);
    assert!(
        chunked_nodes > plain_nodes,
        "the lowered limit must split something"
    );
    common::assert_close(
        &b["image"],
        &a["image"],
        1e-5,
        1e-4,
        "chunked decoder image",
    );
    // The same graph on the CPU oracle, to catch a chunking error both GPU runs share.
    let g = chunked
        .graph(gpu(), Half::Decoder, n, h, w, Build::default())
        .expect("graph");
    let cpu: std::collections::BTreeMap<_, _> = g
        .run_cpu(gpu(), &[("latent", z)])
        .expect("cpu")
        .into_iter()
        .collect();
    common::assert_close(
        &b["image"],
        &cpu["image"],
        1e-4,
        1e-3,
        "chunked decoder vs CPU",
    );
}

/// sd-vae-ft-mse at 512x512: both halves plan (every dispatch binds within the adapter's
/// limits) with weights left as inputs, so nothing is uploaded or run.
#[test]
fn vae_sd_ft_mse_512_plans_within_limits() {
    let cfg = VaeConfig::sd_vae_ft_mse();
    let vae = Vae::zeros(cfg, VaeOptions::default()).expect("vae");
    let limit = gpu().limits.max_storage_buffer_binding_size;
    for half in [Half::Encoder, Half::Decoder] {
        let g = vae
            .graph(
                gpu(),
                half,
                1,
                512,
                512,
                Build {
                    taps: false,
                    dry: true,
                },
            )
            .expect("graph");
        let exec = g.compile(gpu()).unwrap_or_else(|e| panic!("{half:?}: {e}"));
        let mem = exec.memory();
        eprintln!("{half:?} 512x512 f32: {mem:?}, limit {limit}");
        assert!(mem.peak_live_bytes > 0);
    }
}

/// The logvar clamp [-30, 20] bites: quant_conv's logvar biases pushed out of range.
#[test]
fn vae_logvar_clamp() {
    let (cfg, mut w) = vae_weights();
    let lat = cfg.latent_channels;
    let b = w.get_mut("quant_conv.bias").expect("bias");
    for (i, v) in b.data[lat..].iter_mut().enumerate() {
        *v += if i % 2 == 0 { 100.0 } else { -100.0 };
    }
    let vae = Vae::new(cfg, w, VaeOptions::default()).expect("vae");
    let (io, _) = fixture("vae_encoder/io.safetensors");
    let image = &io["input.image"];
    let g = vae
        .graph(gpu(), Half::Encoder, 2, 32, 32, Build::default())
        .expect("graph");
    let out = run_graph(g, ("image", image));
    let lv = &out["logvar"];
    let plane = lv.shape[2] * lv.shape[3];
    for (i, v) in lv.data.iter().enumerate() {
        let want = if ((i / plane) % lat).is_multiple_of(2) {
            20.0
        } else {
            -30.0
        };
        assert_eq!(*v, want, "logvar element {i}");
    }
}

#[test]
fn vae_loads_compvis_names_and_files() {
    let (cfg, w) = vae_weights();
    let (io, _) = fixture("vae_decoder/io.safetensors");
    let z = &io["input.latent"];
    // CompVis names for a few keys of every kind: up-level flip, nin_shortcut, 1x1 attention.
    let levels = cfg.block_out_channels.len();
    let mut compvis = Tensors::new();
    for (k, t) in &w {
        let mut t = t.clone();
        let name = if let Some(rest) = k.strip_prefix("decoder.up_blocks.") {
            let (i, tail) = rest.split_once('.').expect("index");
            let i: usize = i.parse().expect("index");
            let tail = tail
                .replace("resnets.", "block.")
                .replace("upsamplers.0", "upsample");
            format!("decoder.up.{}.{tail}", levels - 1 - i)
        } else if let Some(rest) = k.strip_prefix("decoder.mid_block.attentions.0.") {
            let rest = rest
                .replace("group_norm", "norm")
                .replace("to_out.0", "proj_out")
                .replace("to_", "");
            if t.shape.len() == 2 {
                t.shape.extend([1, 1]);
            }
            format!("first_stage_model.decoder.mid.attn_1.{rest}")
        } else {
            k.clone()
        };
        compvis.insert(name, t);
    }
    compvis.insert("loss.logvar".into(), HostTensor::zeros([1]));
    let plain = Vae::new(cfg.clone(), w, VaeOptions::default()).expect("diffusers names");
    let renamed = Vae::new(cfg, compvis, VaeOptions::default()).expect("CompVis names");
    let a = plain.decode(gpu(), z).expect("decode");
    let b = renamed.decode(gpu(), z).expect("decode");
    assert_eq!(a.data, b.data, "same weights under CompVis names");
    // The exporter's file through `Vae::open` gives the fixture output.
    let opened = Vae::open(
        fixture_path("vae/weights.safetensors"),
        VaeOptions::default(),
    )
    .expect("open");
    let c = opened.decode(gpu(), z).expect("decode");
    common::assert_close(&c, &io["output.image"], 1e-4, 1e-3, "Vae::open decode");
}

#[test]
fn vae_bad_weights_and_shapes_are_errors() {
    let (cfg, mut w) = vae_weights();
    w.remove("decoder.conv_in.bias");
    w.insert("decoder.extra".into(), HostTensor::zeros([2]));
    let t = w.get_mut("encoder.conv_out.weight").expect("key");
    t.shape = vec![4, 64, 3, 3];
    let e = Vae::new(cfg.clone(), w, VaeOptions::default())
        .expect_err("bad weights")
        .to_string();
    for want in [
        "missing `decoder.conv_in.bias`",
        "unexpected `decoder.extra`",
        "shape mismatch `encoder.conv_out.weight`: expected [8, 32, 3, 3], found [4, 64, 3, 3]",
    ] {
        assert!(e.contains(want), "{want:?} not in {e}");
    }
    let (_, w) = vae_weights();
    let vae = Vae::new(cfg.clone(), w, VaeOptions::default()).expect("vae");
    let e = vae
        .decode(gpu(), &HostTensor::zeros([1, 3, 8, 8]))
        .expect_err("3 channels");
    assert!(e.to_string().contains("latent"), "{e}");
    let e = vae
        .encode(gpu(), &HostTensor::zeros([3, 32, 32]))
        .expect_err("rank 3");
    assert!(e.to_string().contains("[N, C, H, W]"), "{e}");
    let bad = serde_json::json!({"block_out_channels": [16, 12], "norm_num_groups": 8});
    assert!(
        VaeConfig::from_json(&bad).is_err(),
        "12 channels in 8 groups"
    );
    assert!(
        VaeConfig::from_json(&serde_json::json!({})).is_err(),
        "no levels"
    );
    let (tw, meta) = fixture("taesd_decoder/weights.safetensors");
    let mut tw = tw;
    tw.remove("decoder.layers.6.weight");
    let tcfg = TaesdConfig::from_json(&meta).expect("config");
    let e = Taesd::new(tcfg, tw, DType::F32)
        .expect_err("missing")
        .to_string();
    assert!(e.contains("missing `decoder.layers.6.weight`"), "{e}");
}

/// The wide-attention path (logits by GEMM into the attention bias, v in channel slices, one
/// image at a time) that sd-vae-ft-mse's 512-channel mid block takes, forced on the fixture's
/// 32 channels with 8-channel slices and a batch of 2.
#[test]
fn vae_wide_attention_matches_fixture() {
    let (cfg, w) = vae_weights();
    let opts = VaeOptions {
        max_head_dim: Some(8),
        ..Default::default()
    };
    let vae = Vae::new(cfg, w, opts).expect("vae");
    let (io, _) = fixture("vae_encoder/io.safetensors");
    let g = vae
        .graph(gpu(), Half::Encoder, 2, 32, 32, TAPS)
        .expect("graph");
    let out = run_graph(g, ("image", &io["input.image"]));
    let key = "inner.encoder.mid_block.attentions.0";
    Mode::F32.check(&out[key], &io[key], key);
    Mode::F32.check(
        &out["latent"],
        &io["output.latent"],
        "wide-attention latent",
    );
}
