//! Text encoders against the PyTorch reference: MiniLM (tests/fixtures/text_minilm, made from the
//! real f32 all-MiniLM-L6-v2 weights; we run the committed f16 conversion) and T5
//! (tests/fixtures/text_t5, small random config).
mod common;

use std::sync::OnceLock;

use ardup_gpu::models::text::t5::relative_bucket;
use ardup_gpu::models::text::{MiniLm, T5Encoder};
use ardup_gpu::models::weights::WeightFile;
use ardup_gpu::models::TextTokenizer;
use ardup_gpu::tensor::{DType, HostTensor};
use common::{assert_close, gpu};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn minilm_dir() -> String {
    format!("{ROOT}/weights/all-minilm-l6-v2")
}

fn minilm() -> &'static MiniLm {
    static M: OnceLock<MiniLm> = OnceLock::new();
    M.get_or_init(|| {
        let path = format!("{}/text_encoder.safetensors", minilm_dir());
        MiniLm::open(gpu(), path, DType::F32).unwrap()
    })
}

fn fixture(name: &str) -> WeightFile {
    WeightFile::open(format!("{ROOT}/tests/fixtures/{name}/io.safetensors")).unwrap()
}

/// Max abs error and max relative error |a-b| / max(|b|, 1e-3) (the fixtures README metric).
fn errors(got: &HostTensor, want: &HostTensor) -> (f32, f32) {
    let mut worst = (0.0f32, 0.0f32);
    for (a, b) in got.data.iter().zip(&want.data) {
        let d = (a - b).abs();
        worst.0 = worst.0.max(d);
        worst.1 = worst.1.max(d / b.abs().max(1e-3));
    }
    worst
}

/// Rows of [B, L, D] where mask = 1, as one [n, D] tensor.
fn real_rows(x: &HostTensor, mask: &HostTensor) -> HostTensor {
    let d = x.shape[2];
    let mut data = Vec::new();
    for (i, &m) in mask.data.iter().enumerate() {
        if m != 0.0 {
            data.extend_from_slice(&x.data[i * d..(i + 1) * d]);
        }
    }
    HostTensor::new([data.len() / d, d], data).unwrap()
}

fn cosines(a: &HostTensor, b: &HostTensor) -> Vec<f32> {
    let d = a.shape[1];
    a.data
        .chunks(d)
        .zip(b.data.chunks(d))
        .map(|(x, y)| {
            let dot: f32 = x.iter().zip(y).map(|(p, q)| p * q).sum();
            let n = |v: &[f32]| v.iter().map(|p| p * p).sum::<f32>().sqrt();
            dot / (n(x) * n(y))
        })
        .collect()
}

#[test]
fn parity_text_minilm() {
    let io = fixture("text_minilm");
    let (ids, mask) = (
        io.tensor_any("input.ids").unwrap(),
        io.tensor_any("input.mask").unwrap(),
    );
    let out = minilm().encode(gpu(), &ids, &mask).unwrap();
    let want = io.tensor("output.hidden").unwrap();
    let (got_h, want_h) = (real_rows(&out.hidden, &mask), real_rows(&want, &mask));
    let (abs, rel) = errors(&got_h, &want_h);
    let emb = out.embedding.unwrap();
    let want_emb = io.tensor("output.embedding").unwrap();
    let (eabs, erel) = errors(&emb, &want_emb);
    let cos = cosines(&emb, &want_emb);
    eprintln!("parity_text_minilm (f16 weights, f32 storage): hidden max abs {abs:.3e} rel {rel:.3e}; embedding abs {eabs:.3e} rel {erel:.3e}, cosine {cos:?}");
    // The fixture comes from the f32 checkpoint, we run its f16 rounding (2^-11 relative per
    // weight); through 6 post-LN layers that moves hidden states (|h| up to ~10) by up to
    // ~2.5e-3 (measured). 1e-2 abs leaves 4x margin yet fails on any real bug (a wrong mask or
    // the tanh GELU moves them by 1e-2 to O(1)).
    assert_close(&got_h, &want_h, 1e-2, 0.0, "hidden (real tokens)");
    assert!(cos.iter().all(|&c| c > 0.9999), "embedding cosine {cos:?}");
    let pooled = out.pooled.unwrap();
    let want_p = io.tensor("output.pooled").unwrap();
    // Pooled values are means of the hidden states: the same bound.
    assert_close(&pooled, &want_p, 1e-2, 0.0, "pooled");
}

#[test]
fn parity_text_minilm_f16_storage() {
    if !common::dtypes().contains(&DType::F16) {
        return;
    }
    let path = format!("{}/text_encoder.safetensors", minilm_dir());
    let m = MiniLm::open(gpu(), path, DType::F16).unwrap();
    let io = fixture("text_minilm");
    let (ids, mask) = (
        io.tensor_any("input.ids").unwrap(),
        io.tensor_any("input.mask").unwrap(),
    );
    let out = m.encode(gpu(), &ids, &mask).unwrap();
    let want = io.tensor("output.embedding").unwrap();
    let cos = cosines(out.embedding.as_ref().unwrap(), &want);
    let (abs, rel) = errors(
        &real_rows(&out.hidden, &mask),
        &real_rows(&io.tensor("output.hidden").unwrap(), &mask),
    );
    eprintln!(
        "parity_text_minilm f16 storage: hidden max abs {abs:.3e} rel {rel:.3e}; cosine {cos:?}"
    );
    // f16 activations (rounded at every layer boundary) cost about 1e-2 relative on the
    // states; the sentence direction is far more stable than single elements.
    assert!(cos.iter().all(|&c| c > 0.999), "embedding cosine {cos:?}");
}

#[test]
fn minilm_sentences_match_sentence_transformers() {
    let io = fixture("text_minilm_sentences");
    let sentences: Vec<String> =
        serde_json::from_str(&io.meta().raw["sentences"]).expect("sentences metadata");
    let texts: Vec<&str> = sentences.iter().map(String::as_str).collect();
    let tok = TextTokenizer::from_dir(minilm_dir()).unwrap();
    // One padded batch of all 20: exercises the per-sample key mask.
    let batch = tok.encode_batch(&texts).unwrap();
    let out = minilm().encode(gpu(), &batch.ids, &batch.mask).unwrap();
    let cos = cosines(
        out.embedding.as_ref().unwrap(),
        &io.tensor("output.embedding").unwrap(),
    );
    let min = cos.iter().cloned().fold(1.0f32, f32::min);
    let mean = cos.iter().sum::<f32>() / cos.len() as f32;
    eprintln!(
        "minilm vs sentence-transformers on {} sentences: cosine min {min:.6} mean {mean:.6}",
        cos.len()
    );
    // The reference embeddings are stored in f16 (relative 2^-11 per element), which alone
    // limits the cosine to about 1 - 1e-6; the f16 weights cost about 1e-5 more.
    assert!(min > 0.999, "cosines {cos:?}");
}

#[test]
fn minilm_padded_batch_equals_single_texts() {
    let tok = TextTokenizer::from_dir(minilm_dir()).unwrap();
    let texts = [
        "open the drawer",
        "pick up the red block and put it in the bowl",
    ];
    let batch = tok.encode_batch(&texts).unwrap();
    let both = minilm().encode(gpu(), &batch.ids, &batch.mask).unwrap();
    let both_emb = both.embedding.unwrap();
    for (i, t) in texts.iter().enumerate() {
        let one = tok.encode_batch(&[t]).unwrap();
        let e = minilm()
            .encode(gpu(), &one.ids, &one.mask)
            .unwrap()
            .embedding
            .unwrap();
        let d = e.shape[1];
        let row = HostTensor::new([1, d], both_emb.data[i * d..(i + 1) * d].to_vec()).unwrap();
        // Same arithmetic but for padded keys contributing exact zeros: f32 reordering only.
        assert_close(&row, &e, 1e-5, 1e-4, &format!("text {i} in a padded batch"));
    }
}

#[test]
fn minilm_rejects_bad_batches() {
    let g = gpu();
    let ids = HostTensor::zeros([1, 4]);
    let bad_mask = HostTensor::zeros([1, 3]);
    let e = minilm().encode(g, &ids, &bad_mask).unwrap_err().to_string();
    assert!(e.contains("[1, 4]") && e.contains("[1, 3]"), "{e}");
    let left_padded = HostTensor::new([1, 4], vec![0.0, 1.0, 1.0, 1.0]).unwrap();
    assert!(minilm().encode(g, &ids, &left_padded).is_err());
    let too_long = HostTensor::zeros([1, 513]);
    let ones = HostTensor::from_fn([1, 513], |_| 1.0);
    let e = minilm()
        .encode(g, &too_long, &ones)
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_position_embeddings"), "{e}");
}

fn t5() -> T5Encoder {
    T5Encoder::open(
        gpu(),
        format!("{ROOT}/tests/fixtures/text_t5/weights.safetensors"),
    )
    .unwrap()
}

#[test]
fn parity_text_t5() {
    let io = fixture("text_t5");
    let (ids, mask) = (
        io.tensor_any("input.ids").unwrap(),
        io.tensor_any("input.mask").unwrap(),
    );
    let (hidden, bias) = t5().encode(gpu(), &ids, &mask).unwrap();
    let want_bias = io.tensor("inner.position_bias").unwrap();
    // A gather of stored values: exact unless a bucket is wrong.
    assert_close(&bias, &want_bias, 0.0, 0.0, "position_bias");
    let want = io.tensor("output.hidden").unwrap();
    let (abs, rel) = errors(&hidden, &want);
    eprintln!("parity_text_t5 (f32): hidden max abs {abs:.3e} rel {rel:.3e}");
    // f32 throughout, 2 blocks of width 32: summation order only (the README's 1e-4 bound).
    // Padded query rows of sample 1 attend to the real keys in both implementations, so every
    // row is compared.
    assert_close(&hidden, &want, 1e-4, 1e-3, "hidden");
}

#[test]
fn t5_buckets_follow_the_reference_rule() {
    // Hand-checked values of HF's bidirectional bucket (32 buckets, max distance 128): exact
    // below 8, positive offsets in the upper half, log-spaced beyond, saturating at 15 / 31.
    let cases = [
        (0, 0),
        (-1, 1),
        (1, 17),
        (-7, 7),
        (7, 23),
        (-8, 8),
        (-16, 10),
        (-127, 15),
        (-500, 15),
        (500, 31),
    ];
    for (rel, want) in cases {
        assert_eq!(relative_bucket(rel, 32, 128), want, "rel {rel}");
    }
}

#[test]
fn t5_rejects_wrong_arch_and_missing_keys() {
    let g = gpu();
    let minilm_file = format!("{ROOT}/tests/fixtures/idm/weights.safetensors");
    let e = T5Encoder::open(g, &minilm_file).unwrap_err().to_string();
    assert!(e.contains("t5_encoder"), "{e}");
    let ids = HostTensor::zeros([2, 0]);
    let e = t5().encode(g, &ids, &ids).unwrap_err().to_string();
    assert!(e.contains("L >= 1"), "{e}");
}

#[test]
fn text_embeddings_round_trip_through_the_precomputed_format() {
    use ardup_gpu::models::text::TextEncoder;
    use ardup_gpu::models::TextEmbeddings;
    let g = gpu();
    let w = WeightFile::open(format!("{}/text_encoder.safetensors", minilm_dir())).unwrap();
    let enc = TextEncoder::load(g, &w, DType::F32).unwrap();
    let tok = TextTokenizer::from_dir(minilm_dir()).unwrap();
    // The empty text is defined: [CLS] [SEP], two real tokens.
    let batch = tok.encode_batch(&["", "close the drawer"]).unwrap();
    assert_eq!(batch.lengths[0], 2);
    let emb = enc.embed(g, &batch).unwrap();
    let path = std::env::temp_dir().join(format!(
        "ardup-test-{}-text.safetensors",
        std::process::id()
    ));
    emb.write(&path, &Default::default()).unwrap();
    let back = TextEmbeddings::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(back, emb);
    let pooled = emb.pooled.unwrap();
    let norm0: f32 = pooled.data[..384].iter().map(|v| v * v).sum::<f32>().sqrt();
    // Unit length up to f32 rounding of a 384-term sum.
    assert!((norm0 - 1.0).abs() < 1e-5, "{norm0}");
    // T5 files go to the T5 encoder: no pooled vector, f32 states.
    let t5w =
        WeightFile::open(format!("{ROOT}/tests/fixtures/text_t5/weights.safetensors")).unwrap();
    let t5e = TextEncoder::load(g, &t5w, DType::F16).unwrap();
    let ids = HostTensor::from_fn([1, 5], |i| i as f32);
    let mask = HostTensor::from_fn([1, 5], |_| 1.0);
    let tb = ardup_gpu::models::TokenBatch {
        ids,
        mask,
        lengths: vec![5],
        warnings: vec![],
    };
    let e = t5e.embed(g, &tb).unwrap();
    assert!(e.pooled.is_none());
    assert_eq!(e.hidden.unwrap().shape, vec![1, 5, 32]);
}

/// `embed` runs texts of very different lengths in length buckets, not padded to the longest:
/// the sentence vectors and the real tokens' states equal those of one padded run, and the
/// states past each text's end are zero.
#[test]
fn embed_in_length_buckets_equals_one_padded_batch() {
    use ardup_gpu::models::text::TextEncoder;
    let file = WeightFile::open(format!("{}/text_encoder.safetensors", minilm_dir())).unwrap();
    let enc = TextEncoder::load(gpu(), &file, DType::F32).unwrap();
    let tok = TextTokenizer::from_dir(minilm_dir()).unwrap();
    let long = "put the red block in the green bowl and then ".repeat(6);
    let texts = ["hi", long.as_str(), "open the drawer", "stack the blocks"];
    let batch = tok.encode_batch(&texts).unwrap();
    let bucketed = enc.embed(gpu(), &batch).unwrap();
    let padded = minilm().encode(gpu(), &batch.ids, &batch.mask).unwrap();
    let (pooled, want) = (bucketed.pooled.unwrap(), padded.embedding.unwrap());
    assert_close(&pooled, &want, 1e-5, 1e-4, "pooled");
    let hidden = bucketed.hidden.unwrap();
    let real = |t: &HostTensor| real_rows(t, &batch.mask);
    assert_close(
        &real(&hidden),
        &real(&padded.hidden),
        1e-4,
        1e-4,
        "real tokens",
    );
    let (l, d) = (hidden.shape[1], hidden.shape[2]);
    assert!(batch.lengths[0] < l);
    let past_first = &hidden.data[batch.lengths[0] * d..l * d];
    assert!(
        past_first.iter().all(|&v| v == 0.0),
        "states past a text's end are zero"
    );
}
