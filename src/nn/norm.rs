//! `nn.GroupNorm` (with an optional fused SiLU).

use crate::error::Result;
use crate::graph::ValueId;
use crate::ops::norm::{GroupNorm as GroupNormOp, GroupNormMode};
use crate::tensor::Tensor;

use super::{Ctx, Loader};

pub(crate) struct GroupNorm {
    pub name: String,
    gamma: Tensor,
    beta: Tensor,
    groups: usize,
    eps: f32,
}

impl GroupNorm {
    /// `prefix.weight` and `prefix.bias`, both [c].
    pub fn load(l: &Loader, prefix: &str, groups: usize, c: usize, eps: f32) -> Result<Self> {
        Ok(GroupNorm {
            name: prefix.to_string(),
            gamma: l.param(&format!("{prefix}.weight"), &[c])?,
            beta: l.param(&format!("{prefix}.bias"), &[c])?,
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
        let g = ctx.constant(&format!("{}.weight", self.name), &self.gamma);
        let b = ctx.constant(&format!("{}.bias", self.name), &self.beta);
        ctx.g.op(&self.name, op, &[x, g, b])
    }
}
