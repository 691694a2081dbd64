//! DDPM and DDIM update kernels (eps and v objectives, x0 clipping, classifier-free guidance mix).
//!
//! The per-step scalars (alpha_bar_t, alpha_bar_prev, beta_t, sigma_t, guidance) are op fields,
//! computed on the CPU by the schedule; the planner turns them into the coefficients of one
//! fused elementwise kernel, so a step reads each input once and writes x_prev (and optionally
//! the predicted x0) once.
//!
//! Inputs of the step ops ([`StepInputs`]), in order: x_t, model_out, [model_out_uncond when
//! `guidance` is set], [noise when the step's standard deviation is > 0]. With guidance,
//! model_out is the conditional prediction and the model output used is uncond + w (cond -
//! uncond).

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::inputs::{op_inputs, SlotOrder};
use super::random::{binding_chunks, chunk_range, workgroup_size};
use super::{common_dtype, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{BindingKind, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "sampler";

/// What the model predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Objective {
    /// The added noise eps.
    Eps,
    /// v = sqrt(ab_t) eps - sqrt(1 - ab_t) x0 (Salimans & Ho, progressive distillation).
    V,
}

/// DDPM step variance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variance {
    /// Posterior variance beta_t (1 - ab_prev) / (1 - ab_t).
    FixedSmall,
    /// beta_t.
    FixedLarge,
}

uniform_struct! {
    #[derive(Default)]
    struct Params {
        n: u32,
        base: u32,
        guidance: f32,
        clip: f32,
        a: f32,
        s: f32,
        c_x0: f32,
        c_eps: f32,
        c_xt: f32,
        c_z: f32,
        _pad: [u32; 2],
    }
}

/// x_t, model output, uncond model output, noise (absent ones bound to x_t), x_prev.
const STEP_BINDINGS: &[BindingKind] = &[ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite];
/// The step's bindings, then x0.
const STEP_X0_BINDINGS: &[BindingKind] =
    &[ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite, ReadWrite];
/// cond, uncond, the mix.
const CFG_BINDINGS: &[BindingKind] = &[ReadOnly, ReadOnly, ReadWrite];
/// Each kernel pair: whole vec4 groups, then the scalar tail.
const STEP: (Kernel<Params>, Kernel<Params>) = (
    Kernel::new(SHADER, "step4", STEP_BINDINGS),
    Kernel::new(SHADER, "step", STEP_BINDINGS),
);
const STEP_X0: (Kernel<Params>, Kernel<Params>) = (
    Kernel::new(SHADER, "step_x0_4", STEP_X0_BINDINGS),
    Kernel::new(SHADER, "step_x0", STEP_X0_BINDINGS),
);
const CFG: (Kernel<Params>, Kernel<Params>) = (
    Kernel::new(SHADER, "cfg4", CFG_BINDINGS),
    Kernel::new(SHADER, "cfg", CFG_BINDINGS),
);

pub const KERNELS: &[KernelContract] = &[
    STEP.0.contract(),
    STEP.1.contract(),
    STEP_X0.0.contract(),
    STEP_X0.1.contract(),
    CFG.0.contract(),
    CFG.1.contract(),
];

/// (x0, eps) predicted from x_t and the model output, the CPU reference of `predict` in the
/// shader, written from the definitions: x_t = sqrt(ab) x0 + sqrt(1 - ab) eps.
pub fn predict_x0_eps(
    objective: Objective,
    alpha_bar_t: f32,
    clip_x0: Option<f32>,
    x_t: f32,
    model: f32,
) -> (f32, f32) {
    let (a, s) = (alpha_bar_t.sqrt(), (1.0 - alpha_bar_t).sqrt());
    let (x0, eps) = match objective {
        Objective::Eps => ((x_t - s * model) / a, model),
        Objective::V => (a * x_t - s * model, s * x_t + a * model),
    };
    match clip_x0 {
        Some(c) => {
            let x0 = x0.clamp(-c, c);
            (x0, (x_t - a * x0) / s)
        }
        None => (x0, eps),
    }
}

fn cfg_mix(w: f32, cond: f32, uncond: f32) -> f32 {
    uncond + w * (cond - uncond)
}

/// Every input has `inputs[0]`'s shape and one float storage dtype.
fn check_same(op: &str, inputs: &[TensorDesc], names: &[&str]) -> Result<DType> {
    if inputs.len() != names.len() {
        return Err(Error::shape(
            op,
            format!(
                "expects {} inputs ({}), got {}",
                names.len(),
                names.join(", "),
                inputs.len()
            ),
        ));
    }
    let dtype = common_dtype(op, inputs)?;
    if dtype == DType::U32 {
        return Err(Error::shape(op, "expected f32 or f16 storage, found u32"));
    }
    for (d, name) in inputs.iter().zip(names).skip(1) {
        if d.shape != inputs[0].shape {
            return Err(Error::shape(
                op,
                format!(
                    "{name} must match {}: expected {:?}, found {:?}",
                    names[0], inputs[0].shape, d.shape
                ),
            ));
        }
    }
    if inputs[0].numel() > u32::MAX as usize / 2 {
        return Err(Error::shape(
            op,
            format!(
                "expected at most 2^31 elements, found {:?}",
                inputs[0].shape
            ),
        ));
    }
    Ok(dtype)
}

/// Chunked vec4 + tail dispatches of an elementwise entry pair over `n` elements; every binding
/// takes the same element range.
fn elementwise_plan(
    gpu: &Gpu,
    desc: &TensorDesc,
    kernels: (Kernel<Params>, Kernel<Params>),
    binds: &[Bind],
    params: Params,
    constants: &[(&str, f64)],
) -> KernelPlan {
    let n = desc.numel();
    let es = desc.dtype.size();
    let wg = workgroup_size(gpu);
    let chunks = binding_chunks(
        n,
        es,
        gpu.limits.max_storage_buffer_binding_size,
        gpu.limits.min_storage_buffer_offset_alignment as u64,
    );
    let mut dispatches = Vec::new();
    for &(first, count) in &chunks {
        let range = chunk_range(&chunks, (first, count), n, es);
        let make = |kernel: Kernel<Params>, n: usize, base: usize, threads: usize| {
            let p = Params {
                n: n as u32,
                base: base as u32,
                ..params
            };
            let mut d = kernel
                .dispatch(desc.dtype, &p)
                .constant("WG", wg as f64)
                .workgroups(grid(gpu, threads.div_ceil(wg as usize) as u64));
            for (k, v) in constants {
                d = d.constant(k, *v);
            }
            for b in binds {
                d = d.bind(match range {
                    Some((o, s)) => b.clone().range(o, s),
                    None => b.clone(),
                });
            }
            d
        };
        let whole = count / 4 * 4;
        if whole > 0 {
            dispatches.push(make(kernels.0, whole, 0, whole / 4));
        }
        if count > whole {
            dispatches.push(make(kernels.1, count - whole, whole, count - whole).label("tail"));
        }
    }
    KernelPlan {
        dispatches,
        ..KernelPlan::default()
    }
}

fn elementwise_cost(inputs: &[TensorDesc], outputs: &[TensorDesc], flops_per: f64) -> Cost {
    Cost {
        flops: inputs.first().map_or(0, |d| d.numel()) as f64 * flops_per,
        ..Cost::memory(inputs, outputs)
    }
}

/// Classifier-free guidance: cond, uncond -> uncond + guidance (cond - uncond).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CfgMix {
    pub guidance: f32,
}

impl Op for CfgMix {
    fn name(&self) -> &'static str {
        "cfg_mix"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        check_same(self.name(), inputs, &["cond", "uncond"])?;
        Ok(vec![inputs[0].clone()])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let params = Params {
            guidance: self.guidance,
            ..Default::default()
        };
        let binds = [Bind::input(0), Bind::input(1), Bind::output(0)];
        Ok(elementwise_plan(gpu, &inputs[0], CFG, &binds, params, &[]))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (c, u) = (inputs[0], inputs[1]);
        let data = c
            .data
            .iter()
            .zip(&u.data)
            .map(|(&c, &u)| cfg_mix(self.guidance, c, u))
            .collect();
        Ok(vec![HostTensor::new(c.shape.clone(), data)?])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        elementwise_cost(inputs, outputs, 3.0)
    }
}

op_inputs! {
    /// A step op's inputs by role (see the module doc).
    pub struct StepInputs<T> {
        x_t: T,
        model_out: T,
        /// With `guidance`.
        model_out_uncond: Option<T>,
        /// Where the step's standard deviation is > 0.
        noise: Option<T>,
    }
}

/// What a step kernel computes, in shader terms: the affine update's coefficients and flags.
#[derive(Debug, Clone, Copy)]
struct Update {
    alpha_bar_t: f64,
    c_x0: f64,
    c_eps: f64,
    c_xt: f64,
    c_z: f64,
    objective: Objective,
    clip_x0: Option<f32>,
    guidance: Option<f32>,
    write_x0: bool,
}

impl Update {
    fn has_noise(&self) -> bool {
        self.c_z > 0.0
    }

    /// The position of each input: the one place guidance and noise decide them.
    fn input_slots(&self) -> StepInputs<usize> {
        let mut slot = SlotOrder::new();
        StepInputs {
            x_t: slot.required(),
            model_out: slot.required(),
            model_out_uncond: slot.optional(self.guidance.is_some()),
            noise: slot.optional(self.has_noise()),
        }
    }

    fn infer(&self, op: &str, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let slots = self.input_slots();
        let x = slots.take(op, inputs)?.x_t;
        check_same(op, inputs, &slots.names())?;
        let outs = if self.write_x0 { 2 } else { 1 };
        Ok(vec![x.clone(); outs])
    }

    fn plan(&self, op: &str, gpu: &Gpu, inputs: &[TensorDesc]) -> Result<KernelPlan> {
        let slots = self.input_slots();
        let x = slots.take(op, inputs)?.x_t;
        let ab = self.alpha_bar_t;
        let params = Params {
            guidance: self.guidance.unwrap_or(1.0),
            clip: self.clip_x0.unwrap_or(0.0),
            a: ab.sqrt() as f32,
            s: (1.0 - ab).sqrt() as f32,
            c_x0: self.c_x0 as f32,
            c_eps: self.c_eps as f32,
            c_xt: self.c_xt as f32,
            c_z: self.c_z as f32,
            ..Default::default()
        };
        let mut binds = vec![
            Bind::input(slots.x_t),
            Bind::input(slots.model_out),
            Bind::input(slots.model_out_uncond.unwrap_or(slots.x_t)),
            Bind::input(slots.noise.unwrap_or(slots.x_t)),
            Bind::output(0),
        ];
        let mut kernels = STEP;
        if self.write_x0 {
            binds.push(Bind::output(1));
            kernels = STEP_X0;
        }
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let constants = [
            ("OBJECTIVE", flag(self.objective == Objective::V)),
            ("CLIP", flag(self.clip_x0.is_some())),
            ("HAS_UNCOND", flag(self.guidance.is_some())),
            ("HAS_NOISE", flag(self.has_noise())),
        ];
        Ok(elementwise_plan(
            gpu, x, kernels, &binds, params, &constants,
        ))
    }

    /// Runs `f(x_t, model, noise) -> (x_prev, x0)` per element after the guidance mix.
    fn cpu(
        &self,
        op: &str,
        inputs: &[&HostTensor],
        f: impl Fn(f32, f32, f32) -> (f32, f32),
    ) -> Result<Vec<HostTensor>> {
        let ins = self.input_slots().take(op, inputs)?.copied();
        let x = ins.x_t;
        let mut xp = Vec::with_capacity(x.numel());
        let mut x0 = Vec::with_capacity(x.numel());
        for i in 0..x.numel() {
            let m = match (ins.model_out_uncond, self.guidance) {
                (Some(u), Some(w)) => cfg_mix(w, ins.model_out.data[i], u.data[i]),
                _ => ins.model_out.data[i],
            };
            let z = ins.noise.map_or(0.0, |z| z.data[i]);
            let (a, b) = f(x.data[i], m, z);
            xp.push(a);
            x0.push(b);
        }
        let mut outs = vec![HostTensor::new(x.shape.clone(), xp)?];
        if self.write_x0 {
            outs.push(HostTensor::new(x.shape.clone(), x0)?);
        }
        Ok(outs)
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let mut per = 4.0 + 7.0;
        if self.guidance.is_some() {
            per += 3.0;
        }
        if self.clip_x0.is_some() {
            per += 5.0;
        }
        elementwise_cost(inputs, outputs, per)
    }
}

fn check_alpha_bars(op: &str, ab_t: f32, ab_prev: f32) -> Result<()> {
    if !(ab_t > 0.0 && ab_t < 1.0 && ab_prev > 0.0 && ab_prev <= 1.0) {
        return Err(Error::shape(
            op,
            format!(
                "expected 0 < alpha_bar_t < 1 and 0 < alpha_bar_prev <= 1, found {ab_t} and {ab_prev}"
            ),
        ));
    }
    Ok(())
}

fn check_clip(op: &str, clip: Option<f32>) -> Result<()> {
    match clip {
        Some(c) if !(c > 0.0 && c.is_finite()) => Err(Error::shape(
            op,
            format!("expected a positive finite clip_x0, found {c}"),
        )),
        _ => Ok(()),
    }
}

/// One DDIM step (Song et al. 2021, eq. 12):
/// x_prev = sqrt(ab_prev) x0 + sqrt(1 - ab_prev - sigma^2) eps + sigma noise.
/// `eta_sigma` is sigma_t itself (eta times the DDPM posterior standard deviation), so 0 gives
/// the deterministic sampler and needs no noise input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    pub alpha_bar_t: f32,
    pub alpha_bar_prev: f32,
    pub eta_sigma: f32,
    pub objective: Objective,
    /// Clamp the predicted x0 to [-c, c] (and recompute eps from it).
    pub clip_x0: Option<f32>,
    /// Fuses classifier-free guidance with this weight: an extra uncond model-output input.
    pub guidance: Option<f32>,
    /// Also output the predicted x0.
    pub write_x0: bool,
}

impl DdimStep {
    /// The position of each input (see [`StepInputs`]).
    pub fn input_slots(&self) -> StepInputs<usize> {
        self.update().input_slots()
    }

    fn update(&self) -> Update {
        let (ab, abp, sig) = (
            self.alpha_bar_t as f64,
            self.alpha_bar_prev as f64,
            self.eta_sigma as f64,
        );
        Update {
            alpha_bar_t: ab,
            c_x0: abp.sqrt(),
            c_eps: (1.0 - abp - sig * sig).max(0.0).sqrt(),
            c_xt: 0.0,
            c_z: sig,
            objective: self.objective,
            clip_x0: self.clip_x0,
            guidance: self.guidance,
            write_x0: self.write_x0,
        }
    }

    fn check(&self) -> Result<()> {
        let op = "ddim_step";
        check_alpha_bars(op, self.alpha_bar_t, self.alpha_bar_prev)?;
        check_clip(op, self.clip_x0)?;
        let room = 1.0 - self.alpha_bar_prev;
        let sig2 = self.eta_sigma * self.eta_sigma;
        // A relative slack absorbs rounding in a sigma computed at exactly eta = 1.
        if self.eta_sigma.is_nan() || self.eta_sigma < 0.0 || sig2 > room * (1.0 + 1e-5) + 1e-12 {
            return Err(Error::shape(
                op,
                format!(
                    "expected 0 <= sigma^2 <= 1 - alpha_bar_prev = {room}, found sigma = {}",
                    self.eta_sigma
                ),
            ));
        }
        Ok(())
    }
}

impl Op for DdimStep {
    fn name(&self) -> &'static str {
        "ddim_step"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        self.check()?;
        self.update().infer(self.name(), inputs)
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        self.update().plan(self.name(), gpu, inputs)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (abp, sig) = (self.alpha_bar_prev, self.eta_sigma);
        let dir = (1.0 - abp - sig * sig).max(0.0).sqrt();
        self.update().cpu(self.name(), inputs, |x, m, z| {
            let (x0, eps) = predict_x0_eps(self.objective, self.alpha_bar_t, self.clip_x0, x, m);
            (abp.sqrt() * x0 + dir * eps + sig * z, x0)
        })
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        self.update().cost(inputs, outputs)
    }
}

/// One ancestral DDPM step (Ho et al. 2020): the posterior mean
/// coef1 x0 + coef2 x_t, coef1 = beta_t sqrt(ab_prev) / (1 - ab_t),
/// coef2 = (1 - ab_prev) sqrt(1 - beta_t) / (1 - ab_t), plus sqrt(var) noise. The last step
/// (t = 0, signalled by alpha_bar_prev = 1) adds no noise and takes no noise input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdpmStep {
    pub alpha_bar_t: f32,
    pub alpha_bar_prev: f32,
    pub beta_t: f32,
    pub objective: Objective,
    pub clip_x0: Option<f32>,
    pub variance: Variance,
    pub guidance: Option<f32>,
    pub write_x0: bool,
}

impl DdpmStep {
    /// The step's noise variance (0 at t = 0).
    pub fn variance_value(&self) -> f32 {
        if self.alpha_bar_prev >= 1.0 {
            return 0.0;
        }
        match self.variance {
            Variance::FixedSmall => {
                self.beta_t * (1.0 - self.alpha_bar_prev) / (1.0 - self.alpha_bar_t)
            }
            Variance::FixedLarge => self.beta_t,
        }
    }

    /// The position of each input (see [`StepInputs`]).
    pub fn input_slots(&self) -> StepInputs<usize> {
        self.update().input_slots()
    }

    fn update(&self) -> Update {
        let (ab, abp, beta) = (
            self.alpha_bar_t as f64,
            self.alpha_bar_prev as f64,
            self.beta_t as f64,
        );
        Update {
            alpha_bar_t: ab,
            c_x0: beta * abp.sqrt() / (1.0 - ab),
            c_eps: 0.0,
            c_xt: (1.0 - abp) * (1.0 - beta).sqrt() / (1.0 - ab),
            c_z: (self.variance_value() as f64).sqrt(),
            objective: self.objective,
            clip_x0: self.clip_x0,
            guidance: self.guidance,
            write_x0: self.write_x0,
        }
    }

    fn check(&self) -> Result<()> {
        let op = "ddpm_step";
        check_alpha_bars(op, self.alpha_bar_t, self.alpha_bar_prev)?;
        check_clip(op, self.clip_x0)?;
        if !(self.beta_t > 0.0 && self.beta_t < 1.0) {
            return Err(Error::shape(
                op,
                format!("expected 0 < beta_t < 1, found {}", self.beta_t),
            ));
        }
        Ok(())
    }
}

impl Op for DdpmStep {
    fn name(&self) -> &'static str {
        "ddpm_step"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        self.check()?;
        self.update().infer(self.name(), inputs)
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        self.update().plan(self.name(), gpu, inputs)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let (ab, abp, beta) = (self.alpha_bar_t, self.alpha_bar_prev, self.beta_t);
        let coef1 = beta * abp.sqrt() / (1.0 - ab);
        let coef2 = (1.0 - abp) * (1.0 - beta).sqrt() / (1.0 - ab);
        let sd = self.variance_value().sqrt();
        self.update().cpu(self.name(), inputs, |x, m, z| {
            let (x0, _) = predict_x0_eps(self.objective, ab, self.clip_x0, x, m);
            (coef1 * x0 + coef2 * x + sd * z, x0)
        })
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        self.update().cost(inputs, outputs)
    }
}
