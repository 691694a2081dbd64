//! The text encoders' layers on token rows [B*L, D]: `nn.Linear` through a matmul,
//! `nn.LayerNorm`, T5's RMS norm, `nn.Embedding`, and multi-head self-attention with its q, k, v
//! projections (see `models::text` for the padded-batch layout).

use crate::error::Result;
use crate::graph::ValueId;
use crate::ops::attention::{Attention, AttentionInputs};
use crate::ops::elementwise::UnaryKind;
use crate::ops::matmul::{Matmul, MatmulInputs};
use crate::ops::norm::{LayerNorm as LayerNormOp, RmsNorm as RmsNormOp};
use crate::ops::tensor::{EmbeddingGather, Permute};
use crate::tensor::Tensor;

use super::{Ctx, Loader};

/// nn.Linear [out, in] as a matmul of rows x [M, in] -> [M, out] (PyTorch's layout, `trans_b`);
/// the node is named by the state_dict prefix.
pub(crate) struct MatmulLinear {
    pub name: String,
    w: Tensor,
    b: Option<Tensor>,
}

impl MatmulLinear {
    /// `prefix.weight` [cout, cin] and, with `bias`, `prefix.bias` [cout].
    pub fn load(l: &Loader, prefix: &str, cin: usize, cout: usize, bias: bool) -> Result<Self> {
        let w = l.param(&format!("{prefix}.weight"), &[cout, cin])?;
        let b = match bias {
            true => Some(l.param(&format!("{prefix}.bias"), &[cout])?),
            false => None,
        };
        Ok(MatmulLinear {
            name: prefix.to_string(),
            w,
            b,
        })
    }

    /// Rows x [M, in] -> [M, out] with a fused activation.
    pub fn forward(&self, ctx: &mut Ctx, x: ValueId, act: UnaryKind) -> Result<ValueId> {
        let w = ctx.constant(&format!("{}.weight", self.name), &self.w);
        let bias = self
            .b
            .as_ref()
            .map(|b| ctx.constant(&format!("{}.bias", self.name), b));
        let op = Matmul {
            trans_b: true,
            ..Matmul::default()
        }
        .with_act(act);
        let (op, inputs) = op.with_inputs(MatmulInputs { a: x, b: w, bias });
        ctx.g.op(&self.name, op, &inputs)
    }
}

/// nn.LayerNorm over the last dim with `prefix.weight` and `prefix.bias` [d].
pub(crate) struct LayerNorm {
    pub name: String,
    gamma: Tensor,
    beta: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(l: &Loader, prefix: &str, d: usize, eps: f32) -> Result<Self> {
        Ok(LayerNorm {
            name: prefix.to_string(),
            gamma: l.param(&format!("{prefix}.weight"), &[d])?,
            beta: l.param(&format!("{prefix}.bias"), &[d])?,
            eps,
        })
    }

    pub fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        let g = ctx.constant(&format!("{}.weight", self.name), &self.gamma);
        let b = ctx.constant(&format!("{}.bias", self.name), &self.beta);
        ctx.g.op(&self.name, LayerNormOp::new(self.eps), &[x, g, b])
    }
}

/// RMS norm over the last dim (T5LayerNorm): x * rsqrt(mean(x^2) + eps) * w.
pub(crate) struct RmsNorm {
    pub name: String,
    /// Name of the gain constant.
    key: String,
    w: Tensor,
    eps: f32,
}

impl RmsNorm {
    /// `prefix.weight` [d].
    pub fn load(l: &Loader, prefix: &str, d: usize, eps: f32) -> Result<Self> {
        let key = format!("{prefix}.weight");
        let w = l.param(&key, &[d])?;
        Ok(Self::new(prefix, &key, w, eps))
    }

    /// A norm named `name` over a gain `w` made by the model (constant `key`).
    pub fn new(name: &str, key: &str, w: Tensor, eps: f32) -> Self {
        RmsNorm {
            name: name.to_string(),
            key: key.to_string(),
            w,
            eps,
        }
    }

    pub fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        let w = ctx.constant(&self.key, &self.w);
        ctx.g.op(&self.name, RmsNormOp::new(self.eps), &[x, w])
    }
}

/// nn.Embedding: a table [n, d] gathered at integer ids.
pub(crate) struct Embedding {
    /// The table's state_dict key (the constant's name).
    pub key: String,
    table: Tensor,
}

impl Embedding {
    /// `key` [n, d].
    pub fn load(l: &Loader, key: &str, n: usize, d: usize) -> Result<Self> {
        Ok(Embedding {
            key: key.to_string(),
            table: l.param(key, &[n, d])?,
        })
    }

    /// Rows of the table at `ids` (u32, any shape S) -> [S..., d]; the node is `name`.
    pub fn forward(&self, ctx: &mut Ctx, name: &str, ids: ValueId) -> Result<ValueId> {
        let t = ctx.constant(&self.key, &self.table);
        ctx.g.op(name, EmbeddingGather, &[ids, t])
    }
}

/// Multi-head self-attention of token rows with its q, k, v projections (the output
/// projection is the model's: BERT fuses it with the residual and LayerNorm); the attention
/// node is named by the prefix.
pub(crate) struct SelfAttention {
    pub name: String,
    qkv: [MatmulLinear; 3],
    heads: usize,
    /// Width of q, k, v (heads * head dim).
    inner: usize,
    /// None: 1/sqrt(head dim).
    scale: Option<f32>,
}

impl SelfAttention {
    /// `prefix.{names[0..3]}` projections d -> inner, with or without biases.
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        l: &Loader,
        prefix: &str,
        names: [&str; 3],
        d: usize,
        inner: usize,
        heads: usize,
        bias: bool,
        scale: Option<f32>,
    ) -> Result<Self> {
        let [q, k, v] =
            names.map(|m| MatmulLinear::load(l, &format!("{prefix}.{m}"), d, inner, bias));
        Ok(SelfAttention {
            name: prefix.to_string(),
            qkv: [q?, k?, v?],
            heads,
            inner,
            scale,
        })
    }

    /// Rows x [B*L, D] of `dims` = [B, L] -> [B*L, inner]. `bias` is [H, L, L] (shared by the
    /// batch) or, with `per_sample`, [B*H, L, L] (see `models::text`).
    pub fn forward(
        &self,
        ctx: &mut Ctx,
        x: ValueId,
        dims: [usize; 2],
        bias: Option<ValueId>,
        per_sample: bool,
    ) -> Result<ValueId> {
        let mut qkv = [x; 3];
        for (slot, lin) in qkv.iter_mut().zip(&self.qkv) {
            *slot = lin.forward(ctx, x, UnaryKind::Identity)?;
        }
        let ([b, l], heads, c) = (dims, self.heads, self.inner);
        let name = &self.name;
        let mut op = Attention::tokens(if per_sample { b * heads } else { heads });
        if let Some(s) = self.scale {
            op = op.scale(s);
        }
        let mut views = qkv;
        for (view, part) in views.iter_mut().zip(["q", "k", "v"]) {
            let x = ctx.g.reshape(*view, [b, l, c])?;
            *view = if per_sample && b > 1 {
                sample_major_heads(ctx, &format!("{name}.{part}"), x, [b, l, c])?
            } else {
                x
            };
        }
        let [q, k, v] = views;
        let (op, inputs) = op.with_inputs(AttentionInputs {
            bias,
            ..AttentionInputs::separate(q, k, v)
        })?;
        let out = ctx.g.op(name, op, &inputs)?;
        let out = if per_sample && b > 1 {
            let lbc = ctx.g.reshape(out, [l, b, c])?;
            ctx.g.op(
                &format!("{name}.unpermute"),
                Permute {
                    perm: vec![1, 0, 2],
                },
                &[lbc],
            )?
        } else {
            out
        };
        ctx.g.reshape(out, [b * l, c])
    }
}

/// [B, L, C] -> [1, L, B*C]: one sequence whose heads are the batch's heads, sample-major.
fn sample_major_heads(ctx: &mut Ctx, name: &str, x: ValueId, dims: [usize; 3]) -> Result<ValueId> {
    let [b, l, c] = dims;
    let p = ctx.g.op(
        &format!("{name}.permute"),
        Permute {
            perm: vec![1, 0, 2],
        },
        &[x],
    )?;
    ctx.g.reshape(p, [1, l, b * c])
}
