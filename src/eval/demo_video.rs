//! The `oracle-video` row: the demonstration's own six future frames, encoded by the VAE and
//! decoded into actions by the IDM, executed like any plan. No diffusion runs, so its success
//! rate is what the action decoding allows when the video plan is perfect: the ceiling of every
//! planner variant. Privileged: it reads the true state to render the oracle's motion.

use std::collections::BTreeMap;
use std::time::Instant;

use super::episodes::{ScenePlanner, StepPlan};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::Executable;
use crate::models::idm::{ActionDecoding, ToolPose};
use crate::models::vae::{IMAGE, LATENT};
use crate::pipeline::batch::{action_rows, idm_actions, SceneInput, ScenePlan};
use crate::pipeline::{image_to_tensor, Models, HORIZON};
use crate::sim::dataset::play_coarse_frames;
use crate::sim::env::Env;
use crate::sim::oracle;
use crate::tensor::HostTensor;

const FRAMES: usize = HORIZON + 1;

pub struct DemoVideoPlanner<'m> {
    gpu: &'m Gpu,
    models: &'m Models,
    batch: usize,
    /// `batch * FRAMES` images per run.
    encoder: Executable,
    /// `batch * HORIZON` pairs per run.
    idm: Executable,
    decoding: ActionDecoding,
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
            idm: models.idm.build(batch * HORIZON)?.compile(gpu)?,
            decoding,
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
        let s = self.models.image_size;
        let frame_len = 3 * s * s;
        let mut t = Instant::now();
        let videos: Vec<Option<Vec<u8>>> = scenes
            .iter()
            .zip(states)
            .map(|(sc, env)| self.demo_frames(&sc.x0, env))
            .collect();
        self.lap("render", &mut t);
        let mut out = Vec::with_capacity(scenes.len());
        for (chunk, chunk_scenes) in videos.chunks(self.batch).zip(scenes.chunks(self.batch)) {
            let mut images = Vec::with_capacity(self.batch * FRAMES * frame_len);
            for k in 0..self.batch {
                // Padding rows (and scenes the oracle has finished) encode x0 repeated.
                let video = chunk.get(k).and_then(Option::as_ref);
                for f in 0..FRAMES {
                    let rgb = match video {
                        Some(v) => &v[f * frame_len..(f + 1) * frame_len],
                        None => &chunk_scenes[k.min(chunk_scenes.len() - 1)].x0[..],
                    };
                    images.extend(image_to_tensor(s, s, rgb)?.data);
                }
            }
            let images = HostTensor::new([self.batch * FRAMES, 3, s, s], images)?;
            self.encoder.set_input(self.gpu, IMAGE, &images)?;
            self.encoder.run(self.gpu)?;
            let z = self.encoder.output(LATENT)?.download(self.gpu)?;
            self.lap("encode", &mut t);
            let [_, l, h, w] = z.shape[..] else {
                return Err(Error::shape(
                    "oracle-video",
                    format!("latents {:?}", z.shape),
                ));
            };
            let per_clip = FRAMES * l * h * w;
            let clips = z.clone().reshape([self.batch, FRAMES, l, h, w])?;
            // Padding rows start where the batch's first scene does; their actions are dropped.
            let starts: Vec<ToolPose> = (0..self.batch)
                .map(|k| chunk_scenes[k.min(chunk_scenes.len() - 1)].start_pose)
                .collect();
            let cfg = &self.models.idm.config;
            let actions = idm_actions(self.gpu, &self.idm, cfg, &clips, &starts, self.decoding)?;
            self.lap("idm", &mut t);
            let d = cfg.action_dim;
            for (k, video) in chunk.iter().enumerate() {
                if video.is_none() {
                    out.push(StepPlan {
                        actions: Vec::new(),
                        plan: None,
                    });
                    continue;
                }
                let actions = action_rows(&actions.data[k * HORIZON * d..(k + 1) * HORIZON * d], d);
                let zc = &z.data[k * per_clip..(k + 1) * per_clip];
                let plan = ScenePlan {
                    actions: actions.clone(),
                    z0: HostTensor::new([1, l, h, w], zc[..l * h * w].to_vec())?,
                    active_region: None,
                    latents: HostTensor::new([HORIZON, l, h, w], zc[l * h * w..].to_vec())?,
                };
                out.push(StepPlan {
                    actions,
                    plan: Some(plan),
                });
            }
        }
        Ok(out)
    }
}
