//! The UNet as a [`Denoiser`]: conditioning prepared once per graph, and classifier-free
//! guidance as one evaluation over the batch [cond; uncond] (one UNet pass per step, twice the
//! batch) instead of two passes.

use super::sampler::Denoiser;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::models::unet::{TextContext, UNet, UNetInputs};
use crate::ops::elementwise::{Binary, BinaryKind};
use crate::ops::tensor::{Concat, Slice};
use crate::tensor::{HostTensor, Tensor, TensorDesc};

/// Conditioning values of one batch (graph values in the UNet's storage dtype).
#[derive(Debug, Clone, Copy, Default)]
pub struct UNetCond {
    /// Per-clip latents [B, Cc, H, W] concatenated after every frame's noisy latent (psi: z_x0;
    /// phi: [z_active_region, z_x0]).
    pub x_cond: Option<ValueId>,
    /// Pooled text vector [B, text_emb_dim].
    pub text_emb: Option<ValueId>,
    /// Token states [B, S, text_ctx_dim] and key mask [B, S].
    pub text_tokens: Option<ValueId>,
    pub text_mask: Option<ValueId>,
}

/// The unconditional input of classifier-free guidance.
#[derive(Debug, Clone, Copy)]
pub enum Uncond {
    /// All-zero text embedding and token states (AVDC's null conditioning); the mask is kept.
    Zero,
    /// Given values, e.g. the empty-text embedding; `x_cond` is always shared with the
    /// conditional branch.
    Given(UNetCond),
}

pub struct UNetDenoiser<'a> {
    unet: &'a UNet,
    gpu: &'a Gpu,
    batch: usize,
    guided: bool,
    /// ones [N] (N = batch, or 2 batch when guided): the timestep goes in the embedding's scale.
    ones: ValueId,
    x_cond: Option<ValueId>,
    text_emb: Option<ValueId>,
    text: Option<TextContext>,
}

fn zeros_like(gpu: &Gpu, g: &mut Graph, name: &str, v: ValueId) -> Result<ValueId> {
    let t = Tensor::zeros(gpu, g.desc(v).clone())?;
    Ok(g.constant(name, t))
}

/// [a; b] along the batch axis, or `a` alone.
fn cat_batch(g: &mut Graph, name: &str, a: ValueId, b: Option<ValueId>) -> Result<ValueId> {
    match b {
        Some(b) => g.op(name, Concat { axis: 0 }, &[a, b]),
        None => Ok(a),
    }
}

impl<'a> UNetDenoiser<'a> {
    /// `batch` clips of the UNet's frames; `uncond` is needed iff the sampler is guided.
    pub fn new(
        gpu: &'a Gpu,
        unet: &'a UNet,
        g: &mut Graph,
        batch: usize,
        cond: UNetCond,
        uncond: Option<Uncond>,
    ) -> Result<Self> {
        if unet.cfg.text_ctx_dim > 0 && cond.text_tokens.is_none() {
            // Without them the attention blocks would silently skip the text prefix the
            // weights were trained with.
            return Err(Error::Invalid(format!(
                "a UNet with text_ctx_dim {} needs the instruction's token states",
                unet.cfg.text_ctx_dim
            )));
        }
        let guided = uncond.is_some();
        let n = if guided { 2 * batch } else { batch };
        let ones = g.constant(
            "timestep.ones",
            Tensor::upload(
                gpu,
                &HostTensor::from_fn([n], |_| 1.0),
                crate::tensor::DType::F32,
            )?,
        );
        let u = match uncond {
            None => None,
            Some(Uncond::Given(u)) => Some(u),
            Some(Uncond::Zero) => Some(UNetCond {
                x_cond: None,
                text_emb: cond
                    .text_emb
                    .map(|e| zeros_like(gpu, g, "uncond.text_emb", e))
                    .transpose()?,
                text_tokens: cond
                    .text_tokens
                    .map(|e| zeros_like(gpu, g, "uncond.text_tokens", e))
                    .transpose()?,
                text_mask: cond.text_mask,
            }),
        };
        let x_cond = match cond.x_cond {
            None => None,
            Some(c) => {
                let rep = repeat_frames(gpu, g, "x_cond.frames", c, unet.cfg.frames)?;
                let other = guided.then_some(rep);
                Some(cat_batch(g, "x_cond.batch", rep, other)?)
            }
        };
        let both = |g: &mut Graph,
                    name: &str,
                    c: Option<ValueId>,
                    uc: Option<ValueId>|
         -> Result<Option<ValueId>> {
            match (c, guided) {
                (None, _) => Ok(None),
                (Some(c), false) => Ok(Some(c)),
                (Some(c), true) => {
                    let uc = uc.ok_or_else(|| {
                        Error::Invalid(format!("guidance: the unconditional input lacks `{name}`"))
                    })?;
                    Ok(Some(cat_batch(g, name, c, Some(uc))?))
                }
            }
        };
        let text_emb = both(
            g,
            "text_emb.batch",
            cond.text_emb,
            u.and_then(|u| u.text_emb),
        )?;
        let tokens = both(
            g,
            "text_tokens.batch",
            cond.text_tokens,
            u.and_then(|u| u.text_tokens),
        )?;
        let mask = both(
            g,
            "text_mask.batch",
            cond.text_mask,
            u.and_then(|u| u.text_mask),
        )?;
        let text = match tokens {
            Some(t) => Some(unet.text_context(gpu, g, t, mask)?),
            None => None,
        };
        Ok(UNetDenoiser {
            unet,
            gpu,
            batch,
            guided,
            ones,
            x_cond,
            text_emb,
            text,
        })
    }
}

/// `v` [B, ...] repeated over F frames: [B, F, ...] (a broadcast add of zeros, exact).
fn repeat_frames(
    gpu: &Gpu,
    g: &mut Graph,
    name: &str,
    v: ValueId,
    frames: usize,
) -> Result<ValueId> {
    let s = g.desc(v).shape.clone();
    let mut one = vec![s[0], 1];
    one.extend(&s[1..]);
    let v1 = g.reshape(v, one)?;
    let mut zs = vec![1, frames];
    zs.extend(std::iter::repeat_n(1, s.len() - 1));
    let z = Tensor::zeros(gpu, TensorDesc::new(zs, g.desc(v).dtype))?;
    let z = g.constant(&format!("{name}.zeros"), z);
    g.op(name, Binary(BinaryKind::Add), &[v1, z])
}

impl Denoiser for UNetDenoiser<'_> {
    fn denoise(
        &self,
        g: &mut Graph,
        x: ValueId,
        t: i64,
        guided: bool,
    ) -> Result<(ValueId, Option<ValueId>)> {
        if guided != self.guided {
            return Err(Error::Invalid(format!(
                "the UNet denoiser was prepared {} guidance",
                if self.guided { "with" } else { "without" }
            )));
        }
        let xb = cat_batch(g, &format!("t{t}.x.batch"), x, guided.then_some(x))?;
        let inputs = UNetInputs {
            x: xb,
            x_cond: self.x_cond,
            t: self.ones,
            t_scale: t as f32,
            text_emb: self.text_emb,
            text: self.text,
        };
        let y = self.unet.forward(self.gpu, g, inputs, None)?;
        if !guided {
            return Ok((y, None));
        }
        let b = self.batch;
        let c = g.op(
            &format!("t{t}.cond"),
            Slice {
                axis: 0,
                start: 0,
                end: b,
            },
            &[y],
        )?;
        let u = g.op(
            &format!("t{t}.uncond"),
            Slice {
                axis: 0,
                start: b,
                end: 2 * b,
            },
            &[y],
        )?;
        Ok((c, Some(u)))
    }
}
