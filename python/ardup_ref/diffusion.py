"""DDPM/DDIM schedules and samplers as plain functions (the Rust sampler's
reference). Schedules are computed in float64 (as AVDC/ADM do) and the
sampler arithmetic runs in the dtype of x (float32 in the fixtures).

Conventions
  * t is the integer step index 0..T-1; alphas_cumprod[t] = abar_t.
  * objective "eps": model predicts noise; "v": v = sqrt(abar) eps - sqrt(1-abar) x0.
  * CFG (AVDC): eps = (1 + w) eps_cond - w eps_uncond (w=0: no guidance;
    equals eps_u + g (eps_c - eps_u) with g = 1 + w), mixed in eps space,
    x0 recomputed from the mixed eps.
  * DDIM time pairs (AVDC): linspace(-1, T-1, steps+1) truncated to int,
    reversed; t_prev = -1 means abar_prev = 1, so the last step returns x0.
"""

from __future__ import annotations

import math

import torch


# ---------------------------------------------------------------------------
# schedules
# ---------------------------------------------------------------------------
def linear_betas(T: int) -> torch.Tensor:
    """ADM linear schedule, beta from 1e-4 to 0.02 scaled by 1000/T."""
    scale = 1000.0 / T
    return torch.linspace(scale * 1e-4, scale * 0.02, T, dtype=torch.float64)


def cosine_betas(T: int, s: float = 0.008) -> torch.Tensor:
    """Nichol & Dhariwal: abar(t) = cos^2(((t/T)+s)/(1+s) pi/2) / abar(0), beta clipped at 0.999."""
    x = torch.linspace(0, T, T + 1, dtype=torch.float64)
    ac = torch.cos(((x / T) + s) / (1 + s) * math.pi * 0.5) ** 2
    ac = ac / ac[0]
    return torch.clip(1 - ac[1:] / ac[:-1], 0, 0.999)


def make_schedule(kind: str, T: int) -> dict:
    betas = {"linear": linear_betas, "cosine": cosine_betas}[kind](T)
    alphas = 1.0 - betas
    ac = torch.cumprod(alphas, dim=0)
    ac_prev = torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
    post_var = betas * (1 - ac_prev) / (1 - ac)
    return {
        "betas": betas,
        "alphas_cumprod": ac,
        "alphas_cumprod_prev": ac_prev,
        "posterior_variance": post_var,
        # ADM clips the log at t=0 (variance 0) with the t=1 value.
        "posterior_log_variance_clipped": torch.log(torch.cat([post_var[1:2], post_var[1:]])),
        "posterior_mean_coef1": betas * torch.sqrt(ac_prev) / (1 - ac),
        "posterior_mean_coef2": (1 - ac_prev) * torch.sqrt(alphas) / (1 - ac),
    }


def ddim_timesteps(T: int, steps: int) -> list[tuple[int, int]]:
    """[(t, t_prev), ...] from high to low noise, AVDC spacing."""
    if not 1 <= steps <= T:
        raise ValueError(f"steps must be in 1..{T}, got {steps}")
    times = torch.linspace(-1, T - 1, steps + 1).int().tolist()[::-1]
    return list(zip(times[:-1], times[1:]))


# ---------------------------------------------------------------------------
# objective conversions
# ---------------------------------------------------------------------------
def _abar(sched, t, like):
    if t < 0:
        return torch.ones((), dtype=like.dtype, device=like.device)
    return torch.as_tensor(float(sched["alphas_cumprod"][t]), dtype=like.dtype, device=like.device)


def to_x0_eps(objective: str, model_out, x_t, abar):
    """Model output -> (x0, eps) at noise level abar (scalar tensor)."""
    sa, s1 = torch.sqrt(abar), torch.sqrt(1 - abar)
    if objective == "eps":
        eps = model_out
        x0 = (x_t - s1 * eps) / sa
    elif objective == "v":
        x0 = sa * x_t - s1 * model_out
        eps = sa * model_out + s1 * x_t
    elif objective == "x0":
        x0 = model_out
        eps = (x_t - sa * x0) / s1
    else:
        raise ValueError(f"unknown objective {objective!r}")
    return x0, eps


def q_sample(sched, x0, t: int, noise):
    abar = _abar(sched, t, x0)
    return torch.sqrt(abar) * x0 + torch.sqrt(1 - abar) * noise


def v_target(sched, x0, t: int, noise):
    abar = _abar(sched, t, x0)
    return torch.sqrt(abar) * noise - torch.sqrt(1 - abar) * x0


def cfg_eps(eps_cond, eps_uncond, w: float):
    return (1 + w) * eps_cond - w * eps_uncond


# ---------------------------------------------------------------------------
# DDIM
# ---------------------------------------------------------------------------
def ddim_step(sched, objective, model_out, x_t, t: int, t_prev: int, eta: float = 0.0,
              noise=None, clip_x0: bool = False, model_out_uncond=None, guidance: float = 0.0):
    """One DDIM update x_t -> x_{t_prev}. Returns (x_prev, x0, eps).

    sigma = eta sqrt((1-abar_prev)/(1-abar_t)) sqrt(1-abar_t/abar_prev);
    x_prev = sqrt(abar_prev) x0 + sqrt(1-abar_prev-sigma^2) eps + sigma noise.
    If model_out_uncond is given, CFG is applied in eps space first.
    """
    abar = _abar(sched, t, x_t)
    abar_prev = _abar(sched, t_prev, x_t)
    x0, eps = to_x0_eps(objective, model_out, x_t, abar)
    if model_out_uncond is not None:
        _, eps_u = to_x0_eps(objective, model_out_uncond, x_t, abar)
        eps = cfg_eps(eps, eps_u, guidance)
        x0 = (x_t - torch.sqrt(1 - abar) * eps) / torch.sqrt(abar)
    if clip_x0:
        x0 = x0.clamp(-1, 1)
        eps = (x_t - torch.sqrt(abar) * x0) / torch.sqrt(1 - abar)
    sigma = eta * torch.sqrt((1 - abar_prev) / (1 - abar)) * torch.sqrt(1 - abar / abar_prev)
    x_prev = torch.sqrt(abar_prev) * x0 + torch.sqrt(1 - abar_prev - sigma**2) * eps
    if eta > 0:
        x_prev = x_prev + sigma * noise
    return x_prev, x0, eps


def ddim_sample(model_fn, sched, objective, x_T, steps: int, eta: float = 0.0, noises=None,
                guidance: float = 0.0, uncond_fn=None, clip_x0: bool = False, record=None):
    """DDIM loop. model_fn(x, t_tensor) -> model output; uncond_fn likewise for CFG.

    noises: list of per-step noise tensors (injected, so that a port with a
    different RNG can reproduce the run). record: optional list receiving
    dicts (t, t_prev, x_t, model_out, x0, x_prev) per step.
    """
    T = sched["alphas_cumprod"].shape[0]
    x = x_T
    for i, (t, tp) in enumerate(ddim_timesteps(T, steps)):
        tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        out = model_fn(x, tt)
        out_u = uncond_fn(x, tt) if (uncond_fn is not None and guidance != 0) else None
        nz = noises[i] if (noises is not None and eta > 0) else (torch.randn_like(x) if eta > 0 else None)
        x_prev, x0, _ = ddim_step(sched, objective, out, x, t, tp, eta, nz, clip_x0, out_u, guidance)
        if record is not None:
            record.append({"t": t, "t_prev": tp, "x_t": x, "model_out": out, "model_out_uncond": out_u, "x0": x0, "x_prev": x_prev})
        x = x_prev
    return x


# ---------------------------------------------------------------------------
# DDPM (ancestral)
# ---------------------------------------------------------------------------
def ddpm_step(sched, objective, model_out, x_t, t: int, noise=None, clip_x0: bool = True,
              model_out_uncond=None, guidance: float = 0.0):
    """One ancestral step x_t -> x_{t-1} with the posterior mean and clipped
    log-variance; x0 clamped to [-1, 1] by default (AVDC); no noise at t=0."""
    abar = _abar(sched, t, x_t)
    x0, eps = to_x0_eps(objective, model_out, x_t, abar)
    if model_out_uncond is not None:
        _, eps_u = to_x0_eps(objective, model_out_uncond, x_t, abar)
        eps = cfg_eps(eps, eps_u, guidance)
        x0 = (x_t - torch.sqrt(1 - abar) * eps) / torch.sqrt(abar)
    if clip_x0:
        x0 = x0.clamp(-1, 1)
    c1 = float(sched["posterior_mean_coef1"][t])
    c2 = float(sched["posterior_mean_coef2"][t])
    mean = c1 * x0 + c2 * x_t
    if t == 0:
        return mean, x0
    std = math.exp(0.5 * float(sched["posterior_log_variance_clipped"][t]))
    return mean + std * noise, x0
