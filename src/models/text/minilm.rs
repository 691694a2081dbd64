//! BERT encoder with sentence-transformers mean pooling (all-MiniLM-L6-v2), `BertEncoder` in
//! `python/ardup_ref/text.py`:
//!
//! ```text
//! embeddings  LayerNorm(word[ids] + position[0..L] + token_type[0])
//! layer.i     a = LayerNorm(attention.output.dense(self_attn(x)) + x)        (post-LN)
//!             x = LayerNorm(output.dense(gelu_erf(intermediate.dense(a))) + a)
//! pooled      sum(x * mask) / max(sum(mask), 1e-9);  embedding = pooled / |pooled|
//! ```
//!
//! Token type ids are always 0 (single-sentence inputs), so position and token-type rows are
//! summed once at load into one table.

use std::collections::HashMap;
use std::path::Path;

use super::{check_batch, is_padded, Builder, TextOutput, MASK_LOGIT};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::models::weights::{WeightFile, WeightSpec};
use crate::ops::elementwise::{Binary, BinaryKind, UnaryKind};
use crate::ops::norm::{LayerNorm, RmsNorm};
use crate::ops::tensor::{EmbeddingGather, MeanTokens, Slice};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

pub const ARCH: &str = "bert";
/// Name of the load-time sum of position and token-type-0 embeddings.
const POS_TYPE: &str = "embeddings.position_plus_type";
const L2_GAIN: &str = "pooling.l2_gain";

#[derive(Debug, Clone, PartialEq)]
pub struct BertConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub max_position_embeddings: usize,
    pub type_vocab_size: usize,
    pub layer_norm_eps: f32,
}

impl BertConfig {
    pub fn from_weights(w: &WeightFile) -> Result<Self> {
        w.require_arch(&[ARCH])?;
        let c = w.config()?;
        let cfg = BertConfig {
            vocab_size: c.usize("vocab_size")?,
            hidden_size: c.usize("hidden_size")?,
            num_hidden_layers: c.usize("num_hidden_layers")?,
            num_attention_heads: c.usize("num_attention_heads")?,
            intermediate_size: c.usize("intermediate_size")?,
            max_position_embeddings: c.usize_or("max_position_embeddings", 512)?,
            type_vocab_size: c.usize_or("type_vocab_size", 2)?,
            layer_norm_eps: c.f32_or("layer_norm_eps", 1e-12)?,
        };
        let heads = cfg.num_attention_heads;
        if heads == 0 || !cfg.hidden_size.is_multiple_of(heads) {
            return Err(Error::file(
                w.path(),
                format!(
                    "config: hidden_size {} not divisible by {heads} heads",
                    cfg.hidden_size
                ),
            ));
        }
        Ok(cfg)
    }

    pub fn spec(&self) -> WeightSpec {
        let (d, f) = (self.hidden_size, self.intermediate_size);
        let mut s = WeightSpec::new();
        s.add("embeddings.word_embeddings.weight", [self.vocab_size, d])
            .add(
                "embeddings.position_embeddings.weight",
                [self.max_position_embeddings, d],
            )
            .add(
                "embeddings.token_type_embeddings.weight",
                [self.type_vocab_size, d],
            )
            .norm("embeddings.LayerNorm", d)
            .ignore_prefix("pooler.")
            .ignore_prefix("embeddings.position_ids");
        for i in 0..self.num_hidden_layers {
            let p = format!("encoder.layer.{i}");
            for m in ["query", "key", "value"] {
                s.linear(&format!("{p}.attention.self.{m}"), d, d, true);
            }
            s.linear(&format!("{p}.attention.output.dense"), d, d, true)
                .norm(&format!("{p}.attention.output.LayerNorm"), d)
                .linear(&format!("{p}.intermediate.dense"), f, d, true)
                .linear(&format!("{p}.output.dense"), d, f, true)
                .norm(&format!("{p}.output.LayerNorm"), d);
        }
        s
    }
}

/// MiniLM / BERT with weights on the GPU.
pub struct MiniLm {
    pub config: BertConfig,
    /// Storage dtype of weights and activations (arithmetic is f32).
    pub dtype: DType,
    params: HashMap<String, Tensor>,
}

impl std::fmt::Debug for MiniLm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MiniLm({:?}, {})", self.config, self.dtype.name())
    }
}

impl MiniLm {
    pub fn open(gpu: &Gpu, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::load(gpu, &WeightFile::open(path)?, dtype)
    }

    pub fn load(gpu: &Gpu, w: &WeightFile, dtype: DType) -> Result<Self> {
        let config = BertConfig::from_weights(w)?;
        let spec = config.spec();
        w.check(&spec)?;
        let mut params = HashMap::new();
        for key in spec.keys().filter(|k| !k.contains("position_embeddings")) {
            params.insert(key.to_string(), w.upload(gpu, key, dtype)?);
        }
        let pos = w.tensor("embeddings.position_embeddings.weight")?;
        let tt = w.tensor("embeddings.token_type_embeddings.weight")?;
        let d = config.hidden_size;
        let sum = HostTensor::from_fn(pos.shape.clone(), |i| pos.data[i] + tt.data[i % d]);
        params.insert(POS_TYPE.into(), w.upload_host(gpu, POS_TYPE, &sum, dtype)?);
        // F.normalize as an RMS norm: x / sqrt(D * mean(x^2)) = rms_norm(x) * (1 / sqrt(D)).
        let gain = HostTensor::from_fn([d], |_| 1.0 / (d as f32).sqrt());
        params.insert(L2_GAIN.into(), w.upload_host(gpu, L2_GAIN, &gain, dtype)?);
        Ok(MiniLm {
            config,
            dtype,
            params,
        })
    }

    /// Graph for a [B, L] batch. Inputs: `ids` [B, L] u32, `mask` [B, L] and, with `padded`,
    /// `attn_bias` [B*H, L, L] (from [`attention_bias`]). Outputs: `hidden` [B, L, D], `pooled`
    /// and `embedding` [B, D], and the inner states `embeddings` and `layer.0` [B, L, D].
    pub fn build(&self, batch: usize, len: usize, padded: bool) -> Result<Graph> {
        let c = &self.config;
        if len > c.max_position_embeddings {
            return Err(Error::shape(
                "bert",
                format!(
                    "{len} tokens exceed max_position_embeddings {}",
                    c.max_position_embeddings
                ),
            ));
        }
        let mut b = Builder {
            g: Graph::new(),
            params: &self.params,
        };
        let ids = b.g.input("ids", TensorDesc::new([batch, len], DType::U32));
        let mask = b.g.input("mask", TensorDesc::new([batch, len], self.dtype));
        let bias = padded.then(|| {
            let h = c.num_attention_heads;
            b.g.input(
                "attn_bias",
                TensorDesc::new([batch * h, len, len], self.dtype),
            )
        });
        let mut x = self.embeddings(&mut b, ids, [batch, len])?;
        b.g.output("embeddings", x);
        for i in 0..c.num_hidden_layers {
            x = self.layer(&mut b, i, x, bias, [batch, len])?;
            if i == 0 {
                b.g.output("layer.0", x);
            }
        }
        let hidden = b.g.reshape(x, [batch, len, c.hidden_size])?;
        let pooled = b.g.op("pooling.mean", MeanTokens, &[hidden, mask])?;
        let gain = b.param(L2_GAIN)?;
        let embedding =
            b.g.op("pooling.normalize", RmsNorm::new(1e-30), &[pooled, gain])?;
        b.g.output("hidden", hidden);
        b.g.output("pooled", pooled);
        b.g.output("embedding", embedding);
        Ok(b.g)
    }

    /// Rows [B*L, D] after the embedding LayerNorm.
    fn embeddings(&self, b: &mut Builder, ids: ValueId, dims: [usize; 2]) -> Result<ValueId> {
        let [batch, len] = dims;
        let d = self.config.hidden_size;
        let words = b.param("embeddings.word_embeddings.weight")?;
        let tok = b.g.op("embeddings.word", EmbeddingGather, &[ids, words])?;
        let table = b.param(POS_TYPE)?;
        let pos = b.g.op(
            "embeddings.position",
            Slice {
                axis: 0,
                start: 0,
                end: len,
            },
            &[table],
        )?;
        let sum =
            b.g.op("embeddings.sum", Binary(BinaryKind::Add), &[tok, pos])?;
        let rows = b.g.reshape(sum, [batch * len, d])?;
        self.layer_norm(b, "embeddings.LayerNorm", rows)
    }

    fn layer_norm(&self, b: &mut Builder, prefix: &str, x: ValueId) -> Result<ValueId> {
        let gamma = b.param(&format!("{prefix}.weight"))?;
        let beta = b.param(&format!("{prefix}.bias"))?;
        b.g.op(
            prefix,
            LayerNorm::new(self.config.layer_norm_eps),
            &[x, gamma, beta],
        )
    }

    /// `dense` on x, + residual, then LayerNorm (BertSelfOutput / BertOutput).
    fn dense_ln(
        &self,
        b: &mut Builder,
        prefix: &str,
        x: ValueId,
        residual: ValueId,
    ) -> Result<ValueId> {
        let y = b.linear(&format!("{prefix}.dense"), x, true, UnaryKind::Identity)?;
        let sum = b.g.op(
            &format!("{prefix}.residual"),
            Binary(BinaryKind::Add),
            &[y, residual],
        )?;
        self.layer_norm(b, &format!("{prefix}.LayerNorm"), sum)
    }

    fn layer(
        &self,
        b: &mut Builder,
        i: usize,
        x: ValueId,
        bias: Option<ValueId>,
        dims: [usize; 2],
    ) -> Result<ValueId> {
        let c = &self.config;
        let p = format!("encoder.layer.{i}");
        let sa = format!("{p}.attention.self");
        let mut qkv = [x; 3];
        for (slot, m) in qkv.iter_mut().zip(["query", "key", "value"]) {
            *slot = b.linear(&format!("{sa}.{m}"), x, true, UnaryKind::Identity)?;
        }
        let dims4 = [dims[0], dims[1], c.num_attention_heads, c.hidden_size];
        let a = b.attention(&sa, qkv, dims4, None, bias, bias.is_some())?;
        let a = self.dense_ln(b, &format!("{p}.attention.output"), a, x)?;
        let h = b.linear(
            &format!("{p}.intermediate.dense"),
            a,
            true,
            UnaryKind::GeluErf,
        )?;
        self.dense_ln(b, &format!("{p}.output"), h, a)
    }

    /// Encodes a tokenised batch (ids as integer-valued f32 [B, L], mask 0/1 [B, L]).
    pub fn encode(&self, gpu: &Gpu, ids: &HostTensor, mask: &HostTensor) -> Result<TextOutput> {
        let (batch, len) = check_batch("bert", ids, mask)?;
        let padded = is_padded(mask);
        let exec = self.build(batch, len, padded)?.compile(gpu)?;
        exec.set_input(gpu, "ids", ids)?;
        exec.set_input(gpu, "mask", mask)?;
        if padded {
            let bias = attention_bias(mask, self.config.num_attention_heads);
            exec.set_input(gpu, "attn_bias", &bias)?;
        }
        exec.run(gpu)?;
        let get = |name: &str| exec.output(name)?.download(gpu);
        Ok(TextOutput {
            hidden: get("hidden")?,
            mask: mask.clone(),
            pooled: Some(get("pooled")?),
            embedding: Some(get("embedding")?),
        })
    }
}

/// Per-sample key padding bias [B*H, L, L]: row (b*H + h, i) holds [`MASK_LOGIT`] at the
/// padded keys of sample b and 0 elsewhere.
pub fn attention_bias(mask: &HostTensor, heads: usize) -> HostTensor {
    let (b, l) = (mask.shape[0], mask.shape[1]);
    HostTensor::from_fn([b * heads, l, l], |i| {
        let (bh, j) = (i / (l * l), i % l);
        if mask.data[(bh / heads) * l + j] == 0.0 {
            MASK_LOGIT
        } else {
            0.0
        }
    })
}
