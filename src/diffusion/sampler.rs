//! DDIM / DDPM sampling recorded into one graph: every step's model evaluation, guidance mix,
//! update and noise draw are unrolled nodes whose scalars (alpha-bars, sigma, timestep) live in
//! the node params, so the whole loop is one compute pass and one submit, with no CPU round trip
//! between steps.
//!
//! Guidance follows the reference (AVDC): eps = (1 + w) eps_cond - w eps_uncond, w = 0 meaning
//! off. eps is affine in the model output for both objectives (eps = m, or
//! sqrt(ab) m + sqrt(1 - ab) x_t), so mixing the raw outputs with g = 1 + w in the step kernel
//! (`uncond + g (cond - uncond)`) gives the same eps and the same recomputed x0.
//!
//! Noise is Philox from [`RandomNormal`]: x_T uses stream offset 0 and step i (0-based) offset
//! 1 + i, so a seed fixes the whole sample and any step's noise can be regenerated alone.

use std::time::Instant;

use super::schedule::{ddim_timesteps, Schedule};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Graph, ValueId};
use crate::ops::random::RandomNormal;
use crate::ops::sampler::{DdimStep, DdpmStep, Objective, StepInputs, Variance};
use crate::ops::Op;
use crate::tensor::{DType, HostTensor};

/// A model the sampler can evaluate inside its graph.
pub trait Denoiser {
    /// Appends one evaluation of x (shape of the latents) at integer timestep `t`; returns the
    /// conditional output and, when `guided`, the unconditional one.
    fn denoise(
        &self,
        g: &mut Graph,
        x: ValueId,
        t: i64,
        guided: bool,
    ) -> Result<(ValueId, Option<ValueId>)>;
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// DDIM with `eta` (0 = deterministic) over `steps` AVDC-spaced timesteps.
    Ddim { eta: f64, steps: usize },
    /// Ancestral DDPM over every timestep T-1..0 (posterior mean, clipped log variance).
    Ddpm,
}

#[derive(Debug, Clone)]
pub struct SamplerConfig {
    pub schedule: Schedule,
    pub objective: Objective,
    pub method: Method,
    /// AVDC guidance weight w (0 = no guidance, no unconditional evaluation).
    pub guidance: f64,
    /// Clamp predicted x0 to [-c, c] (the reference: DDPM default 1, DDIM off).
    pub clip_x0: Option<f32>,
}

/// Where the noise comes from.
pub enum Noise<'a> {
    /// Philox stream `seed` on the GPU (offset 0 for x_T, 1 + i for step i).
    Seeded(u64),
    /// Given per-step noise values (one per step; steps without noise ignore theirs): graph
    /// inputs the batch planner fills from its CPU noise source, or another RNG's values to
    /// reproduce its run.
    Injected(&'a [ValueId]),
}

/// One unrolled step's scalars.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepPlan {
    pub t: i64,
    pub t_prev: i64,
    pub alpha_bar: f64,
    pub alpha_bar_prev: f64,
    /// Standard deviation of the noise this step adds (0: no noise input).
    pub sigma: f64,
    pub beta: f64,
}

/// Values of one built step (for parity checks of the loop).
#[derive(Debug, Clone, Copy)]
pub struct StepValues {
    pub model_cond: ValueId,
    pub model_uncond: Option<ValueId>,
    pub x0: ValueId,
    pub x_prev: ValueId,
}

/// CPU-side cost of a sample: graph building, compilation, recording, the submit call, and
/// the wait for the result (on lavapipe the submit itself may run part of the work).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct SampleTiming {
    pub steps: usize,
    pub build_ms: f64,
    pub compile_ms: f64,
    pub encode_ms: f64,
    pub submit_ms: f64,
    pub gpu_wait_ms: f64,
    pub dispatches: usize,
    /// The compiled loop's peak device memory (the memory plan's arena high-water mark).
    pub peak_bytes: u64,
}

impl SampleTiming {
    /// CPU work per step once compiled: recording its dispatches, what a step costs the host
    /// at run time (there is no per-step submit or readback).
    pub fn cpu_ms_per_step(&self) -> f64 {
        self.encode_ms / self.steps.max(1) as f64
    }

    /// Graph building + compilation + recording, per step (compilation is paid once per
    /// graph; pipelines are cached across graphs).
    pub fn cpu_total_ms_per_step(&self) -> f64 {
        (self.build_ms + self.compile_ms + self.encode_ms) / self.steps.max(1) as f64
    }
}

pub struct Sampler {
    pub cfg: SamplerConfig,
}

impl Sampler {
    pub fn new(cfg: SamplerConfig) -> Result<Self> {
        if !(cfg.guidance.is_finite() && cfg.guidance >= 0.0) {
            return Err(Error::Invalid(format!(
                "guidance weight must be finite and >= 0, got {}",
                cfg.guidance
            )));
        }
        if let Method::Ddim { eta, steps } = cfg.method {
            if !(0.0..=1.0).contains(&eta) {
                return Err(Error::Invalid(format!(
                    "DDIM eta must be in [0, 1], got {eta}"
                )));
            }
            ddim_timesteps(cfg.schedule.len(), steps)?;
        }
        Ok(Sampler { cfg })
    }

    pub fn guided(&self) -> bool {
        self.cfg.guidance != 0.0
    }

    /// The unrolled steps, high noise first.
    pub fn plan(&self) -> Vec<StepPlan> {
        let s = &self.cfg.schedule;
        let pairs: Vec<(i64, i64)> = match self.cfg.method {
            Method::Ddim { steps, .. } => {
                ddim_timesteps(s.len(), steps).expect("checked in Sampler::new")
            }
            Method::Ddpm => (0..s.len() as i64).rev().map(|t| (t, t - 1)).collect(),
        };
        pairs
            .into_iter()
            .map(|(t, t_prev)| {
                let sigma = match self.cfg.method {
                    Method::Ddim { eta, .. } => s.ddim_sigma(t, t_prev, eta),
                    Method::Ddpm => s.ddpm_std(t as usize),
                };
                StepPlan {
                    t,
                    t_prev,
                    alpha_bar: s.alpha_bar(t),
                    alpha_bar_prev: s.alpha_bar(t_prev),
                    sigma,
                    beta: s.betas[t as usize],
                }
            })
            .collect()
    }

    /// Appends the whole loop from `x_t` (x_T) to the graph; returns the final x0 latents and
    /// every step's values.
    pub fn build(
        &self,
        g: &mut Graph,
        model: &dyn Denoiser,
        x_t: ValueId,
        noise: &Noise,
    ) -> Result<(ValueId, Vec<StepValues>)> {
        let desc = g.desc(x_t).clone();
        let plan = self.plan();
        if let Noise::Injected(v) = noise {
            if v.len() < plan.len() {
                return Err(Error::Invalid(format!(
                    "injected noise: {} values for {} steps",
                    v.len(),
                    plan.len()
                )));
            }
        }
        let mut x = x_t;
        let mut values = Vec::with_capacity(plan.len());
        for (i, p) in plan.iter().enumerate() {
            let (cond, uncond) = model.denoise(g, x, p.t, self.guided())?;
            let uncond = if self.guided() {
                Some(uncond.ok_or_else(|| {
                    Error::Invalid(
                        "guided sampling: the denoiser returned no unconditional output".into(),
                    )
                })?)
            } else {
                None
            };
            let z = if p.sigma > 0.0 {
                Some(match noise {
                    Noise::Seeded(seed) => {
                        let op =
                            RandomNormal::new(desc.shape.clone(), desc.dtype, *seed, 1 + i as u64);
                        g.op(&format!("step{i}.noise"), op, &[])?
                    }
                    Noise::Injected(v) => v[i],
                })
            } else {
                None
            };
            let (x_prev, x0) = self.append_step(g, i, p, x, cond, uncond, z)?;
            values.push(StepValues {
                model_cond: cond,
                model_uncond: uncond,
                x0,
                x_prev,
            });
            x = x_prev;
        }
        Ok((x, values))
    }

    /// Appends step `i`'s update: x_t and the model outputs (uncond iff guided) to
    /// (x_prev, x0). `noise` is read only where the step's sigma is > 0.
    #[allow(clippy::too_many_arguments)]
    pub fn append_step(
        &self,
        g: &mut Graph,
        i: usize,
        p: &StepPlan,
        x: ValueId,
        cond: ValueId,
        uncond: Option<ValueId>,
        noise: Option<ValueId>,
    ) -> Result<(ValueId, ValueId)> {
        if uncond.is_some() != self.guided() {
            return Err(Error::Invalid(format!(
                "step {i}: an unconditional output is needed exactly when guidance is on (w = {})",
                self.cfg.guidance
            )));
        }
        let guidance = self.guided().then_some((1.0 + self.cfg.guidance) as f32);
        let noise = match (p.sigma > 0.0, noise) {
            (false, _) => None,
            (true, Some(z)) => Some(z),
            (true, None) => {
                return Err(Error::Invalid(format!(
                    "step {i} (t = {}) adds noise but none was given",
                    p.t
                )))
            }
        };
        let ins = StepInputs {
            x_t: x,
            model_out: cond,
            model_out_uncond: uncond,
            noise,
        };
        let outs = self.step_node(g, i, p, guidance, ins)?;
        Ok((outs[0], outs[1]))
    }

    fn step_node(
        &self,
        g: &mut Graph,
        i: usize,
        p: &StepPlan,
        guidance: Option<f32>,
        ins: StepInputs<ValueId>,
    ) -> Result<Vec<ValueId>> {
        let name = format!("step{i}.update");
        match self.cfg.method {
            Method::Ddim { .. } => {
                let op = DdimStep {
                    alpha_bar_t: p.alpha_bar as f32,
                    alpha_bar_prev: p.alpha_bar_prev as f32,
                    eta_sigma: p.sigma as f32,
                    objective: self.cfg.objective,
                    clip_x0: self.cfg.clip_x0,
                    guidance,
                    write_x0: true,
                };
                let ins = ins.positional(op.name(), &op.input_slots())?;
                g.op_multi(&name, op, &ins)
            }
            Method::Ddpm => {
                let op = DdpmStep {
                    alpha_bar_t: p.alpha_bar as f32,
                    alpha_bar_prev: p.alpha_bar_prev as f32,
                    beta_t: p.beta as f32,
                    objective: self.cfg.objective,
                    clip_x0: self.cfg.clip_x0,
                    variance: Variance::FixedSmall,
                    guidance,
                    write_x0: true,
                };
                let ins = ins.positional(op.name(), &op.input_slots())?;
                g.op_multi(&name, op, &ins)
            }
        }
    }

    /// Draws x_T from `seed`, runs the whole loop as one submit and returns x0 [shape].
    /// `prepare` adds the model's conditioning to the graph and returns the denoiser.
    pub fn sample<'m>(
        &self,
        gpu: &Gpu,
        shape: &[usize],
        dtype: DType,
        seed: u64,
        prepare: impl FnOnce(&mut Graph) -> Result<Box<dyn Denoiser + 'm>>,
    ) -> Result<(HostTensor, SampleTiming)> {
        let t0 = Instant::now();
        let mut g = Graph::new();
        let model = prepare(&mut g)?;
        let x_t = g.op(
            "x_T",
            RandomNormal::new(shape.to_vec(), dtype, seed, 0),
            &[],
        )?;
        let (x0, _) = self.build(&mut g, model.as_ref(), x_t, &Noise::Seeded(seed))?;
        g.output("x0", x0);
        let t1 = Instant::now();
        let exe = g.compile(gpu)?;
        let t2 = Instant::now();
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("sample"),
            });
        exe.encode(&mut encoder);
        let commands = encoder.finish();
        let t3 = Instant::now();
        gpu.queue.submit([commands]);
        let t4 = Instant::now();
        let out = exe.output("x0")?.download(gpu)?;
        let t5 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let timing = SampleTiming {
            steps: self.plan().len(),
            build_ms: ms(t0, t1),
            compile_ms: ms(t1, t2),
            encode_ms: ms(t2, t3),
            submit_ms: ms(t3, t4),
            gpu_wait_ms: ms(t4, t5),
            dispatches: exe.dispatch_count(),
            peak_bytes: exe.memory().peak_bytes(),
        };
        Ok((out, timing))
    }
}

/// CPU reference of one step, written from the reference's formulas in f64 (not from the
/// kernel's coefficients): returns (x_prev, x0). `noise` is used only where sigma > 0.
pub fn cpu_step(
    cfg: &SamplerConfig,
    p: &StepPlan,
    x_t: &HostTensor,
    cond: &HostTensor,
    uncond: Option<&HostTensor>,
    noise: Option<&HostTensor>,
) -> (HostTensor, HostTensor) {
    let (ab, abp) = (p.alpha_bar, p.alpha_bar_prev);
    let (sa, s1) = (ab.sqrt(), (1.0 - ab).sqrt());
    let to_x0_eps = |m: f64, x: f64| match cfg.objective {
        Objective::Eps => ((x - s1 * m) / sa, m),
        Objective::V => (sa * x - s1 * m, sa * m + s1 * x),
    };
    let w = cfg.guidance;
    let n = x_t.numel();
    let mut xp = Vec::with_capacity(n);
    let mut x0s = Vec::with_capacity(n);
    for i in 0..n {
        let x = x_t.data[i] as f64;
        let (mut x0, mut eps) = to_x0_eps(cond.data[i] as f64, x);
        if let Some(u) = uncond {
            let (_, eps_u) = to_x0_eps(u.data[i] as f64, x);
            eps = (1.0 + w) * eps - w * eps_u;
            x0 = (x - s1 * eps) / sa;
        }
        if let Some(c) = cfg.clip_x0 {
            x0 = x0.clamp(-c as f64, c as f64);
            eps = (x - sa * x0) / s1;
        }
        let z = noise.map_or(0.0, |z| z.data[i] as f64);
        let next = match cfg.method {
            Method::Ddim { .. } => {
                let sig = p.sigma;
                abp.sqrt() * x0 + (1.0 - abp - sig * sig).max(0.0).sqrt() * eps + sig * z
            }
            Method::Ddpm => {
                let c1 = p.beta * abp.sqrt() / (1.0 - ab);
                let c2 = (1.0 - abp) * (1.0 - p.beta).sqrt() / (1.0 - ab);
                c1 * x0 + c2 * x + p.sigma * z
            }
        };
        xp.push(next as f32);
        x0s.push(x0 as f32);
    }
    let mk = |d| HostTensor::new(x_t.shape.clone(), d).expect("same shape");
    (mk(xp), mk(x0s))
}
