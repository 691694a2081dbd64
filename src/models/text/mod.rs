//! Text encoders run in WGSL: [`minilm`] (BERT, all-MiniLM-L6-v2, the default instruction
//! encoder) and [`t5`] (T5 v1.0 / v1.1 encoder stacks, for users with T5 weights). Both read HF
//! transformers key names and PyTorch layouts (`python/ardup_ref/text.py`).
//!
//! Batching and padding: a batch is right-padded to its longest text. Padded keys must not be
//! attended, but the attention op's bias is one `[heads, Tq, Tk]` tensor shared by the batch. A
//! padded batch therefore runs attention as *one* sequence batch with `B * heads` heads: q, k, v
//! `[B, L, C]` are permuted to `[L, B, C]` (heads of sample b become heads `b*H..(b+1)*H`) and
//! the bias is per sample `[B * H, L, L]`, holding [`MASK_LOGIT`] on padded keys. An unpadded
//! batch (all texts of one length, or one text) skips all of that.
//!
//! Padded *query* rows compute like any other row; their states are not meaningful (as in
//! PyTorch) and pooling ignores them.
//!
//! [`TextEncoder::embed`] does not run a batch of very different lengths padded to its
//! longest: texts go in buckets whose longest is at most twice their shortest, each run at its
//! own length, so one long text no longer makes every short one pay for its length. States
//! past a text's end are then zero.

pub mod minilm;
pub mod t5;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::models::tokenizer::TokenBatch;
use crate::tensor::{DType, HostTensor};
use crate::weights::{TextEmbeddings, WeightFile};

pub use minilm::{BertConfig, MiniLm};
pub use t5::{T5Config, T5Encoder};

/// Additive logit of a padded key: far below any real logit (so its softmax weight is exactly 0
/// in f32), yet representable in f16 storage (max 65504) with room for a position bias on top.
pub const MASK_LOGIT: f32 = -3.0e4;

/// Encoder outputs for a batch.
#[derive(Debug, Clone)]
pub struct TextOutput {
    /// Token states [B, L, D].
    pub hidden: HostTensor,
    /// [B, L], 1 = real token.
    pub mask: HostTensor,
    /// Sentence vector [B, D] (MiniLM: mean pooled, before normalisation).
    pub pooled: Option<HostTensor>,
    /// Sentence embedding [B, D] (MiniLM: pooled then L2-normalised, sentence-transformers'
    /// output).
    pub embedding: Option<HostTensor>,
}

/// Either encoder, chosen by the weight file's `arch`.
#[derive(Debug)]
pub enum TextEncoder {
    MiniLm(MiniLm),
    T5(T5Encoder),
}

impl TextEncoder {
    /// `dtype` is MiniLM's storage dtype; T5 always stores f32 (see [`t5`]).
    pub fn load(gpu: &Gpu, w: &WeightFile, dtype: DType) -> Result<Self> {
        match w.meta().arch.as_deref() {
            Some(t5::ARCH) => Ok(TextEncoder::T5(T5Encoder::load(gpu, w)?)),
            // Checkpoints converted from sentence-transformers may carry no arch.
            None | Some(minilm::ARCH) => Ok(TextEncoder::MiniLm(MiniLm::load(gpu, w, dtype)?)),
            Some(other) => Err(Error::file(
                w.path(),
                format!(
                    "holds `{other}` weights, not a text encoder (`{}` or `{}`; the shipped one \
                     is weights/all-minilm-l6-v2/)",
                    minilm::ARCH,
                    t5::ARCH
                ),
            )),
        }
    }

    /// Token states, mask and (MiniLM only) the sentence embedding, under the names of a
    /// precomputed-embedding file (`text.hidden`, `text.mask`, `text.pooled`): what the
    /// diffusion models consume, whether computed here or read with [`TextEmbeddings::read`].
    /// MiniLM's `text.pooled` is the L2-normalised mean (the sentence-transformers output).
    pub fn embed(&self, gpu: &Gpu, batch: &TokenBatch) -> Result<TextEmbeddings> {
        let buckets = length_buckets(&batch.lengths);
        if buckets.len() <= 1 {
            return self.embed_padded(gpu, &batch.ids, &batch.mask);
        }
        let (b, l) = (batch.ids.shape[0], batch.ids.shape[1]);
        let mut hidden: Option<HostTensor> = None;
        let mut pooled: Option<HostTensor> = None;
        for rows in buckets {
            let lb = rows
                .iter()
                .map(|&r| batch.lengths[r])
                .max()
                .unwrap_or(1)
                .max(1);
            let crop = |t: &HostTensor| {
                HostTensor::from_fn([rows.len(), lb], |k| t.data[rows[k / lb] * l + k % lb])
            };
            let part = self.embed_padded(gpu, &crop(&batch.ids), &crop(&batch.mask))?;
            if let Some(h) = part.hidden {
                let d = h.shape[2];
                let all = hidden.get_or_insert_with(|| HostTensor::zeros([b, l, d]));
                for (j, &r) in rows.iter().enumerate() {
                    // Real tokens only: the padded states stay zero.
                    let (src, dst, n) = (j * lb * d, r * l * d, batch.lengths[r] * d);
                    all.data[dst..dst + n].copy_from_slice(&h.data[src..src + n]);
                }
            }
            if let Some(p) = part.pooled {
                let d = p.shape[1];
                let all = pooled.get_or_insert_with(|| HostTensor::zeros([b, d]));
                for (j, &r) in rows.iter().enumerate() {
                    all.data[r * d..(r + 1) * d].copy_from_slice(&p.data[j * d..(j + 1) * d]);
                }
            }
        }
        Ok(TextEmbeddings {
            hidden,
            mask: Some(batch.mask.clone()),
            pooled,
        })
    }

    /// One encoder run over the whole padded batch.
    fn embed_padded(
        &self,
        gpu: &Gpu,
        ids: &HostTensor,
        mask: &HostTensor,
    ) -> Result<TextEmbeddings> {
        let (hidden, pooled) = match self {
            TextEncoder::MiniLm(m) => {
                let out = m.encode(gpu, ids, mask)?;
                (out.hidden, out.embedding)
            }
            TextEncoder::T5(t) => (t.encode(gpu, ids, mask)?.0, None),
        };
        Ok(TextEmbeddings {
            hidden: Some(hidden),
            mask: Some(mask.clone()),
            pooled,
        })
    }
}

/// Rows grouped by length, shortest first, each group's longest at most twice its shortest.
fn length_buckets(lengths: &[usize]) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..lengths.len()).collect();
    order.sort_by_key(|&r| lengths[r]);
    let mut out: Vec<Vec<usize>> = Vec::new();
    for r in order {
        match out.last_mut() {
            Some(g) if lengths[r] <= 2 * lengths[g[0]].max(1) => g.push(r),
            _ => out.push(vec![r]),
        }
    }
    out
}

/// Errors unless `ids` and `mask` are [B >= 1, L >= 1] alike and the mask is 0/1 with a real
/// first token (right padding) in every row.
pub fn check_batch(op: &str, ids: &HostTensor, mask: &HostTensor) -> Result<(usize, usize)> {
    let (b, l) = match ids.shape.as_slice() {
        &[b, l] if b > 0 && l > 0 => (b, l),
        s => {
            return Err(Error::shape(
                op,
                format!("ids: expected [B >= 1, L >= 1], found {s:?}"),
            ))
        }
    };
    if mask.shape != ids.shape {
        return Err(Error::shape(
            op,
            format!(
                "mask: expected {:?} like ids, found {:?}",
                ids.shape, mask.shape
            ),
        ));
    }
    if mask.data.iter().any(|&m| m != 0.0 && m != 1.0) {
        return Err(Error::shape(op, "mask must hold 0 or 1"));
    }
    if (0..b).any(|i| mask.data[i * l] == 0.0) {
        return Err(Error::shape(op, "every text needs at least one real token"));
    }
    Ok((b, l))
}

/// True when some key is padding (the batch needs the per-sample attention bias).
pub fn is_padded(mask: &HostTensor) -> bool {
    mask.data.contains(&0.0)
}

/// [B, 1, 1, L]: 0 for real keys, [`MASK_LOGIT`] for padding.
pub fn key_bias(mask: &HostTensor) -> HostTensor {
    let (b, l) = (mask.shape[0], mask.shape[1]);
    HostTensor::from_fn([b, 1, 1, l], |i| {
        if mask.data[i] == 0.0 {
            MASK_LOGIT
        } else {
            0.0
        }
    })
}
