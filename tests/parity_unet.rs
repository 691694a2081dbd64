//! UNet parity against the PyTorch reference (`tests/fixtures/unet_ar`, `unet_video`): output
//! and inner activations, f32 and f16 storage.

mod common;
mod fixture;

use ardup_gpu::graph::Graph;
use ardup_gpu::models::unet::{UNet, UNetConfig, UNetInputs};
use ardup_gpu::models::WeightFile;
use ardup_gpu::tensor::{DType, HostTensor, TensorDesc};
use fixture::{errors, Fixture};

/// Runs the fixture's UNet on its inputs in storage `dtype`; returns (name, got, want) for the
/// output and every inner activation the fixture holds.
/// `f16_weights` rounds every weight to f16 first (the f16 weight file) while storage stays
/// `dtype`.
fn run_unet(dir: &str, dtype: DType, f16_weights: bool) -> Vec<(String, HostTensor, HostTensor)> {
    let gpu = common::gpu();
    let w = Fixture::open(&format!("{dir}/weights.safetensors"));
    let io = Fixture::open(&format!("{dir}/io.safetensors"));
    let cfg = UNetConfig::from_json(&w.config()).expect("config");
    let get = |k: &str| {
        w.tensors
            .get(k)
            .map(|t| {
                if f16_weights {
                    t.rounded(DType::F16)
                } else {
                    t.clone()
                }
            })
            .ok_or_else(|| ardup_gpu::Error::Invalid(format!("missing `{k}`")))
    };
    let unet = if f16_weights {
        UNet::from_tensors(gpu, cfg.clone(), dtype, &get).expect("load")
    } else {
        let file = WeightFile::open(fixture::path(&format!("{dir}/weights.safetensors"))).unwrap();
        UNet::load(gpu, &file, dtype).expect("load")
    };
    fixture::run_unet_on_inputs(gpu, &unet, &io, dtype)
}

/// f32: the README's conv-net tolerance, 1e-4 abs / 1e-3 rel on the output (summation order
/// differs from torch's; the values are O(1)). Inner layers get the same abs bound.
/// f16 storage: weights and activations rounded to 11 bits (rel 4.9e-4 each) through ~25
/// layers; 1% of the tensor's largest magnitude bounds the accumulated rounding (measured
/// about 0.2%). f16 weights with f32 arithmetic: only the weights' rounding, same 1% bound.
fn check(dir: &str) {
    let mut runs: Vec<(DType, bool)> = common::dtypes().into_iter().map(|d| (d, false)).collect();
    runs.push((DType::F32, true));
    for (dtype, f16w) in runs {
        let results = run_unet(dir, dtype, f16w);
        assert!(
            results.len() >= 8,
            "{dir}: only {} tensors compared",
            results.len()
        );
        for (name, got, want) in &results {
            let (abs, rel) = errors(got, want);
            let peak = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let what = if f16w { "f16 weights" } else { dtype.name() };
            eprintln!("{dir} {what} {name}: max abs {abs:.3e}, max rel {rel:.3e} (peak {peak:.3})");
            match dtype {
                DType::F32 if !f16w => {
                    assert!(abs <= 1e-4, "{dir} f32 {name}: max abs {abs}");
                    if name.starts_with("output") {
                        assert!(rel <= 1e-3, "{dir} f32 {name}: max rel {rel}");
                    }
                }
                _ => assert!(
                    abs <= 0.01 * peak,
                    "{dir} {what} {name}: max abs {abs} vs peak {peak}"
                ),
            }
        }
    }
}

#[test]
fn parity_unet_ar() {
    check("unet_ar");
}

#[test]
fn parity_unet_video() {
    check("unet_video");
}

/// Shapes and configs the network cannot take are errors naming what was expected.
#[test]
fn unet_bad_inputs_are_errors() {
    let gpu = common::gpu();
    let w = Fixture::open("unet_ar/weights.safetensors");
    let cfg = UNetConfig::from_json(&w.config()).expect("config");
    let get = |k: &str| {
        w.tensors
            .get(k)
            .cloned()
            .ok_or_else(|| ardup_gpu::Error::Invalid(format!("missing `{k}`")))
    };
    let unet = UNet::from_tensors(gpu, cfg.clone(), DType::F32, &get).expect("load");
    let build = |x: &[usize], t: usize| {
        let mut g = Graph::new();
        let xv = g.input("x", TensorDesc::f32(x.to_vec()));
        let tv = g.input("t", TensorDesc::f32([t]));
        let inputs = UNetInputs {
            x: xv,
            x_cond: None,
            t: tv,
            t_scale: 1.0,
            text_emb: None,
            text: None,
        };
        unet.forward(gpu, &mut g, inputs, None).map(|_| ())
    };
    build(&[1, 1, 8, 8, 8], 1).expect("the fixture's own shape builds");
    for (x, t, want) in [
        (vec![1, 1, 7, 8, 8], 1, "8 channels"),
        (vec![1, 2, 8, 8, 8], 1, "[B, 1,"),
        (vec![1, 1, 8, 7, 8], 1, "multiples of 2"),
        (vec![1, 1, 8, 8, 8], 2, "t: expected [1]"),
    ] {
        let e = build(&x, t).expect_err("bad shape must fail").to_string();
        assert!(e.contains(want), "{x:?}: {e}");
    }
    // Two broken keys: both must be named in one error.
    let broken = |k: &str| match k {
        "middle_block.1.qkv.weight" => Err(ardup_gpu::Error::Invalid(format!("missing `{k}`"))),
        "out.2.bias" => Ok(HostTensor::zeros([3])),
        _ => get(k),
    };
    let e = UNet::from_tensors(gpu, cfg.clone(), DType::F32, &broken).expect_err("broken keys");
    let msg = e.to_string();
    assert!(
        msg.contains("middle_block.1.qkv.weight") && msg.contains("out.2.bias"),
        "{msg}"
    );
    assert!(msg.contains("2 problems"), "{msg}");
    // A file of another architecture is refused by name.
    let vae = WeightFile::open(fixture::path("vae/weights.safetensors")).unwrap();
    let e = UNet::load(gpu, &vae, DType::F32).expect_err("vae is not a unet");
    assert!(e.to_string().contains("adm_unet"), "{e}");
    let mut bad = cfg.clone();
    bad.norm_groups = 5;
    let e = UNet::from_tensors(gpu, bad, DType::F32, &get).expect_err("bad groups");
    assert!(e.to_string().contains("norm_groups"), "{e}");
    let e = UNetConfig::from_json(&serde_json::json!({"attention_order": "sideways"}))
        .expect_err("order");
    assert!(e.to_string().contains("attention_order"), "{e}");
}
