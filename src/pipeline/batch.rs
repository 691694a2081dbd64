//! Planning many scenes at once with graphs compiled once and reused: the evaluation's engine.
//!
//! [`BatchPlanner`] compiles, for one batch size B, the VAE encoder (B images), the two DDIM
//! loops (B clips each, 2B rows under guidance; one graph and one submit per loop) and the IDM
//! (6B pairs), then plans batch after batch by uploading new inputs into the same executables.
//! Each scene brings its own noise seed: x_T is drawn on the CPU from that scene's Philox stream
//! and uploaded, so a scene's plan does not depend on which scenes share its batch or where it
//! sits in it. A batch with fewer than B scenes is padded by repeating its first scene (the
//! padding rows are computed and dropped).
//!
//! What conditions the planner is read from its config's `cond` list ([`cond_channels`]): the
//! ARDuP planner takes ["x_t", "active_region", "x0"], the ablation planner ["x_t", "x0"].
//! Where o comes from is the [`RegionSource`]: psi samples it, the caller injects an image
//! (ground truth), or there is none.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use super::models::{Models, HORIZON};
use super::{
    image_to_tensor, sampler_for, text_condition, PlanOptions, TextCondition, TEXT_TOKEN_SLOTS,
};
use crate::diffusion::sampler::Noise;
use crate::diffusion::unet::{UNetCond, UNetDenoiser, Uncond};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::models::idm::{action_inputs, ActionDecoding, IdmConfig, IdmInput, ToolPose};
use crate::models::unet::{UNet, UNetConfig};
use crate::models::vae::{IMAGE, LATENT};
use crate::ops::random::stream_normals;
use crate::tensor::{HostTensor, TensorDesc};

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

/// Where the planner's active region comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegionSource {
    /// psi samples it from x0 and the instruction (ARDuP).
    Predict,
    /// Each scene brings its image o (e.g. the ground-truth mask applied to x0); it is encoded.
    Given,
    /// The planner takes no active region.
    None,
}

/// One scene to plan for.
#[derive(Debug, Clone)]
pub struct SceneInput {
    /// RGB8, row-major HWC, models' image size.
    pub x0: Vec<u8>,
    pub instruction: String,
    /// RGB8 active-region image, for [`RegionSource::Given`].
    pub region: Option<Vec<u8>>,
    /// Seeds this scene's noise (psi from stream 1 of it, phi from stream 2).
    pub seed: u64,
    /// The robot's tool pose at x0 (a pose-target IDM's actions start from it).
    pub start_pose: ToolPose,
}

/// One scene's plan (host copies).
#[derive(Debug, Clone)]
pub struct ScenePlan {
    /// Six 7-d actions in simulator units.
    pub actions: Vec<[f32; 7]>,
    /// [1, L, h, w].
    pub z0: HostTensor,
    /// [1, L, h, w] when the planner used an active region.
    pub active_region: Option<HostTensor>,
    /// [6, L, h, w].
    pub latents: HostTensor,
}

/// A compiled DDIM loop at a fixed batch: inputs `x_T`, `x_cond` (if any), `text`.
struct SamplerGraph<'m> {
    exe: Executable,
    /// Elements of one clip's x_T.
    clip_numel: usize,
    has_cond: bool,
    unet: &'m UNet,
    /// The weights' name in errors.
    what: String,
}

impl<'m> SamplerGraph<'m> {
    fn build(
        gpu: &Gpu,
        unet: &'m UNet,
        what: &str,
        opts: &PlanOptions,
        batch: usize,
        latent_hw: [usize; 2],
        cond_channels: usize,
    ) -> Result<Self> {
        let sampler = sampler_for(unet, opts)?;
        let dtype = unet.dtype;
        let [h, w] = latent_hw;
        let mut g = Graph::new();
        let x_cond = (cond_channels > 0).then(|| {
            g.input(
                "x_cond",
                TensorDesc::new(vec![batch, cond_channels, h, w], dtype),
            )
        });
        let text = g.input(
            "text",
            TensorDesc::new(vec![batch, unet.cfg.text_emb_dim], dtype),
        );
        let e = unet.cfg.text_ctx_dim;
        let reads_tokens = e > 0;
        let text_tokens = reads_tokens.then(|| {
            g.input(
                "text_tokens",
                TensorDesc::new(vec![batch, TEXT_TOKEN_SLOTS, e], dtype),
            )
        });
        let text_mask = reads_tokens.then(|| {
            g.input(
                "text_mask",
                TensorDesc::new(vec![batch, TEXT_TOKEN_SLOTS], dtype),
            )
        });
        let cond = UNetCond {
            x_cond,
            text_emb: Some(text),
            text_tokens,
            text_mask,
        };
        let uncond = sampler.guided().then_some(Uncond::Zero);
        let model = UNetDenoiser::new(gpu, unet, &mut g, batch, cond, uncond)?;
        let shape = vec![batch, unet.cfg.frames, unet.cfg.out_channels, h, w];
        let clip_numel = shape[1..].iter().product();
        let x_t = g.input("x_T", TensorDesc::new(shape, dtype));
        // DDIM with eta 0 adds no noise after x_T, so the seed here is never drawn from.
        let (x0, _) = sampler.build(&mut g, &model, x_t, &Noise::Seeded(0))?;
        g.output("x0", x0);
        Ok(SamplerGraph {
            exe: g.compile(gpu)?,
            clip_numel,
            has_cond: x_cond.is_some(),
            unet,
            what: what.to_string(),
        })
    }

    /// x_T of each clip from its own seed: stream elements 0.. at offset 0.
    fn noise(&self, seeds: &[u64]) -> Result<HostTensor> {
        let shape = self.exe.input("x_T")?.desc.shape.clone();
        let mut data = Vec::with_capacity(seeds.len() * self.clip_numel);
        for &s in seeds {
            data.extend(stream_normals(s, 0, 0, self.clip_numel));
        }
        HostTensor::new(shape, data)
    }

    fn run(
        &self,
        gpu: &Gpu,
        x_cond: Option<&HostTensor>,
        text: &TextCondition,
        seeds: &[u64],
    ) -> Result<HostTensor> {
        if let (true, Some(c)) = (self.has_cond, x_cond) {
            self.exe.set_input(gpu, "x_cond", c)?;
        } else if self.has_cond {
            return Err(Error::Invalid("sampler: missing x_cond".into()));
        }
        self.exe.set_input(gpu, "text", &text.vector)?;
        if let Some((tokens, mask)) = text.tokens_for(self.unet, &self.what)? {
            self.exe.set_input(gpu, "text_tokens", tokens)?;
            self.exe.set_input(gpu, "text_mask", mask)?;
        }
        self.exe.set_input(gpu, "x_T", &self.noise(seeds)?)?;
        self.exe.run(gpu)?;
        self.exe.output("x0")?.download(gpu)
    }
}

/// Plans batches of scenes with executables compiled once (see the module docs).
pub struct BatchPlanner<'m> {
    gpu: &'m Gpu,
    models: &'m Models,
    batch: usize,
    source: RegionSource,
    planner_cond: Vec<CondInput>,
    psi_cond: Vec<CondInput>,
    encoder: Executable,
    psi: Option<SamplerGraph<'m>>,
    phi: SamplerGraph<'m>,
    idm: IdmStage,
    decoding: ActionDecoding,
    text_cache: HashMap<String, TextCondition>,
    /// Wall time per stage over every plan so far (encode, text, active_region, planner, idm).
    pub stage_ms: BTreeMap<&'static str, f64>,
}

impl<'m> BatchPlanner<'m> {
    /// Compiles every graph for `batch` scenes. `planner` is `models.planner` or another
    /// planner of the same latent space (the no-AR ablation); `what` names it in errors.
    pub fn new(
        gpu: &'m Gpu,
        models: &'m Models,
        planner: &'m UNet,
        what: &str,
        source: RegionSource,
        opts: &PlanOptions,
        batch: usize,
    ) -> Result<Self> {
        if batch == 0 {
            return Err(Error::Invalid("--batch must be at least 1".into()));
        }
        let planner_cond = cond_channels(&planner.cfg, what)?;
        let wants_region = planner_cond.contains(&CondInput::ActiveRegion);
        if wants_region == (source == RegionSource::None) {
            return Err(Error::Invalid(format!(
                "{what}: config field `cond` is {:?}, which {} an active region, but this variant {}",
                planner.cfg.cond,
                if wants_region { "needs" } else { "has no input for" },
                if wants_region { "supplies none" } else { "supplies one" },
            )));
        }
        if planner.cfg.frames != HORIZON {
            return Err(Error::Invalid(format!(
                "{what}: config field `frames` is {}, but the IDM decodes {HORIZON}",
                planner.cfg.frames
            )));
        }
        let s = models.image_size;
        let side = s / models.vae.cfg.factor();
        let lat = models.vae.cfg.latent_channels;
        let psi_cond = cond_channels(&models.active_region.cfg, "active-region weights")?;
        if psi_cond.contains(&CondInput::ActiveRegion) {
            return Err(Error::Invalid(format!(
                "active-region weights: config field `cond` {:?} conditions psi on its own output",
                models.active_region.cfg.cond
            )));
        }
        let psi = match source {
            RegionSource::Predict => Some(SamplerGraph::build(
                gpu,
                &models.active_region,
                "active-region weights",
                opts,
                batch,
                [side, side],
                lat * psi_cond.len(),
            )?),
            _ => None,
        };
        let phi = SamplerGraph::build(
            gpu,
            planner,
            what,
            opts,
            batch,
            [side, side],
            lat * planner_cond.len(),
        )?;
        Ok(BatchPlanner {
            gpu,
            models,
            batch,
            source,
            planner_cond,
            psi_cond,
            encoder: models.vae.encoder(gpu, batch, s, s)?,
            psi,
            phi,
            idm: IdmStage::new(gpu, models, batch)?,
            decoding: opts.actions,
            text_cache: HashMap::new(),
            stage_ms: BTreeMap::new(),
        })
    }

    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Images (RGB8, one per row) -> [B, 3, S, S] in [-1, 1].
    fn image_batch(&self, images: &[&[u8]]) -> Result<HostTensor> {
        let s = self.models.image_size;
        let mut data = Vec::with_capacity(images.len() * 3 * s * s);
        for rgb in images {
            data.extend(image_to_tensor(s, s, rgb)?.data);
        }
        HostTensor::new([images.len(), 3, s, s], data)
    }

    /// Images [B, 3, S, S] -> latents [B, L, h, w] through the compiled encoder.
    fn encode(&self, images: &HostTensor) -> Result<HostTensor> {
        self.encoder.set_input(self.gpu, IMAGE, images)?;
        self.encoder.run(self.gpu)?;
        self.encoder.output(LATENT)?.download(self.gpu)
    }

    /// The instructions' sentence vectors and token states, each embedded once per planner.
    fn texts(&mut self, scenes: &[&SceneInput]) -> Result<TextCondition> {
        for sc in scenes {
            if !self.text_cache.contains_key(&sc.instruction) {
                // The suite's instructions are a few words, far below any encoder's limit.
                let (v, _) = text_condition(self.gpu, self.models, &sc.instruction)?;
                self.text_cache.insert(sc.instruction.clone(), v);
            }
        }
        let rows: Vec<&TextCondition> = scenes
            .iter()
            .map(|sc| &self.text_cache[&sc.instruction])
            .collect();
        TextCondition::gather(&rows)
    }

    /// Plans up to `batch` scenes.
    pub fn plan(&mut self, scenes: &[SceneInput]) -> Result<Vec<ScenePlan>> {
        let n = scenes.len();
        if n == 0 || n > self.batch {
            return Err(Error::Invalid(format!(
                "a batch plan takes 1..={} scenes, got {n}",
                self.batch
            )));
        }
        let padded: Vec<&SceneInput> = (0..self.batch)
            .map(|i| &scenes[if i < n { i } else { 0 }])
            .collect();
        let x0s: Vec<&[u8]> = padded.iter().map(|s| s.x0.as_slice()).collect();
        let x0 = self.image_batch(&x0s)?;
        let seeds = |stream: u64| -> Vec<u64> {
            padded
                .iter()
                .map(|s| super::mix_seed(s.seed, stream))
                .collect()
        };
        let mut t = Instant::now();
        let z0 = self.encode(&x0)?;
        self.lap("encode", &mut t);
        let text = self.texts(&padded)?;
        self.lap("text", &mut t);
        let region = self.active_region(&padded, &z0, &text, &seeds(1))?;
        self.lap("active_region", &mut t);
        let x_cond = build_x_cond(&self.planner_cond, region.as_ref(), &z0)?;
        let latents = self.phi.run(self.gpu, x_cond.as_ref(), &text, &seeds(2))?;
        self.lap("planner", &mut t);
        let starts: Vec<ToolPose> = padded.iter().map(|s| s.start_pose).collect();
        let actions = self.actions(&x0, &z0, &latents, &starts)?;
        self.lap("idm", &mut t);
        split_plans(n, &z0, region.as_ref(), &latents, &actions)
    }

    fn lap(&mut self, stage: &'static str, t: &mut Instant) {
        *self.stage_ms.entry(stage).or_default() += t.elapsed().as_secs_f64() * 1e3;
        *t = Instant::now();
    }

    /// o's latent [B, L, h, w] per the region source.
    fn active_region(
        &self,
        scenes: &[&SceneInput],
        z0: &HostTensor,
        text: &TextCondition,
        seeds: &[u64],
    ) -> Result<Option<HostTensor>> {
        match self.source {
            RegionSource::None => Ok(None),
            RegionSource::Given => {
                let images = scenes
                    .iter()
                    .map(|s| {
                        s.region.as_deref().ok_or_else(|| {
                            Error::Invalid("a scene lacks its given active-region image".into())
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(Some(self.encode(&self.image_batch(&images)?)?))
            }
            RegionSource::Predict => {
                let psi = self
                    .psi
                    .as_ref()
                    .ok_or_else(|| Error::Invalid("psi graph not built".into()))?;
                let x_cond = build_x_cond(&self.psi_cond, None, z0)?;
                let o = psi.run(self.gpu, x_cond.as_ref(), text, seeds)?;
                let [b, _, l, h, w] = super::five(&o.shape)?;
                Ok(Some(o.reshape([b, l, h, w])?))
            }
        }
    }

    /// [B, 6, 7] from each clip's x0 (image and latent) and six planned latents.
    fn actions(
        &self,
        x0: &HostTensor,
        z0: &HostTensor,
        latents: &HostTensor,
        starts: &[ToolPose],
    ) -> Result<HostTensor> {
        let actions = self.idm.actions(
            self.gpu,
            self.models,
            Some(x0),
            &clips_from(z0, latents)?,
            starts,
            self.decoding,
        )?;
        actions.ensure_finite(|| "batch plan, idm stage: actions".into())?;
        Ok(actions)
    }
}

/// Clips [B, 1 + F, L, h, w]: each row's z0 ([B, ...], or [1, ...] shared by every row)
/// followed by its F latents [B, F, L, h, w].
pub fn clips_from(z0: &HostTensor, latents: &HostTensor) -> Result<HostTensor> {
    let [b, f, l, h, w] = super::five(&latents.shape)?;
    let (per_z, per_clip) = (l * h * w, f * l * h * w);
    let shared = z0.shape[0] == 1;
    if z0.shape[1..] != [l, h, w] || !(shared || z0.shape[0] == b) {
        return Err(Error::shape(
            "idm stage",
            format!(
                "z0 {:?} does not go with latents {:?}",
                z0.shape, latents.shape
            ),
        ));
    }
    let mut data = Vec::with_capacity(b * (per_z + per_clip));
    for i in 0..b {
        let r = if shared { 0 } else { i };
        data.extend_from_slice(&z0.data[r * per_z..(r + 1) * per_z]);
        data.extend_from_slice(&latents.data[i * per_clip..(i + 1) * per_clip]);
    }
    HostTensor::new([b, f + 1, l, h, w], data)
}

/// The one IDM stage of every planner: clips [B, T, L, h, w] -> what the IDM reads per action
/// ([`action_inputs`]: adjacent pairs, after the clip's first frame if it reads that) through `exe`
/// (an IDM graph built for B (T - 1) pairs) -> actions [B, T - 1, action_dim], clip k decoded
/// from `starts[k]` as `decoding` says.
pub fn idm_actions(
    gpu: &Gpu,
    exe: &Executable,
    cfg: &IdmConfig,
    clips: &HostTensor,
    starts: &[ToolPose],
    decoding: ActionDecoding,
) -> Result<HostTensor> {
    let [b, t, l, h, w] = super::five(&clips.shape)?;
    if t < 2 || starts.len() != b {
        return Err(Error::shape(
            "idm stage",
            format!(
                "clips {:?} with {} start poses: expected [B, T >= 2, ...] and B poses",
                clips.shape,
                starts.len()
            ),
        ));
    }
    let per_clip = t * l * h * w;
    let f = cfg.frames_in();
    let mut pairs = Vec::with_capacity(b * (t - 1) * f * l * h * w);
    for k in 0..b {
        let clip = HostTensor::new(
            [t, l, h, w],
            clips.data[k * per_clip..(k + 1) * per_clip].to_vec(),
        )?;
        pairs.extend(action_inputs(&clip, cfg.first_frame)?.data);
    }
    let pairs = HostTensor::new([b * (t - 1), f, l, h, w], pairs)?;
    exe.set_input(gpu, "z_pair", &pairs)?;
    exe.run(gpu)?;
    let outputs = exe.output("action")?.download(gpu)?;
    HostTensor::new(
        [b, t - 1, cfg.action_dim],
        cfg.clip_actions(&outputs.data, starts, decoding)?,
    )
}

/// The IDM stage of every planner, compiled once for `clips` clips of `HORIZON` planned frames:
/// the IDM (on `clips * HORIZON` pairs) and, for an IDM that reads frames
/// ([`IdmInput::Frames`]), the VAE decoder that turns the planned latents into frames first.
pub struct IdmStage {
    clips: usize,
    idm: Executable,
    decoder: Option<Executable>,
}

impl IdmStage {
    pub fn new(gpu: &Gpu, models: &Models, clips: usize) -> Result<Self> {
        let idm = models.idm.build(clips * HORIZON)?.compile(gpu)?;
        let decoder = match models.idm.config.input {
            IdmInput::Latents => None,
            IdmInput::Frames => {
                let side = models.image_size / models.vae.cfg.factor();
                Some(models.vae.decoder(gpu, clips * HORIZON, side, side)?)
            }
        };
        Ok(IdmStage {
            clips,
            idm,
            decoder,
        })
    }

    /// Whether the IDM reads frames (and so needs x0's image in [`IdmStage::actions`]).
    pub fn reads_frames(&self) -> bool {
        self.decoder.is_some()
    }

    /// Peak device memory of the stage's executables.
    pub fn peak_bytes(&self) -> u64 {
        let decoder = self.decoder.as_ref().map_or(0, |d| d.memory().peak_bytes());
        self.idm.memory().peak_bytes().max(decoder)
    }

    /// Actions [B, HORIZON, action_dim] of B clips of latents [B, 1 + HORIZON, L, h, w] (z0,
    /// then the planned frames; [`clips_from`]). A latent IDM reads them as they are; a frame
    /// IDM reads `x0`, the observed images [B or 1, 3, S, S] in [-1, 1] (needed only then, see
    /// [`IdmStage::reads_frames`]), then the planned latents as the VAE decodes them, rounded
    /// to 8-bit levels, as it was trained on images.
    pub fn actions(
        &self,
        gpu: &Gpu,
        models: &Models,
        x0: Option<&HostTensor>,
        clips: &HostTensor,
        starts: &[ToolPose],
        decoding: ActionDecoding,
    ) -> Result<HostTensor> {
        let [b, t, l, h, w] = super::five(&clips.shape)?;
        if b != self.clips || t != 1 + HORIZON {
            return Err(Error::shape(
                "idm stage",
                format!(
                    "clips {:?}: the stage is compiled for [{}, {}, ...]",
                    clips.shape,
                    self.clips,
                    1 + HORIZON
                ),
            ));
        }
        let Some(decoder) = &self.decoder else {
            return idm_actions(gpu, &self.idm, &models.idm.config, clips, starts, decoding);
        };
        let x0 = x0.ok_or_else(|| {
            Error::Invalid("idm stage: an IDM that reads frames needs x0's image".into())
        })?;
        let frame = l * h * w;
        let planned: Vec<f32> = clips
            .data
            .chunks(t * frame)
            .flat_map(|clip| clip[frame..].iter().copied())
            .collect();
        decoder.set_input(
            gpu,
            LATENT,
            &HostTensor::new([b * HORIZON, l, h, w], planned)?,
        )?;
        decoder.run(gpu)?;
        let mut frames = decoder.output(IMAGE)?.download(gpu)?;
        round_to_image_levels(&mut frames.data);
        let [_, c, s, r] = frames.shape[..] else {
            return Err(Error::shape(
                "idm stage",
                format!("decoded frames {:?}", frames.shape),
            ));
        };
        let image_clips = clips_from(x0, &frames.reshape([b, HORIZON, c, s, r])?)?;
        idm_actions(
            gpu,
            &self.idm,
            &models.idm.config,
            &image_clips,
            starts,
            decoding,
        )
    }
}

/// Values in [-1, 1] as an 8-bit image stores them: clamped, then at the nearest of the 256
/// levels v / 127.5 - 1 (what a decoded frame saved as RGB8 reads back as).
pub fn round_to_image_levels(data: &mut [f32]) {
    for v in data {
        *v = ((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round() / 127.5 - 1.0;
    }
}

/// Decodes latents [N, L, h, w] to images [N, 3, S, S] in [-1, 1] (compiled per call: for the
/// few example plans only).
pub fn decode_latents(gpu: &Gpu, models: &Models, latents: &HostTensor) -> Result<HostTensor> {
    let [n, _, h, w] = latents.shape[..]
        .try_into()
        .map_err(|_| Error::shape("decode", format!("rank 4, found {:?}", latents.shape)))?;
    let exe = models.vae.decoder(gpu, n, h, w)?;
    exe.set_input(gpu, LATENT, latents)?;
    exe.run(gpu)?;
    exe.output(IMAGE)?.download(gpu)
}

/// Row `i` of a batched tensor as its own [1, ...] tensor.
fn row(t: &HostTensor, i: usize) -> Result<HostTensor> {
    let per = t.numel() / t.shape[0];
    let mut shape = t.shape.clone();
    shape[0] = 1;
    HostTensor::new(shape, t.data[i * per..(i + 1) * per].to_vec())
}

/// Flat actions of `d` values each as 7-d rows (missing entries 0).
pub fn action_rows(flat: &[f32], d: usize) -> Vec<[f32; 7]> {
    flat.chunks(d)
        .map(|r| std::array::from_fn(|k| r.get(k).copied().unwrap_or(0.0)))
        .collect()
}

fn split_plans(
    n: usize,
    z0: &HostTensor,
    region: Option<&HostTensor>,
    latents: &HostTensor,
    actions: &HostTensor,
) -> Result<Vec<ScenePlan>> {
    let [_, f, l, h, w] = super::five(&latents.shape)?;
    let d = actions.shape[2];
    (0..n)
        .map(|i| {
            Ok(ScenePlan {
                actions: action_rows(&actions.data[i * f * d..(i + 1) * f * d], d),
                z0: row(z0, i)?,
                active_region: region.map(|r| row(r, i)).transpose()?,
                latents: row(latents, i)?.reshape([f, l, h, w])?,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::round_to_image_levels;

    #[test]
    fn image_levels_are_fixed_points_and_everything_else_snaps_to_them() {
        let levels: Vec<f32> = (0..=255).map(|b| b as f32 / 127.5 - 1.0).collect();
        let mut same = levels.clone();
        round_to_image_levels(&mut same);
        assert_eq!(same, levels);
        let mut v = vec![-3.0, 2.0, 0.0, 0.5 / 127.5 + 0.0001 - 1.0];
        round_to_image_levels(&mut v);
        assert_eq!(v[..2], [-1.0, 1.0]);
        // 0 lies halfway between levels 127 and 128: rounds up, to 0.5 / 127.5.
        assert!((v[2] - 0.5 / 127.5).abs() < 1e-7, "{}", v[2]);
        assert_eq!(v[3], levels[1]);
    }
}
