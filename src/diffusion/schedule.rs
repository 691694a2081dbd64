//! Noise schedules in f64 and the AVDC DDIM step spacing, exactly as
//! `python/ardup_ref/diffusion.py` computes them (torch's linspace rounding included, since the
//! spacing truncates to integers and one ulp decides a timestep).

use crate::error::{Error, Result};

/// torch.linspace's formula: the first half counts up from `start`, the second half down from
/// `end`, so both endpoints are exact. Generic over f32/f64 through the closure arithmetic.
fn linspace_f64(start: f64, end: f64, n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![start];
    }
    let step = (end - start) / (n - 1) as f64;
    let half = n / 2;
    (0..n)
        .map(|i| {
            if i < half {
                start + step * i as f64
            } else {
                end - step * (n - 1 - i) as f64
            }
        })
        .collect()
}

/// The same in f32 arithmetic (torch's default dtype, used by `ddim_timesteps`).
fn linspace_f32(start: f32, end: f32, n: usize) -> Vec<f32> {
    if n == 1 {
        return vec![start];
    }
    let step = (end - start) / (n - 1) as f32;
    let half = n / 2;
    (0..n)
        .map(|i| {
            if i < half {
                start + step * i as f32
            } else {
                end - step * (n - 1 - i) as f32
            }
        })
        .collect()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScheduleKind {
    /// ADM linear betas from 1e-4 to 0.02, scaled by 1000 / T.
    Linear,
    /// Nichol & Dhariwal cosine alpha-bar with s = 0.008, betas clipped at 0.999.
    Cosine,
}

impl ScheduleKind {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "linear" => Ok(ScheduleKind::Linear),
            "cosine" => Ok(ScheduleKind::Cosine),
            other => Err(Error::Invalid(format!(
                "unknown schedule {other:?}; expected \"linear\" or \"cosine\""
            ))),
        }
    }
}

/// Per-timestep quantities (index t = 0..T-1), all f64.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    pub kind: ScheduleKind,
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    /// log of the posterior variance with the t = 0 entry (variance 0) replaced by t = 1's.
    pub posterior_log_variance_clipped: Vec<f64>,
}

fn linear_betas(t: usize) -> Vec<f64> {
    let scale = 1000.0 / t as f64;
    linspace_f64(scale * 1e-4, scale * 0.02, t)
}

fn cosine_betas(t: usize) -> Vec<f64> {
    let s = 0.008;
    let x = linspace_f64(0.0, t as f64, t + 1);
    let ac: Vec<f64> = x
        .iter()
        .map(|&x| {
            (((x / t as f64) + s) / (1.0 + s) * std::f64::consts::PI * 0.5)
                .cos()
                .powi(2)
        })
        .collect();
    let ac: Vec<f64> = ac.iter().map(|v| v / ac[0]).collect();
    (0..t)
        .map(|i| (1.0 - ac[i + 1] / ac[i]).clamp(0.0, 0.999))
        .collect()
}

impl Schedule {
    pub fn new(kind: ScheduleKind, timesteps: usize) -> Result<Self> {
        if timesteps < 2 {
            return Err(Error::Invalid(format!(
                "a schedule needs at least 2 timesteps, got {timesteps}"
            )));
        }
        let betas = match kind {
            ScheduleKind::Linear => linear_betas(timesteps),
            ScheduleKind::Cosine => cosine_betas(timesteps),
        };
        let mut alphas_cumprod = Vec::with_capacity(timesteps);
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        let mut alphas_cumprod_prev = vec![1.0];
        alphas_cumprod_prev.extend_from_slice(&alphas_cumprod[..timesteps - 1]);
        let posterior_variance: Vec<f64> = (0..timesteps)
            .map(|i| betas[i] * (1.0 - alphas_cumprod_prev[i]) / (1.0 - alphas_cumprod[i]))
            .collect();
        let posterior_log_variance_clipped = (0..timesteps)
            .map(|i| posterior_variance[i.max(1)].ln())
            .collect();
        Ok(Schedule {
            kind,
            betas,
            alphas_cumprod,
            alphas_cumprod_prev,
            posterior_variance,
            posterior_log_variance_clipped,
        })
    }

    pub fn from_name(name: &str, timesteps: usize) -> Result<Self> {
        Self::new(ScheduleKind::parse(name)?, timesteps)
    }

    pub fn len(&self) -> usize {
        self.betas.len()
    }

    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// alpha-bar at step index t; t = -1 (past the last step) is 1.
    pub fn alpha_bar(&self, t: i64) -> f64 {
        if t < 0 {
            1.0
        } else {
            self.alphas_cumprod[t as usize]
        }
    }

    /// DDIM sigma_t = eta sqrt((1 - ab_prev) / (1 - ab)) sqrt(1 - ab / ab_prev).
    pub fn ddim_sigma(&self, t: i64, t_prev: i64, eta: f64) -> f64 {
        let (ab, abp) = (self.alpha_bar(t), self.alpha_bar(t_prev));
        eta * ((1.0 - abp) / (1.0 - ab)).sqrt() * (1.0 - ab / abp).sqrt()
    }

    /// The DDPM ancestral standard deviation at t (0 at t = 0).
    pub fn ddpm_std(&self, t: usize) -> f64 {
        if t == 0 {
            0.0
        } else {
            (0.5 * self.posterior_log_variance_clipped[t]).exp()
        }
    }
}

/// AVDC DDIM pairs (t, t_prev), high noise first: linspace(-1, T-1, steps+1) in f32, truncated
/// toward zero, reversed; t_prev = -1 marks the final step (alpha-bar 1, returns x0).
pub fn ddim_timesteps(timesteps: usize, steps: usize) -> Result<Vec<(i64, i64)>> {
    if steps == 0 || steps > timesteps {
        return Err(Error::Invalid(format!(
            "DDIM steps must be in 1..={timesteps} (the schedule's length), got {steps}"
        )));
    }
    let times: Vec<i64> = linspace_f32(-1.0, (timesteps - 1) as f32, steps + 1)
        .into_iter()
        .rev()
        .map(|v| v.trunc() as i64)
        .collect();
    Ok(times.windows(2).map(|w| (w[0], w[1])).collect())
}
