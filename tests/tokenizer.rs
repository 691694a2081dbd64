use std::path::{Path, PathBuf};

use ardup_gpu::models::tokenizer::{TextTokenizer, MINILM_MAX_LEN};
use ardup_gpu::models::weights::WeightFile;

fn minilm_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/all-minilm-l6-v2")
}

fn minilm() -> TextTokenizer {
    TextTokenizer::from_dir(minilm_dir()).unwrap_or_else(|e| panic!("{e}"))
}

fn ints(v: &[f32]) -> Vec<u32> {
    v.iter().map(|&x| x as u32).collect()
}

#[test]
fn ids_and_mask_equal_the_minilm_fixture_exactly() {
    let io = WeightFile::open(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/text_minilm/io.safetensors"),
    )
    .expect("fixture");
    let sentences: Vec<String> =
        serde_json::from_str(&io.meta().raw["sentences"]).expect("sentences JSON");
    assert_eq!(sentences.len(), 2);
    let refs: Vec<&str> = sentences.iter().map(String::as_str).collect();
    let batch = minilm().encode_batch(&refs).expect("encode");
    // Integer ids: any difference at all is a tokeniser mismatch, so compare exactly.
    assert_eq!(batch.ids, io.tensor_any("input.ids").expect("ids"));
    assert_eq!(batch.mask, io.tensor_any("input.mask").expect("mask"));
    assert!(batch.warnings.is_empty());
}

#[test]
fn known_sentence_gives_the_python_ids_unpadded() {
    // Ids measured with Python tokenizers 0.23.3 on the same tokenizer.json.
    let (ids, warning) = minilm()
        .encode("put the red block in the green bowl")
        .expect("encode");
    assert_eq!(
        ids,
        [101, 2404, 1996, 2417, 3796, 1999, 1996, 2665, 4605, 102]
    );
    assert_eq!(warning, None);
}

#[test]
fn empty_text_is_cls_sep() {
    let tok = minilm();
    assert_eq!(tok.encode("").expect("encode").0, [101, 102]);
    let b = tok.encode_batch(&["", "a red block"]).expect("batch");
    assert_eq!(b.lengths, [2, 5]);
    assert_eq!(ints(&b.ids.data[..5]), [101, 102, 0, 0, 0]);
    assert_eq!(b.mask.data[..5], [1.0, 1.0, 0.0, 0.0, 0.0]);
}

#[test]
fn long_text_is_truncated_to_max_len_with_a_warning() {
    let tok = minilm();
    assert_eq!(tok.max_len(), MINILM_MAX_LEN);
    let long = "red block ".repeat(200);
    let b = tok.encode_batch(&["short one", &long]).expect("batch");
    assert_eq!(b.ids.shape, [2, MINILM_MAX_LEN]);
    assert_eq!(b.lengths, [4, MINILM_MAX_LEN]);
    let row = ints(&b.ids.data[MINILM_MAX_LEN..]);
    assert_eq!(
        (row[0], row[MINILM_MAX_LEN - 1]),
        (101, 102),
        "[CLS] ... [SEP] kept"
    );
    assert_eq!(row[1..3], [2417, 3796], "the text's start is kept");
    assert_eq!(b.warnings.len(), 1);
    assert!(b.warnings[0].starts_with("text 1:"), "{}", b.warnings[0]);
    assert!(
        b.warnings[0].contains("402 tokens") && b.warnings[0].contains("256"),
        "{}",
        b.warnings[0]
    );

    let small = TextTokenizer::from_file(minilm_dir().join("tokenizer.json"), 5).expect("small");
    let (ids, warning) = small
        .encode("put the red block in the green bowl")
        .expect("encode");
    assert_eq!(ids, [101, 2404, 1996, 2417, 102]);
    assert!(warning.expect("warned").contains("10 tokens"));
}

#[test]
fn batch_is_padded_to_longest_with_pad_id() {
    let tok = minilm();
    assert_eq!(tok.pad_id(), 0);
    let texts = ["put it", "stack the blue cube on the red one", "go"];
    let b = tok.encode_batch(&texts).expect("batch");
    let longest = b.lengths.iter().copied().max().expect("rows");
    assert_eq!(b.ids.shape, [3, longest]);
    assert_eq!(b.mask.shape, [3, longest]);
    for (i, text) in texts.iter().enumerate() {
        let (alone, _) = tok.encode(text).expect("encode");
        let row = ints(&b.ids.data[i * longest..(i + 1) * longest]);
        assert_eq!(row[..alone.len()], alone[..], "{text}");
        assert!(row[alone.len()..].iter().all(|&id| id == 0), "{text}");
        let mask = &b.mask.data[i * longest..(i + 1) * longest];
        assert_eq!(mask.iter().sum::<f32>() as usize, alone.len());
    }
    assert_eq!(
        tok.encode_batch(&[]).expect("empty batch").ids.shape,
        [0, 0]
    );
}

#[test]
fn tokenizer_vocab_matches_the_encoder_config() {
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(minilm_dir().join("config.json")).expect("config"),
    )
    .expect("json");
    assert_eq!(
        minilm().vocab_size() as u64,
        cfg["vocab_size"].as_u64().expect("vocab")
    );
}

#[test]
fn bad_files_and_lengths_are_errors() {
    let tj = minilm_dir().join("tokenizer.json");
    let e = TextTokenizer::from_file(&tj, 2)
        .expect_err("no room")
        .to_string();
    assert!(
        e.contains("max_len 2") && e.contains("tokenizer.json"),
        "{e}"
    );
    let e = TextTokenizer::from_file("/no/such/tokenizer.json", 8)
        .expect_err("missing")
        .to_string();
    assert!(e.contains("/no/such/tokenizer.json"), "{e}");
    let junk = std::env::temp_dir().join(format!("ardup-tok-junk-{}.json", std::process::id()));
    std::fs::write(&junk, "{\"not\": \"a tokenizer\"}").expect("write");
    let e = TextTokenizer::from_file(&junk, 8)
        .expect_err("junk")
        .to_string();
    assert!(
        e.contains("ardup-tok-junk") && e.contains("not a tokenizer.json"),
        "{e}"
    );
}
