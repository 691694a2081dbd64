//! `nn.GroupNorm` (with an optional fused SiLU).

use crate::error::Result;
use crate::graph::ValueId;
use crate::ops::norm::{GroupNorm as GroupNormOp, GroupNormMode};

use super::{Ctx, Loader, Param};

/// `nn.GroupNorm`; its gain and bias are what its [`Loader`] made of them ([`Param`]): uploaded
/// at load for [`GroupNorm::forward`] on single tensors, or kept on the host for the chunked
/// forward ([`GroupNorm::forward_chunks`], `super::chunk`), which normalises each channel chunk
/// of whole groups with its slice of them.
pub(crate) struct GroupNorm {
    pub name: String,
    pub(super) gamma: Param,
    pub(super) beta: Param,
    pub(super) groups: usize,
    pub(super) eps: f32,
}

impl GroupNorm {
    /// `prefix.weight` and `prefix.bias`, both [c].
    pub fn load(l: &Loader, prefix: &str, groups: usize, c: usize, eps: f32) -> Result<Self> {
        let param = |what: &str| {
            let key = format!("{prefix}.{what}");
            let t = l.tensor(&key, &[c])?;
            l.keep(&key, t, None)
        };
        Ok(GroupNorm {
            name: prefix.to_string(),
            gamma: param("weight")?,
            beta: param("bias")?,
            groups,
            eps,
        })
    }

    /// Statistics per image (`GroupNormMode::Image`).
    pub fn forward(&self, ctx: &mut Ctx, x: ValueId, silu: bool) -> Result<ValueId> {
        self.forward_mode(ctx, x, GroupNormMode::Image, silu)
    }

    pub fn forward_mode(
        &self,
        ctx: &mut Ctx,
        x: ValueId,
        mode: GroupNormMode,
        silu: bool,
    ) -> Result<ValueId> {
        let op = GroupNormOp::new(self.groups, self.eps)
            .with_silu(silu)
            .with_mode(mode);
        let (name, gamma, beta) = (&self.name, &self.gamma, &self.beta);
        let g = ctx.constant(&format!("{name}.weight"), gamma.device(name)?);
        let b = ctx.constant(&format!("{name}.bias"), beta.device(name)?);
        ctx.g.op(name, op, &[x, g, b])
    }
}
