//! The ARDuP plan: image x0 + instruction -> active region o, six future frame latents and six
//! 7-d actions.
//!
//! Stages, each one compiled graph and one submit (the DDIM loops are unrolled, so a progress
//! callback fires per stage with the number of sampling steps it covered, not per step):
//! 1. `encode`: VAE encoder on x0 -> z0 [1, L, h, w];
//! 2. `text`: MiniLM sentence vector [1, 384] (the UNets' added text embedding);
//! 3. `active_region`: psi (F=1) samples o's latent conditioned on z0 and the text;
//! 4. `planner`: phi (F=6) samples x1..x6, every noisy frame concatenated with [z_o, z0];
//! 5. `idm`: actions between adjacent latents of [z0, x1..x6];
//! 6. `decode`: VAE decoder on o (always) and x1..x6 (unless `decode` is off).
//!
//! A plan is the evaluation's planner, [`batch::BatchPlanner`], at batch K = `samples`: the
//! stages run once over the K samples of the scene (x0 and the text repeated), sample k with the
//! noise of (`seed`, k) ([`batch::clip_noise`]: psi draws from `seed`'s stream 1, phi from
//! stream 2, sample k the k-th clip of each), so a seed fixes the whole plan on a given adapter
//! and sample 0 is the plan the evaluation makes of the same scene with the same seed.

pub mod batch;
pub mod bench;
pub mod cond;
pub mod models;
pub mod output;
pub mod sim;

use crate::diffusion::sampler::{Method, SampleTiming, Sampler, SamplerConfig};
use crate::diffusion::schedule::Schedule;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::models::idm::{ActionDecoding, ToolPose};
use crate::models::unet::UNet;
use crate::sim::world::HOME_POSE;
use crate::tensor::HostTensor;

/// A plan's stages in execution order, the keys of every per-stage time table.
pub const STAGES: [&str; 6] = [
    "encode",
    "text",
    "active_region",
    "planner",
    "idm",
    "decode",
];
pub use models::{DefaultConfigs, Models, ACTION_DIM, ACTION_NAMES, ACTION_UNITS, HORIZON};

#[derive(Debug, Clone)]
pub struct PlanOptions {
    /// DDIM steps for each of the two samplers.
    pub steps: usize,
    /// AVDC guidance weight w (0 = off); the unconditional input is a zero text embedding.
    pub guidance: f64,
    pub samples: usize,
    pub seed: u64,
    /// Decode the six planned frames (the active region is always decoded).
    pub decode: bool,
    /// The robot's tool pose at x0; a pose-target IDM's first action starts from it.
    pub start_pose: ToolPose,
    /// How the IDM's six readings become the executed actions.
    pub actions: ActionDecoding,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            steps: 20,
            guidance: 0.0,
            samples: 1,
            seed: 0,
            decode: true,
            start_pose: HOME_POSE,
            actions: ActionDecoding::default(),
        }
    }
}

/// Wall time and planned device memory of one stage. The graphs are compiled before the first
/// plan ([`batch::BatchPlanner::compile_ms`]), so `ms` is the stage's run alone.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageReport {
    pub name: String,
    pub ms: f64,
    pub steps: usize,
    pub peak_bytes: u64,
    /// The sampling stages' host-side cost: graph build and compile (paid once, when the
    /// planner was built), and this run's recording, submit and wait.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sampling: Option<SampleTiming>,
}

/// Everything one plan produced. Tensors are host copies; images are in [-1, 1].
#[derive(Debug, Clone)]
pub struct Plan {
    /// [1, 3, S, S].
    pub x0: HostTensor,
    /// [1, L, h, w].
    pub z0: HostTensor,
    /// [K, L, h, w].
    pub active_region: HostTensor,
    /// [K, 6, L, h, w].
    pub latents: HostTensor,
    /// [K, 6, 7] in simulator units.
    pub actions: HostTensor,
    /// [K, 3, S, S].
    pub active_region_image: HostTensor,
    /// [K, 6, 3, S, S] when decoded.
    pub frames: Option<HostTensor>,
    pub stages: Vec<StageReport>,
    /// What the caller should tell the user (an instruction cut to the encoder's limit).
    pub warnings: Vec<String>,
}

impl Plan {
    /// Sample `k`'s six actions.
    pub fn action_rows(&self, k: usize) -> Vec<[f32; ACTION_DIM]> {
        let base = k * HORIZON * ACTION_DIM;
        (0..HORIZON)
            .map(|i| {
                let mut row = [0.0; ACTION_DIM];
                let s = base + i * ACTION_DIM;
                row.copy_from_slice(&self.actions.data[s..s + ACTION_DIM]);
                row
            })
            .collect()
    }

    pub fn peak_bytes(&self) -> u64 {
        self.stages.iter().map(|s| s.peak_bytes).max().unwrap_or(0)
    }
}

/// Called after each stage with its name and the sampling steps it covered (0 for the
/// non-sampling stages).
pub type Progress<'a> = dyn FnMut(&str, usize) + 'a;

/// Total progress units of a plan (for a progress bar's length): one per sampling step plus
/// one per other stage.
pub fn progress_len(opts: &PlanOptions) -> u64 {
    (2 * opts.steps + 4) as u64
}

/// Checks the options against the models (steps within each schedule, K >= 1).
pub fn validate(models: &Models, opts: &PlanOptions) -> Result<()> {
    if opts.samples == 0 {
        return Err(Error::Invalid("--samples must be at least 1".into()));
    }
    validate_samplers(
        opts,
        &[
            ("active-region", &models.active_region),
            ("planner", &models.planner),
        ],
    )
}

/// Checks steps and guidance against the samplers a run uses (a run without active regions
/// does not use psi, so psi's schedule must not be what refuses it).
pub fn validate_samplers(opts: &PlanOptions, unets: &[(&str, &UNet)]) -> Result<()> {
    for (name, unet) in unets {
        sampler_for(unet, opts).map_err(|e| Error::Invalid(format!("{name} sampler: {e}")))?;
    }
    if !(opts.guidance.is_finite() && opts.guidance >= 0.0) {
        return Err(Error::Invalid(format!(
            "--guidance must be finite and >= 0, got {}",
            opts.guidance
        )));
    }
    Ok(())
}

fn sampler_for(unet: &UNet, opts: &PlanOptions) -> Result<Sampler> {
    let t = unet.cfg.timesteps;
    if opts.steps == 0 || opts.steps > t {
        return Err(Error::Invalid(format!(
            "steps must be in 1..={t} (the schedule's length), got {}",
            opts.steps
        )));
    }
    Sampler::new(SamplerConfig {
        schedule: Schedule::from_name(&unet.cfg.schedule, t)?,
        objective: unet.cfg.objective,
        method: Method::Ddim {
            eta: 0.0,
            steps: opts.steps,
        },
        guidance: opts.guidance,
        clip_x0: None,
    })
}

/// Image [1, 3, S, S] in [-1, 1] and an instruction -> a plan. Compiles the graphs for this one
/// plan; to plan again with the same options, keep a [`batch::BatchPlanner::for_plan`].
pub fn plan(
    gpu: &Gpu,
    models: &Models,
    x0: &HostTensor,
    instruction: &str,
    opts: &PlanOptions,
    progress: &mut Progress,
) -> Result<Plan> {
    // Named before the graphs compile (seconds on lavapipe); plan_samples checks it again for
    // planners that are kept.
    check_plan_x0(models, x0)?;
    batch::BatchPlanner::for_plan(gpu, models, opts)?.plan_samples(
        x0,
        instruction,
        opts.seed,
        opts.start_pose,
        progress,
    )
}

fn five(s: &[usize]) -> Result<[usize; 5]> {
    s.try_into()
        .map_err(|_| Error::shape("plan", format!("expected a rank-5 latent, found {s:?}")))
}

/// Token slots of the UNets' text key/value prefix: token states are padded to this many (the
/// key mask removes the padding exactly), so graphs compiled once take any instruction up to
/// it; the suite's instructions have 10-16 tokens.
pub const TEXT_TOKEN_SLOTS: usize = 32;

/// An instruction as the UNets read it.
#[derive(Debug, Clone)]
pub struct TextCondition {
    /// Sentence vectors [B, D].
    pub vector: HostTensor,
    /// Token states [B, TEXT_TOKEN_SLOTS, E] and key mask [B, TEXT_TOKEN_SLOTS] (1 = a real
    /// token), for UNets with `text_ctx_dim`; None when an instruction has more tokens than
    /// the slots (an error only for such a UNet).
    pub tokens: Option<(HostTensor, HostTensor)>,
    /// The longest instruction's token count.
    pub token_count: usize,
}

impl TextCondition {
    /// The rows of `parts` (each one instruction or more) stacked along the batch axis.
    pub fn gather(parts: &[&TextCondition]) -> Result<TextCondition> {
        let stack = |ts: Vec<&HostTensor>| -> Result<HostTensor> {
            let mut shape = ts[0].shape.clone();
            shape[0] = ts.iter().map(|t| t.shape[0]).sum();
            HostTensor::new(
                shape,
                ts.iter().flat_map(|t| t.data.iter().copied()).collect(),
            )
        };
        let tokens = match parts
            .iter()
            .map(|p| p.tokens.as_ref())
            .collect::<Option<Vec<_>>>()
        {
            Some(ts) => Some((
                stack(ts.iter().map(|t| &t.0).collect())?,
                stack(ts.iter().map(|t| &t.1).collect())?,
            )),
            None => None,
        };
        Ok(TextCondition {
            vector: stack(parts.iter().map(|p| &p.vector).collect())?,
            tokens,
            token_count: parts.iter().map(|p| p.token_count).max().unwrap_or(0),
        })
    }

    /// The token states and mask for `unet`, or None when it reads no tokens.
    fn tokens_for(&self, unet: &UNet, what: &str) -> Result<Option<&(HostTensor, HostTensor)>> {
        if unet.cfg.text_ctx_dim == 0 {
            return Ok(None);
        }
        let t = self.tokens.as_ref().ok_or_else(|| {
            Error::Invalid(format!(
                "{what} reads the instruction's tokens (text_ctx_dim {}), at most {TEXT_TOKEN_SLOTS}; \
                 the instruction has {}",
                unet.cfg.text_ctx_dim, self.token_count
            ))
        })?;
        let e = t.0.shape[2];
        if e != unet.cfg.text_ctx_dim {
            return Err(Error::shape(
                what,
                format!(
                    "text_ctx_dim {} does not match the text encoder's token width {e}",
                    unet.cfg.text_ctx_dim
                ),
            ));
        }
        Ok(Some(t))
    }
}

/// The instruction's sentence vector and token states, and the tokenizer's warnings (a cut
/// instruction).
fn text_condition(
    gpu: &Gpu,
    models: &Models,
    instruction: &str,
) -> Result<(TextCondition, Vec<String>)> {
    let batch = models.tokenizer.encode_batch(&[instruction])?;
    let emb = models.text.embed(gpu, &batch)?;
    let vector = emb
        .pooled
        .ok_or_else(|| Error::Invalid("the text encoder gives no sentence vector".into()))?;
    let count = batch.lengths[0];
    let tokens = match emb.hidden {
        Some(h) if count <= TEXT_TOKEN_SLOTS => {
            let (l, e) = (h.shape[1], h.shape[2]);
            let mut states = HostTensor::zeros([1, TEXT_TOKEN_SLOTS, e]);
            states.data[..count * e].copy_from_slice(&h.data[..count * e]);
            let mask =
                HostTensor::from_fn([1, TEXT_TOKEN_SLOTS], |i| f32::from(u8::from(i < count)));
            debug_assert!(count <= l);
            Some((states, mask))
        }
        _ => None,
    };
    let warnings = batch
        .warnings
        .iter()
        .map(|w| format!("WARNING: instruction {w}"))
        .collect();
    Ok((
        TextCondition {
            vector,
            tokens,
            token_count: count,
        },
        warnings,
    ))
}

/// [N, Ca, h, w] ++ [N, Cb, h, w] along channels.
fn concat_channels(a: &HostTensor, b: &HostTensor) -> Result<HostTensor> {
    let (n, pa) = (a.shape[0], a.numel() / a.shape[0]);
    let pb = b.numel() / b.shape[0];
    let mut data = Vec::with_capacity(a.numel() + b.numel());
    for i in 0..n {
        data.extend_from_slice(&a.data[i * pa..(i + 1) * pa]);
        data.extend_from_slice(&b.data[i * pb..(i + 1) * pb]);
    }
    let mut shape = a.shape.clone();
    shape[1] += b.shape[1];
    HostTensor::new(shape, data)
}

/// A plan's x0 is one image [1, 3, S, S] at the models' size.
pub(crate) fn check_plan_x0(models: &Models, x0: &HostTensor) -> Result<()> {
    let side = models.image_size;
    if x0.shape != [1, 3, side, side] {
        return Err(Error::shape(
            "plan",
            format!("x0: expected [1, 3, {side}, {side}], found {:?}", x0.shape),
        ));
    }
    Ok(())
}

/// An RGB8 image (row-major HWC) as [1, 3, H, W] in [-1, 1].
pub fn image_to_tensor(width: usize, height: usize, rgb: &[u8]) -> Result<HostTensor> {
    if rgb.len() != width * height * 3 {
        return Err(Error::shape(
            "plan",
            format!(
                "image: expected {} RGB bytes for {width}x{height}, found {}",
                width * height * 3,
                rgb.len()
            ),
        ));
    }
    let plane = width * height;
    Ok(HostTensor::from_fn([1, 3, height, width], |i| {
        let (c, p) = (i / plane, i % plane);
        rgb[p * 3 + c] as f32 / 127.5 - 1.0
    }))
}

/// Image `n` of [N, 3, H, W] in [-1, 1] as RGB8 (clamped).
pub fn tensor_to_rgb(t: &HostTensor, n: usize) -> Vec<u8> {
    let (h, w) = (t.shape[t.shape.len() - 2], t.shape[t.shape.len() - 1]);
    let plane = h * w;
    let base = n * 3 * plane;
    let mut out = vec![0u8; plane * 3];
    for p in 0..plane {
        for c in 0..3 {
            let v = t.data[base + c * plane + p];
            out[p * 3 + c] = ((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8;
        }
    }
    out
}
