//! What the models expect of their weight files, over the file format of [`crate::weights`]
//! (re-exported here, so `models::weights::WeightFile` and the rest keep their paths):
//! [`WeightSpec`], a declared key list checked through `nn::Loader` ([`WeightSpec::check`]), and
//! the key maps of VAE checkpoints: [`vae_key_map`] maps CompVis and pre-0.14 diffusers VAE names
//! onto diffusers `AutoencoderKL` names (models.md §4.3).

use std::collections::BTreeMap;

use crate::error::Result;
use crate::nn::{Loader, Source};

pub use crate::weights::{
    safetensors_bytes, write_safetensors, Config, KeyMap, Mapped, Tensors, TextEmbeddings,
    WeightFile, WeightMeta, FORMAT_VERSION, TEXT_HIDDEN, TEXT_MASK, TEXT_POOLED,
};

/// The keys and shapes a model expects from its file.
#[derive(Debug, Clone, Default)]
pub struct WeightSpec {
    expected: BTreeMap<String, Vec<usize>>,
    ignored_prefixes: Vec<String>,
}

impl WeightSpec {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn add(&mut self, key: impl Into<String>, shape: impl Into<Vec<usize>>) -> &mut Self {
        self.expected.insert(key.into(), shape.into());
        self
    }

    /// Stored keys under `prefix` that the model does not read are not reported as unexpected
    /// (e.g. `pooler.` in a HF BertModel file).
    pub fn ignore_prefix(&mut self, prefix: impl Into<String>) -> &mut Self {
        self.ignored_prefixes.push(prefix.into());
        self
    }

    /// `prefix.weight` `[out, inp]` and, with `bias`, `prefix.bias` `[out]` (PyTorch Linear).
    pub fn linear(&mut self, prefix: &str, out: usize, inp: usize, bias: bool) -> &mut Self {
        self.add(format!("{prefix}.weight"), [out, inp]);
        if bias {
            self.add(format!("{prefix}.bias"), [out]);
        }
        self
    }

    /// `prefix.weight` `[out, inp, k, k]` and optionally `prefix.bias` `[out]` (PyTorch Conv2d).
    pub fn conv2d(
        &mut self,
        prefix: &str,
        out: usize,
        inp: usize,
        k: usize,
        bias: bool,
    ) -> &mut Self {
        self.add(format!("{prefix}.weight"), [out, inp, k, k]);
        if bias {
            self.add(format!("{prefix}.bias"), [out]);
        }
        self
    }

    /// `prefix.weight` and `prefix.bias`, both `[c]` (GroupNorm, LayerNorm).
    pub fn norm(&mut self, prefix: &str, c: usize) -> &mut Self {
        self.add(format!("{prefix}.weight"), [c]);
        self.add(format!("{prefix}.bias"), [c])
    }

    pub fn len(&self) -> usize {
        self.expected.len()
    }

    pub fn is_empty(&self) -> bool {
        self.expected.is_empty()
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.expected.keys().map(String::as_str)
    }

    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.expected.get(key).map(Vec::as_slice)
    }

    /// Compares `file` against this spec through `nn::Loader`: one error lists every missing
    /// key, unexpected key (outside the ignored prefixes), shape mismatch and unsupported dtype.
    pub fn check(&self, file: &WeightFile) -> Result<()> {
        let mut l = Loader::host(Source::File(file));
        for p in &self.ignored_prefixes {
            l = l.ignore_prefix(p.as_str());
        }
        for (key, shape) in &self.expected {
            l.check(key, shape)?;
        }
        l.finish(file.meta().arch.as_deref().unwrap_or("the model"))
    }
}

/// A [`KeyMap`] from CompVis (`ldm` `AutoencoderKL`, with or without the `first_stage_model.`
/// prefix of a full SD checkpoint) and pre-0.14 diffusers attention names onto diffusers
/// `AutoencoderKL` names. `levels` is the number of resolution levels
/// (`len(block_out_channels)`), needed because CompVis numbers decoder levels from the highest
/// resolution and diffusers from the lowest. Diffusers names pass through unchanged, so a model
/// can apply this map to any VAE file.
pub fn vae_key_map(levels: usize) -> impl Fn(&str) -> Mapped {
    move |key| vae_canonical(key, levels)
}

/// The mapping behind [`vae_key_map`], for one key.
pub fn vae_canonical(key: &str, levels: usize) -> Mapped {
    let (stripped, had_prefix) = match key.strip_prefix("first_stage_model.") {
        Some(rest) => (rest, true),
        None => (key, false),
    };
    if stripped.starts_with("loss.") {
        return Mapped::Drop;
    }
    let parts: Vec<&str> = stripped.split('.').collect();
    let renamed = match parts.as_slice() {
        [side @ ("encoder" | "decoder"), rest @ ..] => {
            vae_side(rest, levels).map(|(name, sq)| (format!("{side}.{name}"), sq))
        }
        _ => None,
    };
    match renamed {
        Some((key, squeeze_1x1)) => Mapped::Rename { key, squeeze_1x1 },
        None if had_prefix => Mapped::Rename {
            key: stripped.to_string(),
            squeeze_1x1: false,
        },
        None => Mapped::Keep,
    }
}

/// Renames the part after `encoder.`/`decoder.`; None when it is already canonical (or unknown,
/// which the key check then reports).
fn vae_side(parts: &[&str], levels: usize) -> Option<(String, bool)> {
    let join = |p: &[&str]| p.join(".");
    match parts {
        ["down", i, "block", j, rest @ ..] => Some((
            format!("down_blocks.{i}.resnets.{j}.{}", resnet_tail(rest)),
            false,
        )),
        ["down", i, "downsample", rest @ ..] => Some((
            format!("down_blocks.{i}.downsamplers.0.{}", join(rest)),
            false,
        )),
        ["up", i, "block", j, rest @ ..] => {
            let d = flip_level(i, levels)?;
            Some((
                format!("up_blocks.{d}.resnets.{j}.{}", resnet_tail(rest)),
                false,
            ))
        }
        ["up", i, "upsample", rest @ ..] => {
            let d = flip_level(i, levels)?;
            Some((format!("up_blocks.{d}.upsamplers.0.{}", join(rest)), false))
        }
        ["mid", block @ ("block_1" | "block_2"), rest @ ..] => {
            let r = if *block == "block_1" { 0 } else { 1 };
            Some((
                format!("mid_block.resnets.{r}.{}", resnet_tail(rest)),
                false,
            ))
        }
        ["mid", "attn_1", layer, rest @ ..] => {
            let (name, squeeze) = match *layer {
                "norm" => ("group_norm", false),
                "q" => ("to_q", true),
                "k" => ("to_k", true),
                "v" => ("to_v", true),
                "proj_out" => ("to_out.0", true),
                _ => return None,
            };
            Some((
                format!("mid_block.attentions.0.{name}.{}", join(rest)),
                squeeze,
            ))
        }
        ["mid_block", "attentions", a, layer, rest @ ..] => {
            let name = match *layer {
                "query" => "to_q",
                "key" => "to_k",
                "value" => "to_v",
                "proj_attn" => "to_out.0",
                _ => return None,
            };
            Some((
                format!("mid_block.attentions.{a}.{name}.{}", join(rest)),
                true,
            ))
        }
        ["norm_out", rest @ ..] => Some((format!("conv_norm_out.{}", join(rest)), false)),
        _ => None,
    }
}

fn resnet_tail(rest: &[&str]) -> String {
    match rest {
        ["nin_shortcut", tail @ ..] => format!("conv_shortcut.{}", tail.join(".")),
        _ => rest.join("."),
    }
}

/// CompVis decoder level `i` (0 = highest resolution) as a diffusers up-block index.
fn flip_level(i: &str, levels: usize) -> Option<usize> {
    let i: usize = i.parse().ok()?;
    (i < levels).then(|| levels - 1 - i)
}
