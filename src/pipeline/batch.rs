//! Planning many scenes, or many samples of one scene, with graphs compiled once and reused:
//! the engine of both `ardup-gpu eval` and `ardup-gpu plan`.
//!
//! [`BatchPlanner`] compiles, for one batch size B, the VAE encoder (B images), the two DDIM
//! loops (B clips each, 2B rows under guidance; one graph and one submit per loop) and the IDM
//! (6B pairs), then plans batch after batch by uploading new inputs into the same executables.
//! The evaluation plans B scenes at once ([`BatchPlanner::plan`]); `plan` plans the K samples of
//! one scene at batch K ([`BatchPlanner::for_plan`], which adds the VAE decoder for its
//! pictures, and [`BatchPlanner::plan_samples`]). Every row's noise is drawn on the CPU by
//! [`clip_noise`] from its scene's seed and its sample number and uploaded, so a row's plan does
//! not depend on which rows share its batch or where it sits in it, and a scene planned by
//! `plan` (sample 0) and by the evaluation with the same seed is the same plan. A batch with
//! fewer than B scenes is padded by repeating its first scene (the padding rows are computed and
//! dropped).
//!
//! What conditions the planner is read from its config's `cond` list ([`super::cond`]): the
//! ARDuP planner takes ["x_t", "active_region", "x0"], the ablation planner ["x_t", "x0"].
//! Where o comes from is the [`RegionSource`]: psi samples it, the caller injects an image
//! (ground truth), or there is none.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use super::cond::{build_x_cond, cond_channels, CondInput};
use super::models::{Models, HORIZON};
use super::{
    image_to_tensor, sampler_for, text_condition, Plan, PlanOptions, Progress, StageReport,
    TextCondition, STAGES, TEXT_TOKEN_SLOTS,
};
use crate::diffusion::sampler::{Noise, SampleTiming};
use crate::diffusion::unet::{UNetCond, UNetDenoiser, Uncond};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, ProfileReport};
use crate::graph::run_op;
use crate::graph::{Executable, Graph, ValueId};
use crate::models::idm::{action_inputs, ActionDecoding, IdmConfig, IdmInput, ToolPose};
use crate::models::unet::UNet;
use crate::models::vae::{IMAGE, LATENT};
use crate::ops::pick_snap::PickSnap;
use crate::ops::random::stream_normals;
use crate::ops::turn_match::TurnMatch;
use crate::sim::primitive::PickPlace;
use crate::sim::world::TABLE;
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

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
    /// Seeds this scene's noise ([`clip_noise`], sample 0).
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

/// Philox streams of the two samplers, mixed into the seed by [`mix_seed`].
const PSI_STREAM: u64 = 1;
const PHI_STREAM: u64 = 2;

/// SplitMix64 of (seed, stream): decorrelated seeds for the two samplers.
fn mix_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The noise of every plan, `plan` and `eval` alike, drawn here and nowhere else.
///
/// Sample `sample` of `seed` takes, in sampler `stream` (1 = psi, 2 = phi), the Philox stream
/// `mix_seed(seed, stream)`: its x_T is counter offset 0 and the noise of DDIM step i (0-based;
/// only a step with sigma > 0 takes any) is offset 1 + i, each as the `n` stream elements from
/// `sample * n` on, n being one clip's element count. So a seed's K samples together are one
/// [K, ...] draw from that stream, sample 0 is the one the evaluation plans, and no row's noise
/// depends on the rows that share its batch.
pub fn clip_noise(seed: u64, stream: u64, offset: u64, sample: usize, n: usize) -> Vec<f32> {
    let start = sample as u64 * n as u64;
    stream_normals(mix_seed(seed, stream), offset, start, n)
}

/// Whose noise a batch row draws ([`clip_noise`]).
#[derive(Debug, Clone, Copy)]
struct NoiseRow {
    seed: u64,
    sample: usize,
}

/// A compiled DDIM loop at a fixed batch: inputs `x_T`, `x_cond` (if any), `text` (and the
/// token states for a UNet that reads them), and one noise input per step that adds noise.
struct SamplerGraph<'m> {
    exe: Executable,
    /// Elements of one clip's x_T.
    clip_numel: usize,
    has_cond: bool,
    /// The Philox stream of [`clip_noise`] this sampler draws from.
    stream: u64,
    /// Per-step noise inputs and their counter offsets (none for DDIM with eta 0).
    step_noise: Vec<(String, u64)>,
    steps: usize,
    build_ms: f64,
    compile_ms: f64,
    unet: &'m UNet,
    /// The weights' name in errors.
    what: String,
}

impl<'m> SamplerGraph<'m> {
    #[allow(clippy::too_many_arguments)]
    fn build(
        gpu: &Gpu,
        unet: &'m UNet,
        what: &str,
        stream: u64,
        opts: &PlanOptions,
        batch: usize,
        latent_hw: [usize; 2],
        cond_channels: usize,
    ) -> Result<Self> {
        let t0 = Instant::now();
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
        let x_t = g.input("x_T", TensorDesc::new(shape.clone(), dtype));
        let steps = sampler.plan();
        let mut step_noise = Vec::new();
        let noise: Vec<ValueId> = steps
            .iter()
            .enumerate()
            .map(|(i, step)| {
                if step.sigma > 0.0 {
                    let name = format!("step{i}.noise");
                    step_noise.push((name.clone(), 1 + i as u64));
                    g.input(&name, TensorDesc::new(shape.clone(), dtype))
                } else {
                    // The sampler reads no noise for this step; any value stands in.
                    x_t
                }
            })
            .collect();
        let (x0, _) = sampler.build(&mut g, &model, x_t, &Noise::Injected(&noise))?;
        g.output("x0", x0);
        let t1 = Instant::now();
        let exe = g.compile(gpu)?;
        Ok(SamplerGraph {
            exe,
            clip_numel,
            has_cond: x_cond.is_some(),
            stream,
            step_noise,
            steps: steps.len(),
            build_ms: (t1 - t0).as_secs_f64() * 1e3,
            compile_ms: t1.elapsed().as_secs_f64() * 1e3,
            unet,
            what: what.to_string(),
        })
    }

    /// One input's noise for every row, at counter `offset` ([`clip_noise`]).
    fn noise(&self, offset: u64, rows: &[NoiseRow]) -> Result<HostTensor> {
        let shape = self.exe.input("x_T")?.desc.shape.clone();
        let mut data = Vec::with_capacity(rows.len() * self.clip_numel);
        for r in rows {
            data.extend(clip_noise(
                r.seed,
                self.stream,
                offset,
                r.sample,
                self.clip_numel,
            ));
        }
        HostTensor::new(shape, data)
    }

    /// Samples x0 [B, F, L, h, w]; the timing's build and compile times are the graph's,
    /// paid once when it was built.
    fn run(
        &self,
        gpu: &Gpu,
        x_cond: Option<&HostTensor>,
        text: &TextCondition,
        rows: &[NoiseRow],
    ) -> Result<(HostTensor, SampleTiming)> {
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
        self.exe.set_input(gpu, "x_T", &self.noise(0, rows)?)?;
        for (name, offset) in &self.step_noise {
            self.exe.set_input(gpu, name, &self.noise(*offset, rows)?)?;
        }
        let t0 = Instant::now();
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("sample"),
            });
        self.exe.encode(&mut encoder);
        let commands = encoder.finish();
        let t1 = Instant::now();
        gpu.queue.submit([commands]);
        let t2 = Instant::now();
        let x0 = self.exe.output("x0")?.download(gpu)?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let timing = SampleTiming {
            steps: self.steps,
            build_ms: self.build_ms,
            compile_ms: self.compile_ms,
            encode_ms: ms(t0, t1),
            submit_ms: ms(t1, t2),
            gpu_wait_ms: t2.elapsed().as_secs_f64() * 1e3,
            dispatches: self.exe.dispatch_count(),
            peak_bytes: self.exe.memory().peak_bytes(),
        };
        Ok((x0, timing))
    }
}

/// One row of a batch: its scene's instruction, pose and given region, and whose noise.
struct Row<'a> {
    instruction: &'a str,
    noise: NoiseRow,
    start_pose: ToolPose,
    region: Option<&'a [u8]>,
}

impl<'a> Row<'a> {
    fn of_scene(scene: &'a SceneInput) -> Self {
        Row {
            instruction: &scene.instruction,
            noise: NoiseRow {
                seed: scene.seed,
                sample: 0,
            },
            start_pose: scene.start_pose,
            region: scene.region.as_deref(),
        }
    }
}

/// What one batch produced, every row (padding included).
struct BatchOutput {
    /// [B, L, h, w].
    z0: HostTensor,
    /// [B, L, h, w] when the planner used an active region.
    region: Option<HostTensor>,
    /// [B, 6, L, h, w].
    latents: HostTensor,
    /// [B, 6, action_dim].
    actions: HostTensor,
    /// With the plan decoder ([`BatchPlanner::for_plan`]): the B region images, then the 6B
    /// frames when it decodes them, [N, 3, S, S].
    images: Option<HostTensor>,
    stages: Vec<StageReport>,
    warnings: Vec<String>,
}

/// The stages of one batch as they finish: their reports, and the progress callback told.
struct Laps<'p, 'q> {
    t: Instant,
    stages: Vec<StageReport>,
    progress: &'p mut Progress<'q>,
}

impl Laps<'_, '_> {
    fn done(&mut self, name: &str, peak_bytes: u64, sampling: Option<SampleTiming>) {
        let steps = sampling.map_or(0, |s| s.steps);
        self.stages.push(StageReport {
            name: name.to_string(),
            ms: self.t.elapsed().as_secs_f64() * 1e3,
            steps,
            peak_bytes: sampling.map_or(peak_bytes, |s| s.peak_bytes),
            sampling,
        });
        (self.progress)(name, steps);
        self.t = Instant::now();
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
    /// The `plan` command's pictures ([`BatchPlanner::for_plan`]): a VAE decoder for the B
    /// active regions, then the 6B frames when `decode_frames`.
    decoder: Option<Executable>,
    decode_frames: bool,
    compile_ms: f64,
    /// Each instruction's condition and the tokenizer's warnings about it, embedded once.
    text_cache: HashMap<String, (TextCondition, Vec<String>)>,
    /// Wall time per stage over every plan so far (encode, text, active_region, planner, idm,
    /// and decode for a planner with the plan decoder).
    pub stage_ms: BTreeMap<&'static str, f64>,
}

impl<'m> BatchPlanner<'m> {
    /// One more run of each stage's graphs under timestamp queries, on the inputs the last
    /// plan left: (stage, per-op GPU time) for encode, active_region, planner, the frame IDM's
    /// decoder ("idm decode"), idm and decode.
    pub fn profile_stages(&self) -> Result<Vec<(&'static str, ProfileReport)>> {
        let gpu = self.gpu;
        let mut stages = vec![("encode", self.encoder.profile(gpu)?)];
        if let Some(psi) = &self.psi {
            stages.push(("active_region", psi.exe.profile(gpu)?));
        }
        stages.push(("planner", self.phi.exe.profile(gpu)?));
        if let Some(decoder) = &self.idm.decoder {
            stages.push(("idm decode", decoder.profile(gpu)?));
        }
        stages.push(("idm", self.idm.idm.profile(gpu)?));
        if let Some(decoder) = &self.decoder {
            stages.push(("decode", decoder.profile(gpu)?));
        }
        Ok(stages)
    }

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
        let t = Instant::now();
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
                PSI_STREAM,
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
            PHI_STREAM,
            opts,
            batch,
            [side, side],
            lat * planner_cond.len(),
        )?;
        let encoder = models.vae.encoder(gpu, batch, s, s)?;
        let idm = IdmStage::new(gpu, models, batch, opts.actions)?;
        Ok(BatchPlanner {
            gpu,
            models,
            batch,
            source,
            planner_cond,
            psi_cond,
            encoder,
            psi,
            phi,
            idm,
            decoding: opts.actions,
            decoder: None,
            decode_frames: false,
            compile_ms: t.elapsed().as_secs_f64() * 1e3,
            text_cache: HashMap::new(),
            stage_ms: BTreeMap::new(),
        })
    }

    /// The `plan` command's planner: ARDuP (psi's active region, then `models.planner`) for
    /// the K = `opts.samples` samples of one scene, with the VAE decoder for its pictures (the
    /// active regions, and the six frames when `opts.decode`). Plan with
    /// [`BatchPlanner::plan_samples`], as often as the options stay the same.
    pub fn for_plan(gpu: &'m Gpu, models: &'m Models, opts: &PlanOptions) -> Result<Self> {
        let t = Instant::now();
        super::validate(models, opts)?;
        let mut planner = BatchPlanner::new(
            gpu,
            models,
            &models.planner,
            "planner weights",
            RegionSource::Predict,
            opts,
            opts.samples,
        )?;
        let side = models.image_size / models.vae.cfg.factor();
        // A frame IDM has decoded the six frames already (`IdmStage::actions_and_frames`).
        let frames = opts.decode && !planner.idm.reads_frames();
        let per_sample = if frames { 1 + HORIZON } else { 1 };
        planner.decoder = Some(
            models
                .vae
                .decoder(gpu, opts.samples * per_sample, side, side)?,
        );
        planner.decode_frames = opts.decode;
        planner.compile_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(planner)
    }

    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Wall time of building and compiling every graph (before the first plan; on lavapipe a
    /// kernel's machine code is made at its first dispatch, which the first plan pays).
    pub fn compile_ms(&self) -> f64 {
        self.compile_ms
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

    /// The rows' sentence vectors and token states, each instruction embedded once per
    /// planner, and the tokenizer's warnings about them (an instruction cut to its limit).
    fn texts(&mut self, rows: &[Row]) -> Result<(TextCondition, Vec<String>)> {
        let mut warnings: Vec<String> = Vec::new();
        for row in rows {
            if !self.text_cache.contains_key(row.instruction) {
                let embedded = text_condition(self.gpu, self.models, row.instruction)?;
                self.text_cache
                    .insert(row.instruction.to_string(), embedded);
            }
            for w in &self.text_cache[row.instruction].1 {
                if !warnings.contains(w) {
                    warnings.push(w.clone());
                }
            }
        }
        let conditions: Vec<&TextCondition> = rows
            .iter()
            .map(|row| &self.text_cache[row.instruction].0)
            .collect();
        Ok((TextCondition::gather(&conditions)?, warnings))
    }

    /// Plans up to `batch` scenes, each its sample 0 ([`clip_noise`]).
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
        let rows: Vec<Row> = padded.iter().map(|s| Row::of_scene(s)).collect();
        let out = self.plan_rows(&x0, &rows, &mut |_, _| {})?;
        split_plans(n, &out.z0, out.region.as_ref(), &out.latents, &out.actions)
    }

    /// The batch's K samples of one scene: x0 [1, 3, S, S] in [-1, 1] and its instruction,
    /// sample k drawing the noise of (`seed`, k) ([`clip_noise`]); needs the plan decoder
    /// ([`BatchPlanner::for_plan`]). `progress` hears of each stage as it finishes.
    pub fn plan_samples(
        &mut self,
        x0: &HostTensor,
        instruction: &str,
        seed: u64,
        start_pose: ToolPose,
        progress: &mut Progress,
    ) -> Result<Plan> {
        super::check_plan_x0(self.models, x0)?;
        let s = self.models.image_size;
        if self.decoder.is_none() {
            return Err(Error::Invalid(
                "a plan's samples need the planner built for plans (BatchPlanner::for_plan)".into(),
            ));
        }
        let k = self.batch;
        let rows: Vec<Row> = (0..k)
            .map(|sample| Row {
                instruction,
                noise: NoiseRow { seed, sample },
                start_pose,
                region: None,
            })
            .collect();
        let x0k = HostTensor::new([k, 3, s, s], x0.data.repeat(k))?;
        let out = self.plan_rows(&x0k, &rows, progress)?;
        let (Some(active_region), Some(images)) = (out.region, out.images) else {
            return Err(Error::Invalid(
                "a plan's samples need psi's active region and the plan decoder".into(),
            ));
        };
        let per = 3 * s * s;
        let active_region_image = HostTensor::new([k, 3, s, s], images.data[..k * per].to_vec())?;
        let frames = self
            .decode_frames
            .then(|| HostTensor::new([k, HORIZON, 3, s, s], images.data[k * per..].to_vec()))
            .transpose()?;
        Ok(Plan {
            x0: x0.clone(),
            z0: row(&out.z0, 0)?,
            active_region,
            latents: out.latents,
            actions: out.actions,
            active_region_image,
            frames,
            stages: out.stages,
            warnings: out.warnings,
        })
    }

    /// Every stage for `rows` (exactly `batch` of them) from their images x0 [B, 3, S, S].
    fn plan_rows(
        &mut self,
        x0: &HostTensor,
        rows: &[Row],
        progress: &mut Progress,
    ) -> Result<BatchOutput> {
        let noise: Vec<NoiseRow> = rows.iter().map(|r| r.noise).collect();
        let mut laps = Laps {
            t: Instant::now(),
            stages: Vec::with_capacity(STAGES.len()),
            progress,
        };
        let z0 = self.encode(x0)?;
        z0.ensure_finite(|| "plan, encode stage: latent z0 of x0".into())?;
        laps.done("encode", self.encoder.memory().peak_bytes(), None);
        let (text, warnings) = self.texts(rows)?;
        laps.done("text", 0, None);
        let (region, timing) = self.active_region(rows, &z0, &text, &noise)?;
        if let Some(r) = &region {
            r.ensure_finite(|| "plan, active-region stage: the region latent".into())?;
        }
        let encoded_region = self.source == RegionSource::Given;
        let region_peak = if encoded_region {
            self.encoder.memory().peak_bytes()
        } else {
            0
        };
        laps.done("active_region", region_peak, timing);
        let x_cond = build_x_cond(&self.planner_cond, region.as_ref(), &z0)?;
        let (latents, timing) = self.phi.run(self.gpu, x_cond.as_ref(), &text, &noise)?;
        latents.ensure_finite(|| "plan, planner stage: phi's planned latents".into())?;
        laps.done("planner", 0, Some(timing));
        let starts: Vec<ToolPose> = rows.iter().map(|r| r.start_pose).collect();
        let (actions, idm_frames) = self.idm.actions_and_frames(
            self.gpu,
            self.models,
            Some(x0),
            &clips_from(&z0, &latents)?,
            &starts,
            self.decoding,
        )?;
        actions.ensure_finite(|| "plan, idm stage: actions".into())?;
        laps.done("idm", self.idm.peak_bytes(), None);
        let images = match &self.decoder {
            Some(decoder) => {
                let region = region.as_ref().ok_or_else(|| {
                    Error::Invalid(
                        "the plan decoder decodes an active region; none was made".into(),
                    )
                })?;
                let mut to_decode = region.data.clone();
                let reuse = self.decode_frames && idm_frames.is_some();
                if self.decode_frames && !reuse {
                    to_decode.extend_from_slice(&latents.data);
                }
                let [_, l, h, w] = region.shape[..] else {
                    return Err(Error::shape(
                        "decode stage",
                        format!("region latent {:?}", region.shape),
                    ));
                };
                let n = to_decode.len() / (l * h * w);
                decoder.set_input(self.gpu, LATENT, &HostTensor::new([n, l, h, w], to_decode)?)?;
                decoder.run(self.gpu)?;
                let mut images = decoder.output(IMAGE)?.download(self.gpu)?;
                if let (true, Some(frames)) = (reuse, &idm_frames) {
                    let [_, c, s, r] = images.shape[..] else {
                        return Err(Error::shape("decode stage", format!("{:?}", images.shape)));
                    };
                    let mut all = images.data;
                    all.extend_from_slice(&frames.data);
                    images = HostTensor::new([all.len() / (c * s * r), c, s, r], all)?;
                }
                images.ensure_finite(|| "plan, decode stage: images".into())?;
                laps.done("decode", decoder.memory().peak_bytes(), None);
                Some(images)
            }
            None => None,
        };
        for s in &laps.stages {
            if let Some(&name) = STAGES.iter().find(|n| **n == s.name) {
                *self.stage_ms.entry(name).or_default() += s.ms;
            }
        }
        Ok(BatchOutput {
            z0,
            region,
            latents,
            actions,
            images,
            stages: laps.stages,
            warnings,
        })
    }

    /// o's latent [B, L, h, w] per the region source, and psi's timing when it sampled it.
    fn active_region(
        &self,
        rows: &[Row],
        z0: &HostTensor,
        text: &TextCondition,
        noise: &[NoiseRow],
    ) -> Result<(Option<HostTensor>, Option<SampleTiming>)> {
        match self.source {
            RegionSource::None => Ok((None, None)),
            RegionSource::Given => {
                let images = rows
                    .iter()
                    .map(|r| {
                        r.region.ok_or_else(|| {
                            Error::Invalid("a scene lacks its given active-region image".into())
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok((Some(self.encode(&self.image_batch(&images)?)?), None))
            }
            RegionSource::Predict => {
                let psi = self
                    .psi
                    .as_ref()
                    .ok_or_else(|| Error::Invalid("psi graph not built".into()))?;
                let x_cond = build_x_cond(&self.psi_cond, None, z0)?;
                let (o, timing) = psi.run(self.gpu, x_cond.as_ref(), text, noise)?;
                let [b, _, l, h, w] = super::five(&o.shape)?;
                Ok((Some(o.reshape([b, l, h, w])?), Some(timing)))
            }
        }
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
/// ([`IdmInput::Frames`]) or a decoding that matches the turn on them
/// ([`ActionDecoding::matches_turn`]), the VAE decoder that turns the planned latents into
/// frames first.
pub struct IdmStage {
    clips: usize,
    idm: Executable,
    decoder: Option<Executable>,
}

impl IdmStage {
    pub fn new(gpu: &Gpu, models: &Models, clips: usize, decoding: ActionDecoding) -> Result<Self> {
        let idm = models.idm.build(clips * HORIZON)?.compile(gpu)?;
        let needs_frames = models.idm.config.input == IdmInput::Frames || decoding.matches_turn();
        let decoder = if needs_frames {
            let side = models.image_size / models.vae.cfg.factor();
            Some(models.vae.decoder(gpu, clips * HORIZON, side, side)?)
        } else {
            None
        };
        Ok(IdmStage {
            clips,
            idm,
            decoder,
        })
    }

    /// Whether the stage reads frames (and so needs x0's image in [`IdmStage::actions`]).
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
        Ok(self
            .actions_and_frames(gpu, models, x0, clips, starts, decoding)?
            .0)
    }

    /// [`IdmStage::actions`], and when the stage decodes them the planned frames
    /// [B * HORIZON, 3, S, S] as the VAE decoded them (before the rounding), so a plan's
    /// pictures need not decode them again: the decoder computes an image the same way whatever
    /// its batch.
    pub fn actions_and_frames(
        &self,
        gpu: &Gpu,
        models: &Models,
        x0: Option<&HostTensor>,
        clips: &HostTensor,
        starts: &[ToolPose],
        decoding: ActionDecoding,
    ) -> Result<(HostTensor, Option<HostTensor>)> {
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
        if decoding.matches_turn() && self.decoder.is_none() {
            return Err(Error::Invalid(format!(
                "idm stage: --actions {decoding} reads the planned frames; this stage was \
                 built without their decoder"
            )));
        }
        let Some(decoder) = &self.decoder else {
            let actions = idm_actions(gpu, &self.idm, &models.idm.config, clips, starts, decoding)?;
            return Ok((actions, None));
        };
        let x0 = x0.ok_or_else(|| {
            Error::Invalid("idm stage: reading the planned frames needs x0's image".into())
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
        let decoded = decoder.output(IMAGE)?.download(gpu)?;
        let mut frames = decoded.clone();
        round_to_image_levels(&mut frames.data);
        let [_, c, s, r] = frames.shape[..] else {
            return Err(Error::shape(
                "idm stage",
                format!("decoded frames {:?}", frames.shape),
            ));
        };
        let image_clips = clips_from(x0, &frames.reshape([b, HORIZON, c, s, r])?)?;
        let idm_clips = match models.idm.config.input {
            IdmInput::Frames => &image_clips,
            IdmInput::Latents => clips,
        };
        let mut actions = idm_actions(
            gpu,
            &self.idm,
            &models.idm.config,
            idm_clips,
            starts,
            decoding,
        )?;
        if decoding.matches_turn() {
            match_pick_and_turn(gpu, &image_clips, starts, &mut actions)?;
        }
        Ok((actions, Some(decoded)))
    }
}

/// Reads each clip's pick-and-place (actions [B, HORIZON, 7] as the primitive executes them)
/// again from the frames of image clips [B, 1 + HORIZON, 3, S, S]: the pick snapped onto the
/// object that left its place between x0 and the last frame ([`PickSnap`]), then the turn the
/// best of [`TurnMatch`] between x0 around that pick and the last frame around the place (a clip
/// whose masks match at no turn keeps the IDM's).
fn match_pick_and_turn(
    gpu: &Gpu,
    image_clips: &HostTensor,
    starts: &[ToolPose],
    actions: &mut HostTensor,
) -> Result<()> {
    let [b, t, c, s, r] = super::five(&image_clips.shape)?;
    let d = actions.shape.last().copied().unwrap_or(0);
    if d != 7 || actions.numel() != b * HORIZON * 7 {
        return Err(Error::shape(
            "turn match",
            format!("actions {:?}: expected [{b}, {HORIZON}, 7]", actions.shape),
        ));
    }
    let image = c * s * r;
    let to_px = |v: f32| v / TABLE * s as f32;
    let (mut first, mut last, mut picks) = (Vec::new(), Vec::new(), Vec::new());
    let mut primitives = Vec::with_capacity(b);
    for (k, start) in starts.iter().enumerate().take(b) {
        let clip = &image_clips.data[k * t * image..(k + 1) * t * image];
        first.extend_from_slice(&clip[..image]);
        last.extend_from_slice(&clip[(t - 1) * image..]);
        let rows: [[f32; 7]; HORIZON] = std::array::from_fn(|f| {
            std::array::from_fn(|j| actions.data[(k * HORIZON + f) * 7 + j])
        });
        let primitive = PickPlace::from_actions(start, &rows);
        picks.extend([to_px(primitive.pick[0]), to_px(primitive.pick[1])]);
        primitives.push(primitive);
    }
    let upload = |h: HostTensor| Tensor::upload(gpu, &h, DType::F32);
    let first = upload(HostTensor::new([b, c, s, r], first)?)?;
    let last = upload(HostTensor::new([b, c, s, r], last)?)?;
    let picks = upload(HostTensor::new([b, 2], picks)?)?;
    let snapped = run_op(gpu, PickSnap::for_size(s), &[&first, &last, &picks])?[0].download(gpu)?;
    let points: Vec<f32> = primitives
        .iter_mut()
        .zip(snapped.data.chunks_exact(2))
        .flat_map(|(primitive, pick)| {
            primitive.pick[0] = pick[0] / s as f32 * TABLE;
            primitive.pick[1] = pick[1] / s as f32 * TABLE;
            [
                pick[0],
                pick[1],
                to_px(primitive.place[0]),
                to_px(primitive.place[1]),
            ]
        })
        .collect();
    let op = TurnMatch::for_size(s);
    let points = upload(HostTensor::new([b, 4], points)?)?;
    let scores = run_op(gpu, op, &[&first, &last, &points])?[0].download(gpu)?;
    for (k, primitive) in primitives.iter_mut().enumerate() {
        if let Some(turn) = op.best(&scores.data[k * op.angles..(k + 1) * op.angles]) {
            primitive.turn = turn;
        }
        let executed: Vec<f32> = primitive
            .actions(&starts[k])
            .into_iter()
            .flatten()
            .collect();
        actions.data[k * HORIZON * 7..(k + 1) * HORIZON * 7].copy_from_slice(&executed);
    }
    Ok(())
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
