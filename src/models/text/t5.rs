//! T5 encoder stack (v1.0 ReLU FFN, v1.1 gated-GELU FFN), `T5Encoder` in
//! `python/ardup_ref/text.py`:
//!
//! ```text
//! x = shared[ids]
//! bias = relative_attention_bias[bucket(j - i)] from block 0, [H, L, L], reused by every block
//!        (+ MASK_LOGIT on padded keys)
//! block.i   x += o(attn(rms_norm(x)))           (no 1/sqrt(d) scaling: scale 1.0)
//!           x += wo(ffn(rms_norm(x)))            ffn = relu(wi x) | gelu_tanh(wi_0 x) * wi_1 x
//! final_layer_norm (RMS)
//! ```
//!
//! Activations are always stored in f32: T5 states grow large across blocks (the reason HF
//! keeps T5 in fp32/bf16), and f16 storage would overflow for real checkpoints. Weights may be
//! stored in any dtype the loader converts.
//!
//! Bucket indices depend only on L and are computed on the host; the gather of the learned
//! table, the permute to [H, L, L] and the mask add run on the GPU.

use std::path::Path;

use super::{check_batch, is_padded, key_bias};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::nn::{Ctx, Embedding, Loader, MatmulLinear, RmsNorm, SelfAttention, Source};
use crate::ops::elementwise::{Binary, BinaryKind, UnaryKind};
use crate::ops::tensor::Permute;
use crate::tensor::{DType, HostTensor, TensorDesc};
use crate::weights::WeightFile;

pub const ARCH: &str = "t5_encoder";
const REL_BIAS: &str = "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight";

#[derive(Debug, Clone, PartialEq)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    pub d_kv: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub relative_attention_num_buckets: usize,
    pub relative_attention_max_distance: usize,
    pub layer_norm_epsilon: f32,
    /// v1.1 (`gated-gelu`) or v1.0 (`relu`).
    pub gated: bool,
}

impl T5Config {
    pub fn from_weights(w: &WeightFile) -> Result<Self> {
        w.require_arch(&[ARCH])?;
        let c = w.config()?;
        let proj = match c.get("feed_forward_proj") {
            Some(_) => c.str("feed_forward_proj")?,
            None => "relu",
        };
        let gated = match proj {
            "gated-gelu" => true,
            "relu" => false,
            other => {
                return Err(Error::file(
                    w.path(),
                    format!(
                        "config `feed_forward_proj` {other:?}: expected \"relu\" or \"gated-gelu\""
                    ),
                ))
            }
        };
        Ok(T5Config {
            vocab_size: c.usize("vocab_size")?,
            d_model: c.usize("d_model")?,
            d_kv: c.usize("d_kv")?,
            d_ff: c.usize("d_ff")?,
            num_layers: c.usize("num_layers")?,
            num_heads: c.usize("num_heads")?,
            relative_attention_num_buckets: c.usize_or("relative_attention_num_buckets", 32)?,
            relative_attention_max_distance: c.usize_or("relative_attention_max_distance", 128)?,
            layer_norm_epsilon: c.f32_or("layer_norm_epsilon", 1e-6)?,
            gated,
        })
    }

    /// Bucket of every (query i, key j) pair, row-major [L * L].
    pub fn buckets(&self, len: usize) -> HostTensor {
        HostTensor::from_fn([len * len], |k| {
            let rel = (k % len) as i64 - (k / len) as i64;
            relative_bucket(
                rel,
                self.relative_attention_num_buckets,
                self.relative_attention_max_distance,
            ) as f32
        })
    }
}

/// Bidirectional T5 bucket of `rel = key - query`: half the buckets per sign, exact below
/// `nb / 4`, log-spaced up to `max_distance`. Computed in f32 like the PyTorch reference (the
/// boundaries `log(n / e) / log(d / e) * k` fall on integers, where the rounding decides).
pub fn relative_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let nb = num_buckets / 2;
    let sign = if rel > 0 { nb } else { 0 };
    let n = rel.unsigned_abs() as usize;
    let max_exact = nb / 2;
    if n < max_exact {
        return sign + n;
    }
    let ratio = (n.max(1) as f32 / max_exact as f32).ln();
    let span = ((max_distance as f64) / (max_exact as f64)).ln() as f32;
    let large = max_exact + (ratio / span * (nb - max_exact) as f32) as usize;
    sign + large.min(nb - 1)
}

/// T5 encoder with weights on the GPU (f32).
pub struct T5Encoder {
    pub config: T5Config,
    shared: Embedding,
    /// Block 0's relative_attention_bias [buckets, H], shared by every block.
    rel_bias: Embedding,
    blocks: Vec<T5Block>,
    final_layer_norm: RmsNorm,
}

impl std::fmt::Debug for T5Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "T5Encoder({:?})", self.config)
    }
}

/// T5DenseActDense (v1.0: relu(wi x)) or T5DenseGatedActDense (v1.1: gelu_tanh(wi_0 x) *
/// wi_1 x), then wo.
struct T5Ffn {
    name: String,
    /// wi, or wi_0 and wi_1.
    wi: Vec<MatmulLinear>,
    wo: MatmulLinear,
}

impl T5Ffn {
    fn load(l: &Loader, p: &str, c: &T5Config) -> Result<Self> {
        let (d, ff) = (c.d_model, c.d_ff);
        let names: &[&str] = if c.gated { &["wi_0", "wi_1"] } else { &["wi"] };
        let wi = names
            .iter()
            .map(|m| MatmulLinear::load(l, &format!("{p}.{m}"), d, ff, false))
            .collect::<Result<Vec<_>>>()?;
        Ok(T5Ffn {
            name: p.to_string(),
            wi,
            wo: MatmulLinear::load(l, &format!("{p}.wo"), ff, d, false)?,
        })
    }

    fn forward(&self, ctx: &mut Ctx, h: ValueId) -> Result<ValueId> {
        let up = match self.wi.as_slice() {
            [gate, lin] => {
                let gate = gate.forward(ctx, h, UnaryKind::GeluTanh)?;
                let lin = lin.forward(ctx, h, UnaryKind::Identity)?;
                let name = format!("{}.gate", self.name);
                ctx.g.op(&name, Binary(BinaryKind::Mul), &[gate, lin])?
            }
            _ => self.wi[0].forward(ctx, h, UnaryKind::Relu)?,
        };
        self.wo.forward(ctx, up, UnaryKind::Identity)
    }
}

/// T5Block of the encoder: x += o(attn(rms_norm(x))); x += ffn(rms_norm(x)).
struct T5Block {
    /// `encoder.block.{i}.layer`.
    name: String,
    norm0: RmsNorm,
    attention: SelfAttention,
    o: MatmulLinear,
    norm1: RmsNorm,
    ffn: T5Ffn,
}

impl T5Block {
    fn load(l: &Loader, c: &T5Config, i: usize) -> Result<Self> {
        let (d, inner, eps) = (c.d_model, c.num_heads * c.d_kv, c.layer_norm_epsilon);
        let p = format!("encoder.block.{i}.layer");
        let sa = format!("{p}.0.SelfAttention");
        Ok(T5Block {
            norm0: RmsNorm::load(l, &format!("{p}.0.layer_norm"), d, eps)?,
            // No 1/sqrt(d) scaling.
            attention: SelfAttention::load(
                l,
                &sa,
                ["q", "k", "v"],
                d,
                inner,
                c.num_heads,
                false,
                Some(1.0),
            )?,
            o: MatmulLinear::load(l, &format!("{sa}.o"), inner, d, false)?,
            norm1: RmsNorm::load(l, &format!("{p}.1.layer_norm"), d, eps)?,
            ffn: T5Ffn::load(l, &format!("{p}.1.DenseReluDense"), c)?,
            name: p,
        })
    }

    fn forward(
        &self,
        ctx: &mut Ctx,
        x: ValueId,
        bias: ValueId,
        dims: [usize; 2],
        per_sample: bool,
    ) -> Result<ValueId> {
        let p = &self.name;
        let h = self.norm0.forward(ctx, x)?;
        let a = self
            .attention
            .forward(ctx, h, dims, Some(bias), per_sample)?;
        let o = self.o.forward(ctx, a, UnaryKind::Identity)?;
        let x = ctx.add(&format!("{p}.0.residual"), x, o)?;
        let h = self.norm1.forward(ctx, x)?;
        let f = self.ffn.forward(ctx, h)?;
        ctx.add(&format!("{p}.1.residual"), x, f)
    }
}

impl T5Encoder {
    pub fn open(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Self> {
        Self::load(gpu, &WeightFile::open(path)?)
    }

    pub fn load(gpu: &Gpu, w: &WeightFile) -> Result<Self> {
        let config = T5Config::from_weights(w)?;
        let c = &config;
        let d = c.d_model;
        // HF T5EncoderModel files also carry `encoder.embed_tokens.weight`, tied to `shared`.
        let l =
            Loader::new(gpu, DType::F32, Source::File(w)).ignore_prefix("encoder.embed_tokens.");
        let shared = Embedding::load(&l, "shared.weight", c.vocab_size, d)?;
        let rel_bias =
            Embedding::load(&l, REL_BIAS, c.relative_attention_num_buckets, c.num_heads)?;
        let final_layer_norm =
            RmsNorm::load(&l, "encoder.final_layer_norm", d, c.layer_norm_epsilon)?;
        let blocks = (0..c.num_layers)
            .map(|i| T5Block::load(&l, c, i))
            .collect::<Result<Vec<_>>>()?;
        l.finish(ARCH)?;
        Ok(T5Encoder {
            config,
            shared,
            rel_bias,
            blocks,
            final_layer_norm,
        })
    }

    /// Graph for a [B, L] batch. Inputs: `ids` [B, L] u32, `rel_buckets` [L*L] u32 (from
    /// [`T5Config::buckets`]) and, with `padded`, `key_bias` [B, 1, 1, L] (from
    /// [`super::key_bias`]). Outputs: `hidden` [B, L, d_model], `position_bias` [H, L, L].
    pub fn build(&self, batch: usize, len: usize, padded: bool) -> Result<Graph> {
        let c = &self.config;
        let mut g = Graph::new();
        let mut ctx = Ctx::new(&mut g, None, DType::F32);
        let ids = ctx
            .g
            .input("ids", TensorDesc::new([batch, len], DType::U32));
        let buckets = ctx
            .g
            .input("rel_buckets", TensorDesc::new([len * len], DType::U32));
        let key_bias = padded.then(|| ctx.g.input("key_bias", TensorDesc::f32([batch, 1, 1, len])));
        let pos = self.position_bias(&mut ctx, buckets, len)?;
        ctx.g.output("position_bias", pos);
        let bias = match key_bias {
            Some(kb) => {
                let h = c.num_heads;
                let pos4 = ctx.g.reshape(pos, [1, h, len, len])?;
                let sum = ctx.add("attention_bias.mask", pos4, kb)?;
                ctx.g.reshape(sum, [batch * h, len, len])?
            }
            None => pos,
        };
        let x = self.shared.forward(&mut ctx, "shared", ids)?;
        let mut x = ctx.g.reshape(x, [batch * len, c.d_model])?;
        for block in &self.blocks {
            x = block.forward(&mut ctx, x, bias, [batch, len], padded)?;
        }
        let x = self.final_layer_norm.forward(&mut ctx, x)?;
        let hidden = ctx.g.reshape(x, [batch, len, c.d_model])?;
        ctx.g.output("hidden", hidden);
        Ok(g)
    }

    /// Block 0's learned bias of every bucket, as [H, L, L].
    fn position_bias(&self, ctx: &mut Ctx, buckets: ValueId, len: usize) -> Result<ValueId> {
        let g = self
            .rel_bias
            .forward(ctx, "position_bias.gather", buckets)?;
        let g = ctx.g.reshape(g, [len, len, self.config.num_heads])?;
        ctx.g.op(
            "position_bias",
            Permute {
                perm: vec![2, 0, 1],
            },
            &[g],
        )
    }

    /// Encodes a tokenised batch (ids as integer-valued f32 [B, L], mask 0/1 [B, L]); returns
    /// the final states [B, L, d_model] and the position bias [H, L, L].
    pub fn encode(
        &self,
        gpu: &Gpu,
        ids: &HostTensor,
        mask: &HostTensor,
    ) -> Result<(HostTensor, HostTensor)> {
        let (batch, len) = check_batch("t5_encoder", ids, mask)?;
        let padded = is_padded(mask);
        let exec = self.build(batch, len, padded)?.compile(gpu)?;
        exec.set_input(gpu, "ids", ids)?;
        exec.set_input(gpu, "rel_buckets", &self.config.buckets(len))?;
        if padded {
            exec.set_input(gpu, "key_bias", &key_bias(mask))?;
        }
        exec.run(gpu)?;
        let hidden = exec.output("hidden")?.download(gpu)?;
        let bias = exec.output("position_bias")?.download(gpu)?;
        Ok((hidden, bias))
    }
}
