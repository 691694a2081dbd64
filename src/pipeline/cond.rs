//! What conditions a UNet takes besides its noisy input, read from its config's `cond` list
//! (psi: ["o_t", "x0"]; the ARDuP planner: ["x_t", "active_region", "x0"]; the ablation
//! planner: ["x_t", "x0"]), and their channel concatenation per clip. Below both the weight set
//! ([`super::models`], which checks each config) and the batch planner (which feeds them).

use crate::error::{Error, Result};
use crate::models::unet::UNetConfig;
use crate::tensor::HostTensor;

/// Names of the noisy input in a `cond` list (psi's is o_t, phi's x_t).
const NOISY: [&str; 2] = ["x_t", "o_t"];

/// A per-clip condition a UNet can be given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CondInput {
    /// The latent of the active-region image o.
    ActiveRegion,
    /// The latent of the current observation.
    X0,
}

/// The conditions of `cfg` in channel order (after the noisy input), checked against its
/// `in_channels`; `what` names the weights in errors.
pub fn cond_channels(cfg: &UNetConfig, what: &str) -> Result<Vec<CondInput>> {
    let bad = |m: String| Error::Invalid(format!("{what}: config field `cond`: {m}"));
    let Some((first, rest)) = cfg.cond.split_first() else {
        return Err(bad(
            "is empty; expected the noisy input first, e.g. [\"x_t\", \"x0\"]".into(),
        ));
    };
    if !NOISY.contains(&first.as_str()) {
        return Err(bad(format!(
            "must start with the noisy input (\"x_t\" or \"o_t\"), found {:?}",
            cfg.cond
        )));
    }
    let mut out = Vec::with_capacity(rest.len());
    for name in rest {
        let c = match name.as_str() {
            "active_region" => CondInput::ActiveRegion,
            "x0" => CondInput::X0,
            other => {
                return Err(bad(format!(
                    "unknown condition {other:?} (known: \"active_region\", \"x0\")"
                )))
            }
        };
        if out.contains(&c) {
            return Err(bad(format!("lists {name:?} twice")));
        }
        out.push(c);
    }
    let want = cfg.out_channels * cfg.cond.len();
    if cfg.in_channels != want {
        return Err(Error::Invalid(format!(
            "{what}: config field `in_channels` is {}, but `cond` {:?} of {}-channel latents needs {want}",
            cfg.in_channels, cfg.cond, cfg.out_channels
        )));
    }
    Ok(out)
}

/// Channel concatenation of the conditions `order` asks for, per clip: [N, sum C, h, w].
pub fn build_x_cond(
    order: &[CondInput],
    active_region: Option<&HostTensor>,
    x0: &HostTensor,
) -> Result<Option<HostTensor>> {
    let mut parts: Vec<&HostTensor> = Vec::with_capacity(order.len());
    for c in order {
        parts.push(match c {
            CondInput::X0 => x0,
            CondInput::ActiveRegion => active_region.ok_or_else(|| {
                Error::Invalid(
                    "the planner is conditioned on an active region but none was given".into(),
                )
            })?,
        });
    }
    let Some((first, rest)) = parts.split_first() else {
        return Ok(None);
    };
    let mut acc = (*first).clone();
    for p in rest {
        acc = super::concat_channels(&acc, p)?;
    }
    Ok(Some(acc))
}
