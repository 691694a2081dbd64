//! The four ARDuP components of a plan, loaded from a weights folder or, where a file is
//! missing, random-initialised at a fixed default config (no trained weights exist yet).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::json;

use super::cond::{cond_channels, CondInput};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::models::idm::{
    IdmConfig, IdmInput, IdmTarget, LatentIdm, SuctionOutput, ARCH as IDM_ARCH,
};
use crate::models::text::TextEncoder;
use crate::models::unet::{UNet, UNetConfig};
use crate::models::vae::{Vae, VaeConfig, VaeOptions};
use crate::models::TextTokenizer;
use crate::ops::sampler::Objective;
use crate::tensor::{DType, HostTensor};
use crate::weights::{WeightFile, FORMAT_VERSION};

pub const VAE_FILE: &str = "vae.safetensors";
pub const ACTIVE_REGION_FILE: &str = "active_region.safetensors";
pub const PLANNER_FILE: &str = "planner.safetensors";
/// The ablation planner trained without active regions (`cond` ["x_t", "x0"]).
pub const PLANNER_NO_AR_FILE: &str = "planner_no_ar.safetensors";
pub const IDM_FILE: &str = "idm.safetensors";
pub const TEXT_DIR: &str = "all-minilm-l6-v2";

/// Planned future frames (H in the paper) and the action width of the tabletop suite.
pub const HORIZON: usize = 6;
pub const ACTION_DIM: usize = 7;
/// Width of MiniLM's sentence vector, which both UNets take as an added embedding.
pub const TEXT_DIM: usize = 384;

/// Names and units of the simulator's action (`sim::env::Action`).
pub const ACTION_NAMES: [&str; ACTION_DIM] =
    ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "suction"];
pub const ACTION_UNITS: [&str; ACTION_DIM] = ["m", "m", "m", "rad", "rad", "rad", "on>0.5"];

/// Architectures used for components whose weight file is missing.
#[derive(Debug, Clone)]
pub struct DefaultConfigs {
    /// Square image side in pixels.
    pub image_size: usize,
    pub vae: VaeConfig,
    pub active_region: UNetConfig,
    pub planner: UNetConfig,
    /// The planner of the no-active-region ablation: as `planner` but conditioned on x0 only.
    pub planner_no_ar: UNetConfig,
    pub idm_channels: Vec<usize>,
    pub idm_blocks: usize,
}

/// Condition lists (the Python reference's names): psi denoises o_t given x0; phi denoises x_t
/// given the active region and x0; the ablation planner drops the active region.
pub fn cond_active_region() -> Vec<String> {
    vec!["o_t".into(), "x0".into()]
}

pub fn cond_planner() -> Vec<String> {
    vec!["x_t".into(), "active_region".into(), "x0".into()]
}

pub fn cond_planner_no_ar() -> Vec<String> {
    vec!["x_t".into(), "x0".into()]
}

fn unet_config(base: usize, frames: usize, cond: Vec<String>, latent: usize) -> UNetConfig {
    UNetConfig {
        in_channels: latent * cond.len(),
        cond,
        out_channels: latent,
        model_channels: base,
        frames,
        temporal_conv: frames > 1,
        text_emb_dim: TEXT_DIM,
        num_head_channels: 32.min(base),
        norm_groups: 32.min(base),
        objective: Objective::V,
        ..UNetConfig::default()
    }
}

impl DefaultConfigs {
    /// torch_cpu.md §5: VAE config e (f=4, 32/64/128, latent 4), planner config b (base 32,
    /// H=6), active-region config d (base 64, F=1), IDM config f (64 channels, 3 blocks), on
    /// 64x64 frames.
    pub fn ardup() -> Self {
        let latent = 4;
        DefaultConfigs {
            image_size: 64,
            vae: VaeConfig {
                block_out_channels: vec![32, 64, 128],
                layers_per_block: 1,
                latent_channels: latent,
                // The reference trains its own VAE with unit latent scale.
                scaling_factor: 1.0,
                ..VaeConfig::sd_vae_ft_mse()
            },
            active_region: unet_config(64, 1, cond_active_region(), latent),
            planner: unet_config(32, HORIZON, cond_planner(), latent),
            planner_no_ar: unet_config(32, HORIZON, cond_planner_no_ar(), latent),
            idm_channels: vec![64, 64, 64],
            idm_blocks: 1,
        }
    }

    /// A few-kilobyte version of every component on 16x16 frames, for tests on lavapipe.
    pub fn tiny() -> Self {
        let latent = 4;
        let tiny_unet = |frames: usize, cond: Vec<String>| UNetConfig {
            channel_mult: vec![1, 2],
            attention_ds: vec![2],
            num_head_channels: 8,
            norm_groups: 8,
            timesteps: 20,
            ..unet_config(8, frames, cond, latent)
        };
        DefaultConfigs {
            image_size: 16,
            vae: VaeConfig {
                block_out_channels: vec![8, 16, 16],
                layers_per_block: 1,
                latent_channels: latent,
                norm_num_groups: 8,
                scaling_factor: 1.0,
                ..VaeConfig::sd_vae_ft_mse()
            },
            active_region: tiny_unet(1, cond_active_region()),
            planner: tiny_unet(HORIZON, cond_planner()),
            planner_no_ar: tiny_unet(HORIZON, cond_planner_no_ar()),
            idm_channels: vec![8, 8],
            idm_blocks: 1,
        }
    }

    fn idm_config(&self) -> IdmConfig {
        let side = self.image_size / self.vae.factor();
        IdmConfig {
            latent_channels: self.vae.latent_channels,
            latent_size: [side, side],
            channels: self.idm_channels.clone(),
            blocks_per_stage: self.idm_blocks,
            norm_groups: 8,
            norm_eps: 1e-5,
            action_dim: ACTION_DIM,
            action_names: ACTION_NAMES.iter().map(|s| s.to_string()).collect(),
            action_mean: vec![0.0; ACTION_DIM],
            // Roughly the oracle's per-phase motion, so random outputs stay in a sane range.
            action_std: vec![0.05, 0.05, 0.05, 0.0, 0.0, 0.2, 0.5],
            target: IdmTarget::Delta,
            keypoints: 0,
            suction: SuctionOutput::Regress,
            input: IdmInput::Latents,
            first_frame: false,
        }
    }
}

/// Where one component came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Provenance {
    pub component: String,
    /// "file" or "random-init".
    pub source: String,
    pub path: String,
}

pub struct Models {
    pub vae: Vae,
    pub active_region: UNet,
    pub planner: UNet,
    pub idm: LatentIdm,
    pub text: TextEncoder,
    pub tokenizer: TextTokenizer,
    pub provenance: Vec<Provenance>,
    /// Square image side the models expect.
    pub image_size: usize,
}

/// Random init: weights N(0, 1/fan_in)-like, biases 0, norm gains 1.
fn random_idm_file(cfg: &IdmConfig, seed: u64) -> Result<WeightFile> {
    let spec = cfg.spec();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, key) in spec.keys().enumerate() {
        let shape = spec.shape(key).unwrap_or(&[]).to_vec();
        let t = if shape.len() == 1 {
            let is_gain = key.contains("norm") && key.ends_with(".weight");
            HostTensor::from_fn(shape.clone(), |_| if is_gain { 1.0 } else { 0.0 })
        } else {
            let fan_in: usize = shape[1..].iter().product();
            HostTensor::random(
                shape.clone(),
                seed.wrapping_add(i as u64 * 7919),
                (3.0 / fan_in.max(1) as f32).sqrt(),
            )
        };
        let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        tensors.push((key.to_string(), shape, bytes));
    }
    let config = json!({
        "latent_channels": cfg.latent_channels,
        "latent_size": cfg.latent_size,
        "channels": cfg.channels,
        "blocks_per_stage": cfg.blocks_per_stage,
        "norm_groups": cfg.norm_groups,
        "norm_eps": cfg.norm_eps,
        "action_dim": cfg.action_dim,
        "action_names": cfg.action_names,
        "action_mean": cfg.action_mean,
        "action_std": cfg.action_std,
    });
    let meta: std::collections::HashMap<String, String> = [
        ("ardup_format", FORMAT_VERSION.to_string()),
        ("arch", IDM_ARCH.to_string()),
        ("component", "idm".to_string()),
        ("config", config.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let views = tensors
        .iter()
        .map(|(k, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| Error::Invalid(format!("random idm `{k}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::Invalid(format!("random idm: {e}")))?;
    WeightFile::from_bytes("<random-init idm>", bytes)
}

/// Loads what `dir` holds; the rest is random-initialised (seeded per component). Every
/// random component is also returned as a warning line for the user.
pub fn load(gpu: &Gpu, dir: &Path, defaults: &DefaultConfigs) -> Result<(Models, Vec<String>)> {
    // f32 storage: lavapipe converts f16 slowly, and the models are small.
    let dtype = DType::F32;
    let mut provenance = Vec::new();
    let mut warnings = Vec::new();
    let mut note = |component: &str, path: &PathBuf, random: bool| {
        if random {
            warnings.push(format!(
                "WARNING: {} not found: using a RANDOM-INITIALISED {component} (default config); \
                 plans are meaningless until trained weights are supplied",
                path.display()
            ));
        }
        provenance.push(Provenance {
            component: component.to_string(),
            source: if random { "random-init" } else { "file" }.to_string(),
            path: path.display().to_string(),
        });
    };

    let vae_path = dir.join(VAE_FILE);
    let vae_opts = VaeOptions {
        dtype,
        ..VaeOptions::default()
    };
    let vae = if vae_path.exists() {
        note("vae", &vae_path, false);
        Vae::open(&vae_path, vae_opts)?
    } else {
        note("vae", &vae_path, true);
        Vae::random(defaults.vae.clone(), 0xA5D0_0001, vae_opts)?
    };

    let mut unet = |name: &str, file: &str, cfg: &UNetConfig, seed: u64| -> Result<UNet> {
        let path = dir.join(file);
        if path.exists() {
            note(name, &path, false);
            UNet::load(gpu, &WeightFile::open(&path)?, dtype)
        } else {
            note(name, &path, true);
            UNet::random(gpu, cfg.clone(), dtype, seed)
        }
    };
    let active_region = unet(
        "active_region",
        ACTIVE_REGION_FILE,
        &defaults.active_region,
        0xA5D0_0002,
    )?;
    let planner = unet("planner", PLANNER_FILE, &defaults.planner, 0xA5D0_0003)?;

    let idm_path = dir.join(IDM_FILE);
    let idm = if idm_path.exists() {
        note("idm", &idm_path, false);
        LatentIdm::open(gpu, &idm_path, dtype)?
    } else {
        note("idm", &idm_path, true);
        LatentIdm::load(
            gpu,
            &random_idm_file(&defaults.idm_config(), 0xA5D0_0004)?,
            dtype,
        )?
    };

    let text_dir = dir.join(TEXT_DIR);
    let text_file = text_dir.join("text_encoder.safetensors");
    if !text_file.exists() {
        return Err(Error::file(
            &text_file,
            "text encoder missing (the repository ships it in weights/all-minilm-l6-v2)",
        ));
    }
    note("text_encoder", &text_file, false);
    let text = TextEncoder::load(gpu, &WeightFile::open(&text_file)?, dtype)?;
    let tokenizer = TextTokenizer::from_dir(&text_dir)?;

    // The IDM fixes the frame size: it reads the frames themselves or their latents.
    let image_size = match idm.config.input {
        IdmInput::Frames => idm.config.latent_size[0],
        IdmInput::Latents => idm.config.latent_size[0] * vae.cfg.factor(),
    };
    let models = Models {
        vae,
        active_region,
        planner,
        idm,
        text,
        tokenizer,
        provenance,
        image_size,
    };
    models.check(dir)?;
    Ok((models, warnings))
}

impl Models {
    fn path_of(&self, component: &str) -> String {
        self.provenance
            .iter()
            .find(|p| p.component == component)
            .map(|p| p.path.clone())
            .unwrap_or_else(|| component.to_string())
    }

    /// Configs must agree on latent channels, frames, action width and latent size; an error
    /// names both components and the field.
    fn check(&self, _dir: &Path) -> Result<()> {
        let lat = self.vae.cfg.latent_channels;
        let (ar, pl, idm) = (&self.active_region.cfg, &self.planner.cfg, &self.idm.config);
        let mismatch = |a: &str, b: &str, field: &str, want: String, found: String| {
            Err(Error::Invalid(format!(
                "weights disagree: {} has {field} {found}, but {} needs {want}",
                self.path_of(a),
                self.path_of(b)
            )))
        };
        // in_channels against `cond` is checked by `cond_channels` below.
        let idm_reads = match idm.input {
            IdmInput::Latents => lat,
            IdmInput::Frames => 3,
        };
        let checks: [(&str, &str, &str, usize, usize); 6] = [
            ("active_region", "vae", "out_channels", lat, ar.out_channels),
            ("active_region", "planner", "frames", 1, ar.frames),
            ("planner", "vae", "out_channels", lat, pl.out_channels),
            ("planner", "idm", "frames", HORIZON, pl.frames),
            (
                "idm",
                "vae",
                "latent_channels",
                idm_reads,
                idm.latent_channels,
            ),
            ("idm", "planner", "action_dim", ACTION_DIM, idm.action_dim),
        ];
        for (a, b, field, want, found) in checks {
            if want != found {
                return mismatch(a, b, field, want.to_string(), found.to_string());
            }
        }
        let [h, w] = idm.latent_size;
        if h != w {
            return mismatch(
                "idm",
                "vae",
                "latent_size",
                "a square latent".into(),
                format!("{:?}", idm.latent_size),
            );
        }
        let factor = self.vae.cfg.factor();
        if !self.image_size.is_multiple_of(factor) {
            return mismatch(
                "idm",
                "vae",
                "latent_size (frames)",
                format!("a multiple of the VAE's factor {factor}"),
                self.image_size.to_string(),
            );
        }
        // The UNets' latent side.
        let h = self.image_size / factor;
        for (name, cfg) in [("active_region", ar), ("planner", pl)] {
            cond_channels(cfg, &self.path_of(name))?;
            if cfg.text_emb_dim != TEXT_DIM {
                return mismatch(
                    name,
                    "text_encoder",
                    "text_emb_dim",
                    TEXT_DIM.to_string(),
                    cfg.text_emb_dim.to_string(),
                );
            }
            if !h.is_multiple_of(cfg.downsample_factor()) {
                return mismatch(
                    name,
                    "idm",
                    "latent_size",
                    format!("a multiple of {}", cfg.downsample_factor()),
                    h.to_string(),
                );
            }
        }
        Ok(())
    }

    /// The no-active-region planner of `dir` (`planner_no_ar.safetensors`) or, when missing,
    /// a random one of `defaults.planner_no_ar` (with a warning line). It must share the
    /// main planner's latent space and horizon, and its `cond` must not name an active region;
    /// errors name the file and the field.
    pub fn load_planner_no_ar(
        &mut self,
        gpu: &Gpu,
        dir: &Path,
        defaults: &DefaultConfigs,
    ) -> Result<(UNet, Option<String>)> {
        let path = dir.join(PLANNER_NO_AR_FILE);
        let random = !path.exists();
        let unet = if random {
            UNet::random(gpu, defaults.planner_no_ar.clone(), DType::F32, 0xA5D0_0005)?
        } else {
            UNet::load(gpu, &WeightFile::open(&path)?, DType::F32)?
        };
        self.provenance.push(Provenance {
            component: "planner_no_ar".into(),
            source: if random { "random-init" } else { "file" }.into(),
            path: path.display().to_string(),
        });
        let what = path.display().to_string();
        let cfg = &unet.cfg;
        let conds = cond_channels(cfg, &what)?;
        if conds.contains(&CondInput::ActiveRegion) {
            return Err(Error::Invalid(format!(
                "{what}: config field `cond` is {:?}; the no-AR planner must not take an active region (expected [\"x_t\", \"x0\"])",
                cfg.cond
            )));
        }
        let main = &self.planner.cfg;
        for (field, want, found) in [
            ("out_channels", main.out_channels, cfg.out_channels),
            ("frames", main.frames, cfg.frames),
            ("text_emb_dim", main.text_emb_dim, cfg.text_emb_dim),
        ] {
            if want != found {
                return Err(Error::Invalid(format!(
                    "weights disagree: {what} has {field} {found}, but {} has {want}",
                    self.path_of("planner")
                )));
            }
        }
        let warning = random.then(|| {
            format!(
                "WARNING: {} not found: using a RANDOM-INITIALISED planner_no_ar (default config); \
                 plans are meaningless until trained weights are supplied",
                path.display()
            )
        });
        Ok((unet, warning))
    }

    /// Component -> "file" or "random-init", for the report.
    pub fn sources(&self) -> BTreeMap<String, String> {
        self.provenance
            .iter()
            .map(|p| (p.component.clone(), p.source.clone()))
            .collect()
    }
}
