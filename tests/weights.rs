mod common;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ardup_gpu::models::weights::{
    vae_canonical, vae_key_map, Mapped, TextEmbeddings, WeightFile, WeightSpec, TEXT_HIDDEN,
    TEXT_MASK, TEXT_POOLED,
};
use ardup_gpu::tensor::{DType, HostTensor};
use safetensors::tensor::{Dtype, TensorView};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn scratch(name: &str) -> common::Scratch {
    common::Scratch::file(&format!("weights-{name}"))
}

/// (name, dtype, shape, little-endian bytes) -> safetensors bytes.
fn serialize(tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)], meta: &[(&str, &str)]) -> Vec<u8> {
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(k, d, s, b)| {
            (
                k.to_string(),
                TensorView::new(*d, s.clone(), b).expect("view"),
            )
        })
        .collect();
    let meta: HashMap<String, String> = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    safetensors::serialize(views, Some(meta)).expect("serialize")
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn err_text<T: std::fmt::Debug>(r: ardup_gpu::Result<T>) -> String {
    r.expect_err("expected an error").to_string()
}

#[test]
fn every_fixture_weight_file_parses() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(fixtures())
        .expect("fixtures dir")
        .flat_map(|d| {
            std::fs::read_dir(d.expect("entry").path())
                .into_iter()
                .flatten()
        })
        .map(|e| e.expect("entry").path())
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.starts_with("weights") && name.ends_with(".safetensors")
        })
        .collect();
    files.sort();
    // vae, taesd, idm (f32 + f16), t5, two UNets: a glob that silently matches nothing must fail.
    assert!(files.len() >= 7, "found only {files:?}");
    for path in &files {
        let w = WeightFile::open(path).unwrap_or_else(|e| panic!("{e}"));
        let m = w.meta();
        assert_eq!(m.format.as_deref(), Some("1"), "{path:?}");
        for (field, v) in [
            ("arch", &m.arch),
            ("component", &m.component),
            ("layout", &m.layout),
        ] {
            assert!(v.is_some(), "{path:?}: no {field}");
        }
        assert!(
            matches!(m.dtype.as_deref(), Some("f32" | "f16")),
            "{path:?}"
        );
        assert!(w.config().expect("config").value().is_object());
        assert!(!w.is_empty());
        for key in w.keys() {
            let t = w.tensor(key).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(t.shape, w.shape(key).expect("shape"));
            assert!(t.data.iter().all(|v| v.is_finite()), "{path:?} {key}");
        }
    }
}

#[test]
fn config_helpers_read_typed_values_and_name_missing_keys() {
    let vae = WeightFile::open(fixtures().join("vae/weights.safetensors")).expect("vae");
    assert_eq!(
        vae.require_arch(&["autoencoder_kl"]).expect("arch"),
        "autoencoder_kl"
    );
    // The wrong component is named as such.
    let e = err_text(vae.require_arch(&["latent_idm"]));
    assert!(
        e.contains("holds `autoencoder_kl` weights, where `latent_idm` weights are expected"),
        "{e}"
    );
    let cfg = vae.config().expect("config");
    assert_eq!(
        cfg.usize_list("block_out_channels").expect("list"),
        [16, 16, 32]
    );
    assert_eq!(cfg.usize("latent_channels").expect("int"), 4);
    assert!((cfg.f32("scaling_factor").expect("f32") - 0.18215).abs() < 1e-7);
    assert!(cfg.bool("mid_block_add_attention").expect("bool"));
    assert_eq!(cfg.usize_or("not_there", 7).expect("default"), 7);
    let e = err_text(cfg.usize("no_such_key"));
    assert!(
        e.contains("vae/weights.safetensors") && e.contains("no_such_key"),
        "{e}"
    );
    let e = err_text(cfg.usize("image_range"));
    assert!(e.contains("image_range") && e.contains("integer"), "{e}");
    let e = err_text(vae.require_arch(&["bert"]));
    assert!(e.contains("autoencoder_kl") && e.contains("bert"), "{e}");

    let idm = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("idm");
    let cfg = idm.config().expect("config");
    assert_eq!(cfg.f32_list("action_std").expect("std").len(), 7);
    assert_eq!(cfg.value()["action_names"][6], "gripper");
}

#[test]
fn f16_idm_file_matches_f32_file_within_f16_rounding() {
    let f32w = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("f32");
    let f16w = WeightFile::open(fixtures().join("idm/weights_f16.safetensors")).expect("f16");
    assert_eq!(f16w.meta().dtype.as_deref(), Some("f16"));
    assert_eq!(
        f32w.keys().collect::<Vec<_>>(),
        f16w.keys().collect::<Vec<_>>()
    );
    for key in f32w.keys() {
        assert_eq!(f16w.stored_dtype(key), Some(Dtype::F16), "{key}");
        let want = f32w.tensor(key).expect("f32 tensor");
        let got = f16w.tensor(key).expect("f16 tensor");
        // Round-to-nearest f16 has 11 significant bits: relative error <= 2^-11 for normal
        // values, absolute <= 2^-25 (half the subnormal spacing) below 2^-14.
        common::assert_close(&got, &want, 2f32.powi(-25), 2f32.powi(-11), key);
        // The exporter rounds with torch's round-to-nearest-even, as `half` does: exact equality.
        assert_eq!(got, want.rounded(DType::F16), "{key}");
    }
}

#[test]
fn bf16_f16_and_integer_tensors_convert_to_f32() {
    let values = [1.0f32, -2.5, 0.15625, 3.0e38, -1.0e-30, 0.1, 123.456, 0.0];
    let bf16: Vec<u8> = values
        .iter()
        .flat_map(|&v| half::bf16::from_f32(v).to_bits().to_le_bytes())
        .collect();
    let f16: Vec<u8> = values[..4]
        .iter()
        .flat_map(|&v| {
            half::f16::from_f32(v.clamp(-6e4, 6e4))
                .to_bits()
                .to_le_bytes()
        })
        .collect();
    let steps: Vec<u8> = [7i64, 63, -1, 1 << 24]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let huge: Vec<u8> = [(1i64 << 24) + 1]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let mask: Vec<u8> = vec![1, 0, 1];
    let bytes = serialize(
        &[
            ("w.bf16", Dtype::BF16, vec![2, 4], bf16),
            ("w.f16", Dtype::F16, vec![4], f16),
            ("t", Dtype::I64, vec![4], steps),
            ("t.huge", Dtype::I64, vec![1], huge),
            ("mask", Dtype::BOOL, vec![3], mask),
        ],
        &[("ardup_format", "1")],
    );
    let path = scratch("mixed.safetensors");
    std::fs::write(&path, bytes).expect("write");
    let w = WeightFile::open(&path).expect("open");

    let got = w.tensor("w.bf16").expect("bf16");
    assert_eq!(got.shape, [2, 4]);
    for (&g, &v) in got.data.iter().zip(&values) {
        // bf16 -> f32 is exact, so the only error is bf16's own rounding (8 significant bits).
        assert_eq!(g, half::bf16::from_f32(v).to_f32());
        assert!((g - v).abs() <= v.abs() * 2f32.powi(-8), "{g} vs {v}");
    }
    assert_eq!(got.data[..3], [1.0, -2.5, 0.15625]);
    assert_eq!(
        w.tensor("w.f16").expect("f16").data[..3],
        [1.0, -2.5, 0.15625]
    );
    assert_eq!(
        w.tensor_any("t").expect("i64").data,
        [7.0, 63.0, -1.0, 16_777_216.0]
    );
    assert_eq!(w.tensor_any("mask").expect("bool").data, [1.0, 0.0, 1.0]);
    // Where floats are expected (weights, latents), an integer tensor is refused, not converted.
    let e = err_text(w.tensor("t"));
    assert!(e.contains("`t` is stored as I64 where floats"), "{e}");
    let e = err_text(w.tensor_any("t.huge"));
    assert!(
        e.contains("mixed.safetensors") && e.contains("t.huge") && e.contains("2^24"),
        "{e}"
    );
    let e = err_text(w.tensor("nope"));
    assert!(e.contains("mixed.safetensors") && e.contains("nope"), "{e}");
}

#[test]
fn unsupported_dtype_names_file_key_and_dtype() {
    // ddim_step's fixture keeps its schedule tables in F64, which the loader must refuse.
    let path = fixtures().join("ddim_step/io.safetensors");
    let w = WeightFile::open(&path).expect("open");
    let key = w
        .keys()
        .find(|k| w.stored_dtype(k) == Some(Dtype::F64))
        .expect("an F64 tensor in the fixture")
        .to_string();
    let e = err_text(w.tensor(&key));
    assert!(
        e.contains("ddim_step/io.safetensors") && e.contains(&key) && e.contains("F64"),
        "{e}"
    );
    let mut spec = WeightSpec::new();
    spec.add(key.clone(), w.shape(&key).expect("shape").to_vec());
    spec.ignore_prefix("");
    let e = err_text(spec.check(&w));
    assert!(
        e.contains("unsupported dtype") && e.contains(&key) && e.contains("F64"),
        "{e}"
    );
}

/// The spec a model would declare, read back from a file that is known to be right.
fn spec_of(w: &WeightFile) -> WeightSpec {
    let mut spec = WeightSpec::new();
    for k in w.keys() {
        spec.add(k, w.shape(k).expect("shape").to_vec());
    }
    spec
}

#[test]
fn key_check_lists_missing_unexpected_and_mismatched_at_once() {
    let w = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("idm");
    spec_of(&w).check(&w).expect("a file matches its own spec");

    let mut spec = WeightSpec::new();
    for k in w.keys().filter(|k| *k != "norm_out.bias") {
        let shape = if k == "head.weight" {
            vec![7, 999]
        } else {
            w.shape(k).expect("s").to_vec()
        };
        spec.add(k, shape);
    }
    spec.add("stages.9.extra.weight", [3, 4]);
    spec.add("stages.9.other.bias", [5]);
    let e = err_text(spec.check(&w));
    for needle in [
        "idm/weights.safetensors",
        "latent_idm",
        "2 missing, 1 unexpected, 1 shape mismatches",
        "missing `stages.9.extra.weight`: expected [3, 4]",
        "missing `stages.9.other.bias`: expected [5]",
        "unexpected `norm_out.bias`: found [32] F32",
        "shape mismatch `head.weight`: expected [7, 999], found [7, 512]",
    ] {
        assert!(e.contains(needle), "missing {needle:?} in:\n{e}");
    }

    spec.ignore_prefix("norm_out.");
    let e = err_text(spec.check(&w));
    assert!(
        !e.contains("norm_out.bias") && e.contains("head.weight"),
        "{e}"
    );
}

#[test]
fn spec_helpers_declare_pytorch_layouts() {
    // The IDM's stem and head, declared from its config as a model would.
    let w = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("idm");
    let cfg = w.config().expect("config");
    let ch = cfg.usize_list("channels").expect("channels");
    let lat = cfg.usize("latent_channels").expect("latent_channels");
    // Every stage but the last halves the resolution.
    let size = cfg.usize_list("latent_size").expect("latent_size");
    let (h, w_) = (size[0] >> (ch.len() - 1), size[1] >> (ch.len() - 1));
    let mut spec = WeightSpec::new();
    spec.conv2d("stem", ch[0], 2 * lat, 3, true)
        .norm("norm_out", ch[ch.len() - 1])
        .linear("head", 7, ch[ch.len() - 1] * h * w_, true);
    assert_eq!(spec.len(), 6);
    for k in spec.keys() {
        assert_eq!(spec.shape(k), w.shape(k), "{k}");
    }
}

#[test]
fn truncated_or_corrupt_files_error_with_the_file_name() {
    let good = std::fs::read(fixtures().join("idm/weights.safetensors")).expect("read");
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated", good[..good.len() / 2].to_vec()),
        ("header_only", good[..100].to_vec()),
        ("empty", Vec::new()),
        (
            "garbage",
            b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!".to_vec(),
        ),
        ("huge_header", u64::MAX.to_le_bytes().to_vec()),
    ];
    for (name, bytes) in cases {
        let path = scratch(&format!("{name}.safetensors"));
        std::fs::write(&path, bytes).expect("write");
        let e = err_text(WeightFile::open(&path));
        assert!(e.contains(&format!("{name}.safetensors")), "{name}: {e}");
    }
    let e = err_text(WeightFile::open(scratch("does_not_exist.safetensors")));
    assert!(
        e.contains("does_not_exist.safetensors") && e.contains("cannot read"),
        "{e}"
    );

    let one = [("x", Dtype::F32, vec![1], f32_bytes(&[1.0]))];
    for (name, meta, needle) in [
        ("bad_config", ("config", "{not json"), "config"),
        ("list_config", ("config", "[1, 2]"), "object"),
        ("future_format", ("ardup_format", "2"), "ardup_format"),
    ] {
        let path = scratch(&format!("{name}.safetensors"));
        std::fs::write(&path, serialize(&one, &[meta])).expect("write");
        let e = err_text(WeightFile::open(&path));
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
}

#[test]
fn vae_compvis_and_old_diffusers_names_map_to_diffusers() {
    let rename = |k: &str| Mapped::Rename {
        key: k.to_string(),
        squeeze_1x1: false,
    };
    let squeeze = |k: &str| Mapped::Rename {
        key: k.to_string(),
        squeeze_1x1: true,
    };
    // Four levels as in SD's VAE: CompVis decoder `up.3` is the lowest resolution = diffusers 0.
    let table = [
        (
            "encoder.down.0.block.1.nin_shortcut.weight",
            rename("encoder.down_blocks.0.resnets.1.conv_shortcut.weight"),
        ),
        (
            "encoder.down.2.block.0.norm1.bias",
            rename("encoder.down_blocks.2.resnets.0.norm1.bias"),
        ),
        (
            "encoder.down.1.downsample.conv.weight",
            rename("encoder.down_blocks.1.downsamplers.0.conv.weight"),
        ),
        (
            "encoder.mid.block_1.conv2.weight",
            rename("encoder.mid_block.resnets.0.conv2.weight"),
        ),
        (
            "decoder.mid.block_2.norm1.weight",
            rename("decoder.mid_block.resnets.1.norm1.weight"),
        ),
        (
            "decoder.mid.attn_1.norm.weight",
            rename("decoder.mid_block.attentions.0.group_norm.weight"),
        ),
        (
            "decoder.mid.attn_1.q.weight",
            squeeze("decoder.mid_block.attentions.0.to_q.weight"),
        ),
        (
            "encoder.mid.attn_1.k.bias",
            squeeze("encoder.mid_block.attentions.0.to_k.bias"),
        ),
        (
            "encoder.mid.attn_1.v.weight",
            squeeze("encoder.mid_block.attentions.0.to_v.weight"),
        ),
        (
            "decoder.mid.attn_1.proj_out.weight",
            squeeze("decoder.mid_block.attentions.0.to_out.0.weight"),
        ),
        (
            "encoder.norm_out.weight",
            rename("encoder.conv_norm_out.weight"),
        ),
        (
            "decoder.up.3.block.2.conv1.weight",
            rename("decoder.up_blocks.0.resnets.2.conv1.weight"),
        ),
        (
            "decoder.up.0.block.0.nin_shortcut.bias",
            rename("decoder.up_blocks.3.resnets.0.conv_shortcut.bias"),
        ),
        (
            "decoder.up.2.upsample.conv.bias",
            rename("decoder.up_blocks.1.upsamplers.0.conv.bias"),
        ),
        (
            "first_stage_model.decoder.up.1.block.0.conv2.weight",
            rename("decoder.up_blocks.2.resnets.0.conv2.weight"),
        ),
        (
            "first_stage_model.quant_conv.weight",
            rename("quant_conv.weight"),
        ),
        (
            "first_stage_model.loss.discriminator.main.0.weight",
            Mapped::Drop,
        ),
        ("loss.logvar", Mapped::Drop),
        (
            "encoder.mid_block.attentions.0.query.weight",
            squeeze("encoder.mid_block.attentions.0.to_q.weight"),
        ),
        (
            "decoder.mid_block.attentions.0.proj_attn.bias",
            squeeze("decoder.mid_block.attentions.0.to_out.0.bias"),
        ),
        ("decoder.mid_block.attentions.0.to_q.weight", Mapped::Keep),
        ("decoder.up_blocks.0.resnets.0.conv1.weight", Mapped::Keep),
        ("post_quant_conv.bias", Mapped::Keep),
        // Out of range for 4 levels: left alone so the key check reports it as unexpected.
        ("decoder.up.4.block.0.conv1.weight", Mapped::Keep),
    ];
    for (from, want) in table {
        assert_eq!(vae_canonical(from, 4), want, "{from}");
    }
}

/// diffusers -> CompVis names, written independently of the loader's table, for a round trip.
fn to_compvis(key: &str, levels: usize) -> String {
    let attn = [
        ("attentions.0.group_norm", "attn_1.norm"),
        ("attentions.0.to_q", "attn_1.q"),
        ("attentions.0.to_k", "attn_1.k"),
        ("attentions.0.to_v", "attn_1.v"),
        ("attentions.0.to_out.0", "attn_1.proj_out"),
        ("resnets.0", "block_1"),
        ("resnets.1", "block_2"),
    ];
    let mut k = key
        .replace("conv_norm_out", "norm_out")
        .replace("conv_shortcut", "nin_shortcut");
    for (d, c) in attn {
        k = k.replace(&format!("mid_block.{d}"), &format!("mid.{c}"));
    }
    k = k
        .replace("down_blocks.", "down.")
        .replace("downsamplers.0", "downsample");
    k = k
        .replace("upsamplers.0", "upsample")
        .replace(".resnets.", ".block.");
    if let Some(rest) = k.strip_prefix("decoder.up_blocks.") {
        let (i, tail) = rest.split_once('.').expect("level");
        let i: usize = i.parse().expect("index");
        k = format!("decoder.up.{}.{tail}", levels - 1 - i);
    }
    k
}

#[test]
fn compvis_vae_file_loads_as_diffusers_after_remap() {
    let diffusers = WeightFile::open(fixtures().join("vae/weights.safetensors")).expect("vae");
    let levels = diffusers
        .config()
        .expect("cfg")
        .usize_list("block_out_channels")
        .expect("l")
        .len();
    let mut stored = Vec::new();
    for k in diffusers.keys() {
        let t = diffusers.tensor(k).expect("tensor");
        let mut shape = t.shape.clone();
        if k.contains(".to_") && shape.len() == 2 {
            shape.extend([1, 1]);
        }
        let name = format!("first_stage_model.{}", to_compvis(k, levels));
        stored.push((name, Dtype::F32, shape, f32_bytes(&t.data)));
    }
    stored.push((
        "loss.discriminator.weight".into(),
        Dtype::F32,
        vec![2],
        f32_bytes(&[1.0, 2.0]),
    ));
    let refs: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = stored
        .iter()
        .map(|(k, d, s, b)| (k.as_str(), *d, s.clone(), b.clone()))
        .collect();
    let path = scratch("compvis_vae.safetensors");
    std::fs::write(&path, serialize(&refs, &[])).expect("write");

    let raw = WeightFile::open(&path).expect("open");
    let e = err_text(spec_of(&diffusers).check(&raw));
    assert!(
        e.contains(&format!("{} missing", diffusers.len())),
        "unmapped names must fail: {e}"
    );

    let mapped = raw.remap(&vae_key_map(levels)).expect("remap");
    spec_of(&diffusers)
        .check(&mapped)
        .unwrap_or_else(|e| panic!("{e}"));
    for k in diffusers.keys() {
        assert_eq!(
            mapped.tensor(k).expect("mapped"),
            diffusers.tensor(k).expect("orig"),
            "{k}"
        );
    }
}

#[test]
fn remap_collisions_are_listed() {
    let w = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("idm");
    let to_one = |k: &str| {
        if k.ends_with(".bias") {
            Mapped::Rename {
                key: "same".into(),
                squeeze_1x1: false,
            }
        } else {
            Mapped::Keep
        }
    };
    let e = err_text(w.remap(&to_one));
    assert!(
        e.contains("idm/weights.safetensors") && e.contains("both map to `same`"),
        "{e}"
    );
}

#[test]
fn text_embeddings_round_trip_and_validate() {
    let emb = TextEmbeddings {
        hidden: Some(HostTensor::random([2, 5, 8], 1, 1.0)),
        mask: Some(
            HostTensor::new([2, 5], vec![1., 1., 1., 0., 0., 1., 1., 1., 1., 1.]).expect("m"),
        ),
        pooled: Some(HostTensor::random([2, 6], 2, 1.0)),
    };
    let path = scratch("emb.safetensors");
    let extra = BTreeMap::from([("encoder".to_string(), "t5-xxl".to_string())]);
    emb.write(&path, &extra).expect("write");
    let w = WeightFile::open(&path).expect("open");
    assert_eq!(
        w.meta().raw.get("encoder").map(String::as_str),
        Some("t5-xxl")
    );
    assert_eq!(w.meta().component.as_deref(), Some("text_embeddings"));
    assert_eq!(
        w.keys().collect::<Vec<_>>(),
        [TEXT_HIDDEN, TEXT_MASK, TEXT_POOLED]
    );
    let back = TextEmbeddings::read(&path).expect("read");
    assert_eq!(back, emb);
    assert_eq!(back.batch(), 2);

    let pooled_only = TextEmbeddings {
        pooled: emb.pooled.clone(),
        ..Default::default()
    };
    pooled_only
        .write(&path, &BTreeMap::new())
        .expect("pooled only");
    assert_eq!(
        TextEmbeddings::read(&path).expect("read").mask_or_ones(),
        None
    );
    let no_mask = TextEmbeddings {
        hidden: emb.hidden.clone(),
        ..Default::default()
    };
    assert_eq!(no_mask.mask_or_ones().expect("ones").data, vec![1.0; 10]);

    let bad = [
        (TextEmbeddings::default(), "found neither"),
        (
            TextEmbeddings {
                mask: Some(HostTensor::zeros([2, 4])),
                ..emb.clone()
            },
            "text.mask",
        ),
        (
            TextEmbeddings {
                pooled: Some(HostTensor::zeros([3, 6])),
                ..emb.clone()
            },
            "text.pooled",
        ),
        (
            TextEmbeddings {
                hidden: Some(HostTensor::zeros([2, 5])),
                mask: None,
                ..emb.clone()
            },
            "text.hidden",
        ),
        (
            TextEmbeddings {
                mask: Some(HostTensor::from_fn([2, 5], |_| 0.5)),
                ..emb.clone()
            },
            "0 or 1",
        ),
    ];
    for (i, (e, needle)) in bad.into_iter().enumerate() {
        let msg = err_text(e.write(&path, &BTreeMap::new()));
        assert!(
            msg.contains("emb.safetensors") && msg.contains(needle),
            "case {i}: {msg}"
        );
    }
    // A file written by someone else with a bad mask is caught on read too.
    let one = [(TEXT_MASK, Dtype::F32, vec![1, 1], f32_bytes(&[1.0]))];
    let path = scratch("mask_only.safetensors");
    std::fs::write(&path, serialize(&one, &[])).expect("write");
    let e = err_text(TextEmbeddings::read(&path));
    assert!(
        e.contains("mask_only.safetensors") && e.contains("without"),
        "{e}"
    );
}

#[test]
fn committed_minilm_f16_weights_open_and_match_their_config() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/all-minilm-l6-v2");
    let w = WeightFile::open(dir.join("text_encoder.safetensors")).expect("minilm");
    w.require_arch(&["bert"]).expect("arch");
    assert_eq!(w.meta().dtype.as_deref(), Some("f16"));
    assert_eq!(
        w.meta().raw.get("max_seq_length").map(String::as_str),
        Some("256")
    );
    let cfg = w.config().expect("config");
    let (d, ff, layers) = (
        cfg.usize("hidden_size").expect("d"),
        cfg.usize("intermediate_size").expect("ff"),
        cfg.usize("num_hidden_layers").expect("layers"),
    );
    let mut spec = WeightSpec::new();
    spec.add(
        "embeddings.word_embeddings.weight",
        [cfg.usize("vocab_size").expect("v"), d],
    );
    spec.add(
        "embeddings.position_embeddings.weight",
        [cfg.usize("max_position_embeddings").expect("p"), d],
    );
    spec.add(
        "embeddings.token_type_embeddings.weight",
        [cfg.usize("type_vocab_size").expect("t"), d],
    );
    spec.norm("embeddings.LayerNorm", d);
    for l in 0..layers {
        let p = format!("encoder.layer.{l}");
        for name in ["query", "key", "value"] {
            spec.linear(&format!("{p}.attention.self.{name}"), d, d, true);
        }
        spec.linear(&format!("{p}.attention.output.dense"), d, d, true);
        spec.norm(&format!("{p}.attention.output.LayerNorm"), d);
        spec.linear(&format!("{p}.intermediate.dense"), ff, d, true);
        spec.linear(&format!("{p}.output.dense"), d, ff, true);
        spec.norm(&format!("{p}.output.LayerNorm"), d);
    }
    spec.check(&w).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        w.stored_dtype("embeddings.LayerNorm.weight"),
        Some(Dtype::F16)
    );
    let gain = w.tensor("embeddings.LayerNorm.weight").expect("gain");
    assert!(gain.data.iter().all(|v| v.is_finite() && v.abs() < 10.0));
}

#[test]
fn upload_in_each_storage_dtype_keeps_values() {
    let g = common::gpu();
    let w = WeightFile::open(fixtures().join("idm/weights.safetensors")).expect("idm");
    let host = w.tensor("head.weight").expect("head");
    for dtype in common::dtypes() {
        let t = w.upload(g, "head.weight", dtype).expect("upload");
        assert_eq!(t.shape(), &host.shape[..]);
        assert_eq!(t.dtype(), dtype);
        // The only change on the way is the storage rounding, which `rounded` reproduces.
        assert_eq!(
            t.download(g).expect("download"),
            host.rounded(dtype),
            "{dtype:?}"
        );
    }
    let e = err_text(w.upload(g, "not.a.key", DType::F32));
    assert!(e.contains("not.a.key"), "{e}");
}

/// NaN or infinite weights (or latents, read through the same loader) are refused where they
/// are read, naming the file, the tensor and how many values are bad, in every stored dtype.
#[test]
fn non_finite_tensors_are_refused_naming_file_and_key() {
    let half = |v: f32| half::f16::from_f32(v).to_le_bytes().to_vec();
    let bytes = serialize(
        &[
            ("ok", Dtype::F32, vec![2], f32_bytes(&[1.0, -2.0])),
            (
                "w32",
                Dtype::F32,
                vec![3],
                f32_bytes(&[0.5, f32::NAN, f32::INFINITY]),
            ),
            (
                "w16",
                Dtype::F16,
                vec![2],
                [half(1.0), half(f32::NEG_INFINITY)].concat(),
            ),
        ],
        &[],
    );
    let file = WeightFile::from_bytes("bad.safetensors", bytes).unwrap();
    assert_eq!(file.tensor("ok").unwrap().data, vec![1.0, -2.0]);
    let e = err_text(file.tensor("w32"));
    assert!(
        e.contains("bad.safetensors") && e.contains("w32") && e.contains("2 of 3 values"),
        "{e}"
    );
    assert!(e.contains("first at flat index 1: NaN"), "{e}");
    let e = err_text(file.tensor("w16"));
    assert!(
        e.contains("w16") && e.contains("1 of 2") && e.contains("-inf"),
        "{e}"
    );
    // The same check guards answers: a stage output with a NaN names the stage.
    let t = HostTensor::new([2], vec![0.0, f32::NAN]).unwrap();
    let e = t
        .ensure_finite(|| "plan, idm stage: actions".into())
        .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("plan, idm stage: actions: 1 of 2"),
        "{e}"
    );
}
