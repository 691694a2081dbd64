//! Text to token ids for the BERT-style text encoder, through the `tokenizers` crate (pure-Rust
//! build) reading a HF `tokenizer.json`.
//!
//! Rules, fixed here so that every caller gets the same ids as sentence-transformers:
//! - **Padding is off.** MiniLM's shipped `tokenizer.json` pads every text to 128 tokens, which
//!   costs ~10x in encoder compute for short instructions; [`TextTokenizer::encode_batch`] pads
//!   a batch to its longest text instead, with the `[PAD]` id (0 for MiniLM) and mask 0.
//! - **Truncation**: a text longer than `max_len` tokens (special tokens included; 256 for
//!   MiniLM, sentence-transformers' `max_seq_length`) keeps its first `max_len - 2` word pieces
//!   between `[CLS]` and `[SEP]`, and the batch carries a warning naming the text and both
//!   lengths. Callers decide whether to print it or fail.
//! - **Empty text** gives `[CLS] [SEP]` (ids 101, 102 for MiniLM) with mask 1 1; the encoder then
//!   gives that sequence's embedding. The diffusion models' unconditional branch does not use
//!   it: their classifier-free guidance takes the all-zero embedding (AVDC convention).

use std::path::{Path, PathBuf};

use tokenizers::{
    PostProcessor, Tokenizer, TruncationDirection, TruncationParams, TruncationStrategy,
};

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// sentence-transformers' `max_seq_length` for all-MiniLM-L6-v2.
pub const MINILM_MAX_LEN: usize = 256;

/// A tokenizer with padding off and a fixed truncation length.
#[derive(Clone)]
pub struct TextTokenizer {
    path: PathBuf,
    /// Padding and truncation off: tells how long a text really is.
    full: Tokenizer,
    /// The same with truncation to `max_len`, used only for texts that need it.
    truncating: Tokenizer,
    max_len: usize,
    pad_id: u32,
}

impl std::fmt::Debug for TextTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "TextTokenizer({}, max_len {})",
            self.path.display(),
            self.max_len
        )
    }
}

/// Token ids of a batch of texts, right-padded to the longest.
#[derive(Debug, Clone, PartialEq)]
pub struct TokenBatch {
    /// `[B, L]` ids as integer-valued f32, for upload as `DType::U32`.
    pub ids: HostTensor,
    /// `[B, L]`, 1 for real tokens, 0 for padding.
    pub mask: HostTensor,
    /// Real (unpadded, post-truncation) length of each text.
    pub lengths: Vec<usize>,
    /// One line per truncated text.
    pub warnings: Vec<String>,
}

impl TextTokenizer {
    /// Loads `tokenizer.json`; texts are truncated to `max_len` tokens including special tokens.
    pub fn from_file(path: impl AsRef<Path>, max_len: usize) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let bytes =
            std::fs::read(&path).map_err(|e| Error::file(&path, format!("cannot read: {e}")))?;
        let mut full = Tokenizer::from_bytes(&bytes)
            .map_err(|e| Error::file(&path, format!("not a tokenizer.json: {e}")))?;
        full.with_padding(None);
        full.with_truncation(None)
            .map_err(|e| Error::file(&path, format!("cannot disable truncation: {e}")))?;
        let specials = full
            .get_post_processor()
            .map_or(0, |p| p.added_tokens(false));
        if max_len <= specials {
            return Err(Error::file(
                &path,
                format!("max_len {max_len} leaves no room beside {specials} special tokens"),
            ));
        }
        let mut truncating = full.clone();
        truncating
            .with_truncation(Some(TruncationParams {
                direction: TruncationDirection::Right,
                max_length: max_len,
                strategy: TruncationStrategy::LongestFirst,
                stride: 0,
            }))
            .map_err(|e| Error::file(&path, format!("cannot set truncation: {e}")))?;
        let pad_id = full.token_to_id("[PAD]").unwrap_or(0);
        Ok(TextTokenizer {
            path,
            full,
            truncating,
            max_len,
            pad_id,
        })
    }

    /// Loads `dir/tokenizer.json` with `max_seq_length` from `dir/sentence_bert_config.json`
    /// (the sentence-transformers layout of `weights/all-minilm-l6-v2/`), or
    /// [`MINILM_MAX_LEN`] when that file is absent.
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let st = dir.join("sentence_bert_config.json");
        let max_len = if st.exists() {
            read_max_seq_length(&st)?
        } else {
            MINILM_MAX_LEN
        };
        Self::from_file(dir.join("tokenizer.json"), max_len)
    }

    pub fn max_len(&self) -> usize {
        self.max_len
    }

    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    pub fn vocab_size(&self) -> usize {
        self.full.get_vocab_size(true)
    }

    /// Ids of one text with special tokens; the warning is set when it was truncated.
    pub fn encode(&self, text: &str) -> Result<(Vec<u32>, Option<String>)> {
        let ids = self.ids(&self.full, text)?;
        if ids.len() <= self.max_len {
            return Ok((ids, None));
        }
        let cut = self.ids(&self.truncating, text)?;
        let warning = format!(
            "text {:?} has {} tokens; truncated to the encoder's limit of {}",
            preview(text),
            ids.len(),
            self.max_len
        );
        Ok((cut, Some(warning)))
    }

    /// Ids and mask of every text, right-padded with the pad id to the longest.
    pub fn encode_batch(&self, texts: &[&str]) -> Result<TokenBatch> {
        let mut rows = Vec::with_capacity(texts.len());
        let mut warnings = Vec::new();
        for (i, text) in texts.iter().enumerate() {
            let (ids, warning) = self.encode(text)?;
            if let Some(w) = warning {
                warnings.push(format!("text {i}: {w}"));
            }
            rows.push(ids);
        }
        let len = rows.iter().map(Vec::len).max().unwrap_or(0);
        let lengths: Vec<usize> = rows.iter().map(Vec::len).collect();
        let pad = self.pad_id as f32;
        let ids = HostTensor::from_fn([rows.len(), len], |k| {
            rows[k / len].get(k % len).map_or(pad, |&id| id as f32)
        });
        let mask = HostTensor::from_fn([rows.len(), len], |k| {
            if k % len < lengths[k / len] {
                1.0
            } else {
                0.0
            }
        });
        Ok(TokenBatch {
            ids,
            mask,
            lengths,
            warnings,
        })
    }

    fn ids(&self, tok: &Tokenizer, text: &str) -> Result<Vec<u32>> {
        let enc = tok.encode(text, true).map_err(|e| {
            Error::file(
                &self.path,
                format!("cannot tokenise {:?}: {e}", preview(text)),
            )
        })?;
        Ok(enc.get_ids().to_vec())
    }
}

fn read_max_seq_length(path: &Path) -> Result<usize> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::file(path, format!("not JSON: {e}")))?;
    value
        .get("max_seq_length")
        .and_then(serde_json::Value::as_u64)
        .map(|n| n as usize)
        .ok_or_else(|| Error::file(path, "no integer `max_seq_length`"))
}

/// The start of a text, for messages about texts that may be very long.
fn preview(text: &str) -> String {
    const SHOWN: usize = 40;
    if text.chars().count() <= SHOWN {
        text.to_string()
    } else {
        format!("{}...", text.chars().take(SHOWN).collect::<String>())
    }
}
