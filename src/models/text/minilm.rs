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

use std::path::Path;

use super::{check_batch, is_padded, TextOutput, MASK_LOGIT};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::nn::{Ctx, Embedding, LayerNorm, Loader, MatmulLinear, RmsNorm, SelfAttention, Source};
use crate::ops::elementwise::{Binary, BinaryKind, UnaryKind};
use crate::ops::tensor::{MeanTokens, Slice};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};
use crate::weights::WeightFile;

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
}

/// MiniLM / BERT with weights on the GPU.
pub struct MiniLm {
    pub config: BertConfig,
    /// Storage dtype of weights and activations (arithmetic is f32).
    pub dtype: DType,
    embeddings: BertEmbeddings,
    layers: Vec<BertLayer>,
    /// F.normalize as an RMS norm: x / sqrt(D * mean(x^2)) = rms_norm(x) * (1 / sqrt(D)).
    l2: RmsNorm,
}

impl std::fmt::Debug for MiniLm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MiniLm({:?}, {})", self.config, self.dtype.name())
    }
}

/// BertEmbeddings: word rows plus the load-time sum of position and token-type-0 rows, then
/// LayerNorm.
struct BertEmbeddings {
    word: Embedding,
    /// [max_position_embeddings, D].
    pos_type: Tensor,
    norm: LayerNorm,
}

/// `dense` + residual, then LayerNorm (BertSelfOutput / BertOutput).
struct DenseLn {
    name: String,
    dense: MatmulLinear,
    norm: LayerNorm,
}

impl DenseLn {
    fn load(l: &Loader, prefix: &str, cin: usize, d: usize, eps: f32) -> Result<Self> {
        Ok(DenseLn {
            name: prefix.to_string(),
            dense: MatmulLinear::load(l, &format!("{prefix}.dense"), cin, d, true)?,
            norm: LayerNorm::load(l, &format!("{prefix}.LayerNorm"), d, eps)?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, x: ValueId, residual: ValueId) -> Result<ValueId> {
        let y = self.dense.forward(ctx, x, UnaryKind::Identity)?;
        let sum = ctx.g.op(
            &format!("{}.residual", self.name),
            Binary(BinaryKind::Add),
            &[y, residual],
        )?;
        self.norm.forward(ctx, sum)
    }
}

/// BertLayer (post-LN).
struct BertLayer {
    attention: SelfAttention,
    attention_output: DenseLn,
    intermediate: MatmulLinear,
    output: DenseLn,
}

impl BertLayer {
    fn load(l: &Loader, c: &BertConfig, i: usize) -> Result<Self> {
        let (d, f, eps) = (c.hidden_size, c.intermediate_size, c.layer_norm_eps);
        let p = format!("encoder.layer.{i}");
        Ok(BertLayer {
            attention: SelfAttention::load(
                l,
                &format!("{p}.attention.self"),
                ["query", "key", "value"],
                d,
                d,
                c.num_attention_heads,
                true,
                None,
            )?,
            attention_output: DenseLn::load(l, &format!("{p}.attention.output"), d, d, eps)?,
            intermediate: MatmulLinear::load(l, &format!("{p}.intermediate.dense"), d, f, true)?,
            output: DenseLn::load(l, &format!("{p}.output"), f, d, eps)?,
        })
    }

    fn forward(
        &self,
        ctx: &mut Ctx,
        x: ValueId,
        bias: Option<ValueId>,
        dims: [usize; 2],
    ) -> Result<ValueId> {
        let a = self.attention.forward(ctx, x, dims, bias, bias.is_some())?;
        let a = self.attention_output.forward(ctx, a, x)?;
        let h = self.intermediate.forward(ctx, a, UnaryKind::GeluErf)?;
        self.output.forward(ctx, h, a)
    }
}

impl MiniLm {
    pub fn open(gpu: &Gpu, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::load(gpu, &WeightFile::open(path)?, dtype)
    }

    pub fn load(gpu: &Gpu, w: &WeightFile, dtype: DType) -> Result<Self> {
        let config = BertConfig::from_weights(w)?;
        let c = &config;
        let d = c.hidden_size;
        let l = Loader::new(gpu, dtype, Source::File(w))
            .ignore_prefix("pooler.")
            .ignore_prefix("embeddings.position_ids");
        let word = Embedding::load(&l, "embeddings.word_embeddings.weight", c.vocab_size, d)?;
        let pos = l.tensor(
            "embeddings.position_embeddings.weight",
            &[c.max_position_embeddings, d],
        )?;
        let tt = l.tensor(
            "embeddings.token_type_embeddings.weight",
            &[c.type_vocab_size, d],
        )?;
        let sum = HostTensor::from_fn(pos.shape.clone(), |i| pos.data[i] + tt.data[i % d]);
        let embeddings = BertEmbeddings {
            word,
            pos_type: l.upload(POS_TYPE, &sum)?,
            norm: LayerNorm::load(&l, "embeddings.LayerNorm", d, c.layer_norm_eps)?,
        };
        let layers = (0..c.num_hidden_layers)
            .map(|i| BertLayer::load(&l, c, i))
            .collect::<Result<Vec<_>>>()?;
        let gain = HostTensor::from_fn([d], |_| 1.0 / (d as f32).sqrt());
        let l2 = RmsNorm::new(
            "pooling.normalize",
            L2_GAIN,
            l.upload(L2_GAIN, &gain)?,
            1e-30,
        );
        l.finish(ARCH)?;
        Ok(MiniLm {
            config,
            dtype,
            embeddings,
            layers,
            l2,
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
        let mut g = Graph::new();
        let mut ctx = Ctx::new(&mut g, None, self.dtype);
        let ids = ctx
            .g
            .input("ids", TensorDesc::new([batch, len], DType::U32));
        let mask = ctx
            .g
            .input("mask", TensorDesc::new([batch, len], self.dtype));
        let bias = padded.then(|| {
            let h = c.num_attention_heads;
            ctx.g.input(
                "attn_bias",
                TensorDesc::new([batch * h, len, len], self.dtype),
            )
        });
        let mut x = self.embeddings(&mut ctx, ids, [batch, len])?;
        ctx.g.output("embeddings", x);
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&mut ctx, x, bias, [batch, len])?;
            if i == 0 {
                ctx.g.output("layer.0", x);
            }
        }
        let hidden = ctx.g.reshape(x, [batch, len, c.hidden_size])?;
        let pooled = ctx.g.op("pooling.mean", MeanTokens, &[hidden, mask])?;
        let embedding = self.l2.forward(&mut ctx, pooled)?;
        ctx.g.output("hidden", hidden);
        ctx.g.output("pooled", pooled);
        ctx.g.output("embedding", embedding);
        Ok(g)
    }

    /// Rows [B*L, D] after the embedding LayerNorm.
    fn embeddings(&self, ctx: &mut Ctx, ids: ValueId, dims: [usize; 2]) -> Result<ValueId> {
        let [batch, len] = dims;
        let d = self.config.hidden_size;
        let e = &self.embeddings;
        let tok = e.word.forward(ctx, "embeddings.word", ids)?;
        let table = ctx.constant(POS_TYPE, &e.pos_type);
        let pos = ctx.g.op(
            "embeddings.position",
            Slice {
                axis: 0,
                start: 0,
                end: len,
            },
            &[table],
        )?;
        let sum = ctx
            .g
            .op("embeddings.sum", Binary(BinaryKind::Add), &[tok, pos])?;
        let rows = ctx.g.reshape(sum, [batch * len, d])?;
        e.norm.forward(ctx, rows)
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
