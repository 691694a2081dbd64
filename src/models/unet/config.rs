//! `UNetConfig` as `python/ardup_ref/unet.py` writes it into the weight file's metadata.

use serde_json::Value;

use crate::error::{Error, Result};
use crate::ops::attention::QkvOrder;
use crate::ops::sampler::Objective;

/// Architecture and diffusion settings of one UNet; field names and defaults are the Python
/// dataclass's, so a config that omits a field means the same thing on both sides.
#[derive(Debug, Clone, PartialEq)]
pub struct UNetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub model_channels: usize,
    pub channel_mult: Vec<usize>,
    pub num_res_blocks: usize,
    /// Downsample factors (1, 2, 4, ...) whose levels get attention.
    pub attention_ds: Vec<usize>,
    pub num_head_channels: usize,
    pub attention_order: QkvOrder,
    pub scale_shift_norm: bool,
    pub temporal_conv: bool,
    pub temporal_attention: bool,
    pub frames: usize,
    pub norm_groups: usize,
    pub norm_eps: f32,
    /// Width of the pooled text vector added to the embedding; 0 = off.
    pub text_emb_dim: usize,
    /// Width of the text token states used as a key/value prefix; 0 = off.
    pub text_ctx_dim: usize,
    pub cond: Vec<String>,
    pub objective: Objective,
    /// "linear" or "cosine".
    pub schedule: String,
    pub timesteps: usize,
    pub latent_channels: usize,
}

impl Default for UNetConfig {
    fn default() -> Self {
        UNetConfig {
            in_channels: 12,
            out_channels: 4,
            model_channels: 32,
            channel_mult: vec![1, 2, 2],
            num_res_blocks: 1,
            attention_ds: vec![2, 4],
            num_head_channels: 32,
            attention_order: QkvOrder::Legacy,
            scale_shift_norm: false,
            temporal_conv: true,
            temporal_attention: false,
            frames: 6,
            norm_groups: 32,
            norm_eps: 1e-5,
            text_emb_dim: 0,
            text_ctx_dim: 0,
            cond: vec!["x_t".into(), "active_region".into(), "x0".into()],
            objective: Objective::V,
            schedule: "cosine".into(),
            timesteps: 100,
            latent_channels: 4,
        }
    }
}

fn bad(field: &str, want: &str, found: &Value) -> Error {
    Error::Invalid(format!(
        "unet config: `{field}` must be {want}, found {found}"
    ))
}

fn get_usize(v: &Value, field: &str, default: usize) -> Result<usize> {
    match v.get(field) {
        None => Ok(default),
        Some(x) => x
            .as_u64()
            .map(|n| n as usize)
            .ok_or_else(|| bad(field, "a non-negative integer", x)),
    }
}

fn get_bool(v: &Value, field: &str, default: bool) -> Result<bool> {
    match v.get(field) {
        None => Ok(default),
        Some(x) => x.as_bool().ok_or_else(|| bad(field, "a boolean", x)),
    }
}

fn get_str(v: &Value, field: &str, default: &str) -> Result<String> {
    match v.get(field) {
        None => Ok(default.to_string()),
        Some(x) => x
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| bad(field, "a string", x)),
    }
}

fn get_list(v: &Value, field: &str, default: &[usize]) -> Result<Vec<usize>> {
    match v.get(field) {
        None => Ok(default.to_vec()),
        Some(x) => x
            .as_array()
            .and_then(|a| {
                a.iter()
                    .map(|e| e.as_u64().map(|n| n as usize))
                    .collect::<Option<Vec<_>>>()
            })
            .ok_or_else(|| bad(field, "a list of non-negative integers", x)),
    }
}

impl UNetConfig {
    /// Parses the metadata `config` object; missing fields take the Python defaults.
    pub fn from_json(v: &Value) -> Result<Self> {
        if !v.is_object() {
            return Err(Error::Invalid(format!(
                "unet config must be a JSON object, found {v}"
            )));
        }
        let d = UNetConfig::default();
        let order = match get_str(v, "attention_order", "legacy")?.as_str() {
            "legacy" => QkvOrder::Legacy,
            "new" => QkvOrder::New,
            other => {
                return Err(bad(
                    "attention_order",
                    "\"legacy\" or \"new\"",
                    &other.into(),
                ))
            }
        };
        let objective = match get_str(v, "objective", "v")?.as_str() {
            "v" => Objective::V,
            "eps" => Objective::Eps,
            other => return Err(bad("objective", "\"v\" or \"eps\"", &other.into())),
        };
        let cond = match v.get("cond") {
            None => d.cond.clone(),
            Some(x) => x
                .as_array()
                .and_then(|a| {
                    a.iter()
                        .map(|e| e.as_str().map(str::to_string))
                        .collect::<Option<Vec<_>>>()
                })
                .ok_or_else(|| bad("cond", "a list of strings", x))?,
        };
        let norm_eps = match v.get("norm_eps") {
            None => d.norm_eps,
            Some(x) => x.as_f64().ok_or_else(|| bad("norm_eps", "a number", x))? as f32,
        };
        let cfg = UNetConfig {
            in_channels: get_usize(v, "in_channels", d.in_channels)?,
            out_channels: get_usize(v, "out_channels", d.out_channels)?,
            model_channels: get_usize(v, "model_channels", d.model_channels)?,
            channel_mult: get_list(v, "channel_mult", &d.channel_mult)?,
            num_res_blocks: get_usize(v, "num_res_blocks", d.num_res_blocks)?,
            attention_ds: get_list(v, "attention_ds", &d.attention_ds)?,
            num_head_channels: get_usize(v, "num_head_channels", d.num_head_channels)?,
            attention_order: order,
            scale_shift_norm: get_bool(v, "scale_shift_norm", d.scale_shift_norm)?,
            temporal_conv: get_bool(v, "temporal_conv", d.temporal_conv)?,
            temporal_attention: get_bool(v, "temporal_attention", d.temporal_attention)?,
            frames: get_usize(v, "frames", d.frames)?,
            norm_groups: get_usize(v, "norm_groups", d.norm_groups)?,
            norm_eps,
            text_emb_dim: get_usize(v, "text_emb_dim", d.text_emb_dim)?,
            text_ctx_dim: get_usize(v, "text_ctx_dim", d.text_ctx_dim)?,
            cond,
            objective,
            schedule: get_str(v, "schedule", &d.schedule)?,
            timesteps: get_usize(v, "timesteps", d.timesteps)?,
            latent_channels: get_usize(v, "latent_channels", d.latent_channels)?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Rejects configs the network cannot be built from, naming the field.
    pub fn validate(&self) -> Result<()> {
        let fail = |m: String| Err(Error::Invalid(format!("unet config: {m}")));
        if self.channel_mult.is_empty() || self.channel_mult.contains(&0) {
            return fail(format!(
                "channel_mult must be non-empty and positive, found {:?}",
                self.channel_mult
            ));
        }
        if self.model_channels == 0 || self.in_channels == 0 || self.out_channels == 0 {
            return fail("model_channels, in_channels and out_channels must be positive".into());
        }
        if self.norm_groups == 0 || self.num_head_channels == 0 || self.frames == 0 {
            return fail("norm_groups, num_head_channels and frames must be positive".into());
        }
        for &m in &self.channel_mult {
            let ch = m * self.model_channels;
            if !ch.is_multiple_of(self.norm_groups) || !ch.is_multiple_of(self.num_head_channels) {
                return fail(format!(
                    "width {ch} (model_channels {} x mult {m}) must be divisible by norm_groups {} and num_head_channels {}",
                    self.model_channels, self.norm_groups, self.num_head_channels
                ));
            }
        }
        if !matches!(self.schedule.as_str(), "linear" | "cosine") {
            return fail(format!(
                "schedule must be \"linear\" or \"cosine\", found {:?}",
                self.schedule
            ));
        }
        Ok(())
    }

    /// Width of the timestep embedding the ResBlocks receive.
    pub fn emb_channels(&self) -> usize {
        4 * self.model_channels
    }

    /// Total spatial downsampling (latent H and W must be multiples of it).
    pub fn downsample_factor(&self) -> usize {
        1 << (self.channel_mult.len() - 1)
    }
}
