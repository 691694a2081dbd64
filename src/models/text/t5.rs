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

use std::collections::HashMap;
use std::path::Path;

use super::{check_batch, is_padded, key_bias, Builder};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::models::weights::{WeightFile, WeightSpec};
use crate::ops::elementwise::{Binary, BinaryKind, UnaryKind};
use crate::ops::norm::RmsNorm;
use crate::ops::tensor::{EmbeddingGather, Permute};
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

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

    pub fn spec(&self) -> WeightSpec {
        let (d, inner, ff) = (self.d_model, self.num_heads * self.d_kv, self.d_ff);
        let mut s = WeightSpec::new();
        s.add("shared.weight", [self.vocab_size, d])
            .add(
                REL_BIAS,
                [self.relative_attention_num_buckets, self.num_heads],
            )
            .add("encoder.final_layer_norm.weight", [d])
            // HF T5EncoderModel files also carry `encoder.embed_tokens.weight`, tied to `shared`.
            .ignore_prefix("encoder.embed_tokens.");
        for i in 0..self.num_layers {
            let p = format!("encoder.block.{i}.layer");
            for m in ["q", "k", "v"] {
                s.linear(&format!("{p}.0.SelfAttention.{m}"), inner, d, false);
            }
            s.linear(&format!("{p}.0.SelfAttention.o"), d, inner, false)
                .add(format!("{p}.0.layer_norm.weight"), [d])
                .add(format!("{p}.1.layer_norm.weight"), [d]);
            let ffn = format!("{p}.1.DenseReluDense");
            if self.gated {
                s.linear(&format!("{ffn}.wi_0"), ff, d, false).linear(
                    &format!("{ffn}.wi_1"),
                    ff,
                    d,
                    false,
                );
            } else {
                s.linear(&format!("{ffn}.wi"), ff, d, false);
            }
            s.linear(&format!("{ffn}.wo"), d, ff, false);
        }
        s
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
    params: HashMap<String, Tensor>,
}

impl std::fmt::Debug for T5Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "T5Encoder({:?})", self.config)
    }
}

impl T5Encoder {
    pub fn open(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Self> {
        Self::load(gpu, &WeightFile::open(path)?)
    }

    pub fn load(gpu: &Gpu, w: &WeightFile) -> Result<Self> {
        let config = T5Config::from_weights(w)?;
        let spec = config.spec();
        w.check(&spec)?;
        let mut params = HashMap::new();
        for key in spec.keys() {
            params.insert(key.to_string(), w.upload(gpu, key, DType::F32)?);
        }
        Ok(T5Encoder { config, params })
    }

    /// Graph for a [B, L] batch. Inputs: `ids` [B, L] u32, `rel_buckets` [L*L] u32 (from
    /// [`T5Config::buckets`]) and, with `padded`, `key_bias` [B, 1, 1, L] (from
    /// [`super::key_bias`]). Outputs: `hidden` [B, L, d_model], `position_bias` [H, L, L].
    pub fn build(&self, batch: usize, len: usize, padded: bool) -> Result<Graph> {
        let c = &self.config;
        let mut b = Builder {
            g: Graph::new(),
            params: &self.params,
        };
        let ids = b.g.input("ids", TensorDesc::new([batch, len], DType::U32));
        let buckets =
            b.g.input("rel_buckets", TensorDesc::new([len * len], DType::U32));
        let key_bias = padded.then(|| b.g.input("key_bias", TensorDesc::f32([batch, 1, 1, len])));
        let pos = self.position_bias(&mut b, buckets, len)?;
        b.g.output("position_bias", pos);
        let bias = match key_bias {
            Some(kb) => {
                let h = c.num_heads;
                let pos4 = b.g.reshape(pos, [1, h, len, len])?;
                let sum =
                    b.g.op("attention_bias.mask", Binary(BinaryKind::Add), &[pos4, kb])?;
                b.g.reshape(sum, [batch * h, len, len])?
            }
            None => pos,
        };
        let shared = b.param("shared.weight")?;
        let x = b.g.op("shared", EmbeddingGather, &[ids, shared])?;
        let mut x = b.g.reshape(x, [batch * len, c.d_model])?;
        for i in 0..c.num_layers {
            x = self.block(&mut b, i, x, bias, [batch, len], padded)?;
        }
        let x = self.rms_norm(&mut b, "encoder.final_layer_norm", x)?;
        let hidden = b.g.reshape(x, [batch, len, c.d_model])?;
        b.g.output("hidden", hidden);
        Ok(b.g)
    }

    /// Block 0's learned bias of every bucket, as [H, L, L].
    fn position_bias(&self, b: &mut Builder, buckets: ValueId, len: usize) -> Result<ValueId> {
        let table = b.param(REL_BIAS)?;
        let g =
            b.g.op("position_bias.gather", EmbeddingGather, &[buckets, table])?;
        let g = b.g.reshape(g, [len, len, self.config.num_heads])?;
        b.g.op(
            "position_bias",
            Permute {
                perm: vec![2, 0, 1],
            },
            &[g],
        )
    }

    fn rms_norm(&self, b: &mut Builder, prefix: &str, x: ValueId) -> Result<ValueId> {
        let w = b.param(&format!("{prefix}.weight"))?;
        b.g.op(
            prefix,
            RmsNorm::new(self.config.layer_norm_epsilon),
            &[x, w],
        )
    }

    fn add(b: &mut Builder, name: &str, x: ValueId, y: ValueId) -> Result<ValueId> {
        b.g.op(name, Binary(BinaryKind::Add), &[x, y])
    }

    fn block(
        &self,
        b: &mut Builder,
        i: usize,
        x: ValueId,
        bias: ValueId,
        dims: [usize; 2],
        per_sample: bool,
    ) -> Result<ValueId> {
        let c = &self.config;
        let p = format!("encoder.block.{i}.layer");
        let h = self.rms_norm(b, &format!("{p}.0.layer_norm"), x)?;
        let sa = format!("{p}.0.SelfAttention");
        let mut qkv = [h; 3];
        for (slot, m) in qkv.iter_mut().zip(["q", "k", "v"]) {
            *slot = b.linear(&format!("{sa}.{m}"), h, false, UnaryKind::Identity)?;
        }
        let dims4 = [dims[0], dims[1], c.num_heads, c.num_heads * c.d_kv];
        let a = b.attention(&sa, qkv, dims4, Some(1.0), Some(bias), per_sample)?;
        let o = b.linear(&format!("{sa}.o"), a, false, UnaryKind::Identity)?;
        let x = Self::add(b, &format!("{p}.0.residual"), x, o)?;
        let h = self.rms_norm(b, &format!("{p}.1.layer_norm"), x)?;
        let f = self.ffn(b, &format!("{p}.1.DenseReluDense"), h)?;
        Self::add(b, &format!("{p}.1.residual"), x, f)
    }

    fn ffn(&self, b: &mut Builder, p: &str, h: ValueId) -> Result<ValueId> {
        let up = if self.config.gated {
            let gate = b.linear(&format!("{p}.wi_0"), h, false, UnaryKind::GeluTanh)?;
            let lin = b.linear(&format!("{p}.wi_1"), h, false, UnaryKind::Identity)?;
            b.g.op(&format!("{p}.gate"), Binary(BinaryKind::Mul), &[gate, lin])?
        } else {
            b.linear(&format!("{p}.wi"), h, false, UnaryKind::Relu)?
        };
        b.linear(&format!("{p}.wo"), up, false, UnaryKind::Identity)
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
