//! The `oracle-video` row: the demonstration's own six future frames, encoded by the VAE and
//! decoded into actions by the IDM, executed like any plan. No diffusion runs, so its success
//! rate is what the action decoding allows when the video plan is perfect: the ceiling of every
//! planner variant. Privileged: it reads the true state to render the oracle's motion.

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use super::episodes::{ScenePlanner, StepPlan};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::Executable;
use crate::models::idm::{ActionDecoding, ToolPose};
use crate::models::vae::{IMAGE, LATENT};
use crate::pipeline::batch::{action_rows, IdmStage, SceneInput, ScenePlan};
use crate::pipeline::{image_to_tensor, Models, HORIZON};
use crate::sim::dataset::play_coarse_frames;
use crate::sim::env::Env;
use crate::sim::oracle;
use crate::tensor::HostTensor;

const FRAMES: usize = HORIZON + 1;
/// Remembered plans before the memo starts over (7 frames of 64x64 RGB each: about 6 MB).
const MEMO_LIMIT: usize = 64;

pub struct DemoVideoPlanner<'m> {
    gpu: &'m Gpu,
    models: &'m Models,
    batch: usize,
    /// `batch * FRAMES` images per run.
    encoder: Executable,
    /// `batch` clips of `HORIZON` frames per run.
    idm: IdmStage,
    decoding: ActionDecoding,
    /// Plans by their whole input ([`memo_key`]): a step that changed nothing (a missed grasp)
    /// shows the same video again, and the IDM would read it the same way, so it is not
    /// encoded twice. Kernels give the same bits for a row whatever shares its batch.
    memo: HashMap<Vec<u8>, StepPlan>,
    pub stage_ms: BTreeMap<&'static str, f64>,
}

impl<'m> DemoVideoPlanner<'m> {
    pub fn new(
        gpu: &'m Gpu,
        models: &'m Models,
        batch: usize,
        decoding: ActionDecoding,
    ) -> Result<Self> {
        let s = models.image_size;
        Ok(DemoVideoPlanner {
            gpu,
            models,
            batch,
            encoder: models.vae.encoder(gpu, batch * FRAMES, s, s)?,
            idm: IdmStage::new(gpu, models, batch, decoding)?,
            decoding,
            memo: HashMap::new(),
            stage_ms: BTreeMap::new(),
        })
    }

    /// x0 and the frames after each of the oracle's six coarse actions, from a copy of `env`;
    /// None when the oracle has nothing left to do.
    fn demo_frames(&self, x0: &[u8], env: &Env) -> Option<Vec<u8>> {
        let plan = oracle::plan(env)?;
        let mut frames = x0.to_vec();
        frames.extend(play_coarse_frames(
            &mut env.clone(),
            &plan,
            self.models.image_size,
        ));
        Some(frames)
    }

    fn lap(&mut self, stage: &'static str, t: &mut Instant) {
        *self.stage_ms.entry(stage).or_default() += t.elapsed().as_secs_f64() * 1e3;
        *t = Instant::now();
    }
}

impl ScenePlanner for DemoVideoPlanner<'_> {
    fn batch(&self) -> usize {
        self.batch
    }

    fn plan_scenes(&mut self, scenes: &[SceneInput], states: &[&Env]) -> Result<Vec<StepPlan>> {
        let mut t = Instant::now();
        let videos: Vec<Option<Vec<u8>>> = scenes
            .iter()
            .zip(states)
            .map(|(sc, env)| self.demo_frames(&sc.x0, env))
            .collect();
        self.lap("render", &mut t);
        let keys: Vec<Option<Vec<u8>>> = videos
            .iter()
            .zip(scenes)
            .map(|(v, sc)| v.as_ref().map(|v| memo_key(v, &sc.start_pose)))
            .collect();
        // Scenes to encode: a video not seen before (each once, however often it repeats here).
        let mut todo: Vec<usize> = Vec::new();
        for (i, key) in keys.iter().enumerate() {
            let Some(key) = key else { continue };
            let fresh = !self.memo.contains_key(key);
            if fresh && !todo.iter().any(|&j| keys[j].as_ref() == Some(key)) {
                todo.push(i);
            }
        }
        if self.memo.len() + todo.len() > MEMO_LIMIT {
            self.memo.clear();
        }
        for chunk in todo.chunks(self.batch) {
            let chunk_videos: Vec<&[u8]> = chunk
                .iter()
                .map(|&i| videos[i].as_deref().expect("todo scenes have a video"))
                .collect();
            let chunk_scenes: Vec<&SceneInput> = chunk.iter().map(|&i| &scenes[i]).collect();
            let plans = self.plan_videos(&chunk_videos, &chunk_scenes, &mut t)?;
            for (&i, plan) in chunk.iter().zip(plans) {
                let key = keys[i].clone().expect("todo scenes have a key");
                self.memo.insert(key, plan);
            }
        }
        Ok(keys
            .iter()
            .map(|key| match key {
                Some(key) => self.memo[key].clone(),
                None => StepPlan {
                    actions: Vec::new(),
                    plan: None,
                },
            })
            .collect())
    }
}

/// Frame 0 of each of `batch` clips laid out as [batch * FRAMES, 3, S, S] -> [batch, 3, S, S].
fn first_frames(images: &HostTensor, batch: usize) -> Result<HostTensor> {
    let [_, c, s, t] = images.shape[..] else {
        return Err(Error::shape(
            "oracle-video",
            format!("images {:?}", images.shape),
        ));
    };
    let frame = c * s * t;
    let data = (0..batch)
        .flat_map(|k| images.data[k * FRAMES * frame..][..frame].iter().copied())
        .collect();
    HostTensor::new([batch, c, s, t], data)
}

/// A step's whole input to the oracle-video planner: its seven frames and the tool's pose.
fn memo_key(video: &[u8], start: &ToolPose) -> Vec<u8> {
    let mut key = video.to_vec();
    key.extend(start.iter().flat_map(|v| v.to_le_bytes()));
    key
}

impl DemoVideoPlanner<'_> {
    /// Up to `batch` videos (x0 then six frames, RGB8) -> their plans, through the compiled
    /// encoder and IDM; padding rows repeat the first video and are dropped.
    fn plan_videos(
        &mut self,
        videos: &[&[u8]],
        scenes: &[&SceneInput],
        t: &mut Instant,
    ) -> Result<Vec<StepPlan>> {
        let s = self.models.image_size;
        let frame_len = 3 * s * s;
        let mut images = Vec::with_capacity(self.batch * FRAMES * frame_len);
        for k in 0..self.batch {
            let video = videos[k.min(videos.len() - 1)];
            for f in 0..FRAMES {
                images.extend(
                    image_to_tensor(s, s, &video[f * frame_len..(f + 1) * frame_len])?.data,
                );
            }
        }
        let images = HostTensor::new([self.batch * FRAMES, 3, s, s], images)?;
        self.encoder.set_input(self.gpu, IMAGE, &images)?;
        self.encoder.run(self.gpu)?;
        let z = self.encoder.output(LATENT)?.download(self.gpu)?;
        self.lap("encode", t);
        let [_, l, h, w] = z.shape[..] else {
            return Err(Error::shape(
                "oracle-video",
                format!("latents {:?}", z.shape),
            ));
        };
        let per_clip = FRAMES * l * h * w;
        // One host copy of the latents serves the IDM and the plans kept for examples.
        let clips = z.reshape([self.batch, FRAMES, l, h, w])?;
        let starts: Vec<ToolPose> = (0..self.batch)
            .map(|k| scenes[k.min(scenes.len() - 1)].start_pose)
            .collect();
        // A frame IDM reads x0 as observed and the six future frames as the VAE decodes their
        // latents: the best a planner's decoded video can be.
        let x0 = self
            .idm
            .reads_frames()
            .then(|| first_frames(&images, self.batch))
            .transpose()?;
        let actions = self.idm.actions(
            self.gpu,
            self.models,
            x0.as_ref(),
            &clips,
            &starts,
            self.decoding,
        )?;
        self.lap("idm", t);
        let d = self.models.idm.config.action_dim;
        (0..videos.len())
            .map(|k| {
                let actions = action_rows(&actions.data[k * HORIZON * d..(k + 1) * HORIZON * d], d);
                let zc = &clips.data[k * per_clip..(k + 1) * per_clip];
                let plan = ScenePlan {
                    actions: actions.clone(),
                    z0: HostTensor::new([1, l, h, w], zc[..l * h * w].to_vec())?,
                    active_region: None,
                    latents: HostTensor::new([HORIZON, l, h, w], zc[l * h * w..].to_vec())?,
                };
                Ok(StepPlan {
                    actions,
                    plan: Some(plan),
                })
            })
            .collect()
    }
}
