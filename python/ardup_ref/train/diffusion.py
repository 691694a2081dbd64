"""Latent diffusion training for psi (active region, F=1) and phi (planner, F=6): v objective,
cosine schedule, T=100, the instruction's MiniLM vector added to the time embedding and
dropped to all zeros with p=0.1 (the unconditional branch of classifier-free guidance). With
`text_ctx_dim` 384 ({"unet": {"text_ctx_dim": 384}}) the instruction's MiniLM token states are
also a key/value prefix of every spatial attention block (GLIDE), zeroed with the vector when
dropped (the key mask is kept: the engine's null conditioning).

Configs are DefaultConfigs::ardup() in src/pipeline/models.rs; `cond` records the condition
order after the noisy input: psi [o_t || z0], phi [x_t || z_o || z0], phi w/o AR [x_t || z0].
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn

from ..diffusion import make_schedule
from ..unet import UNet, UNetConfig, build_input
from .common import Task

TEXT_DIM = 384
HORIZON = 6

CONDS = {
    "active_region": ["x_t", "x0"],
    "planner": ["x_t", "active_region", "x0"],
    "planner_no_ar": ["x_t", "x0"],
}


def unet_config(name: str, tiny: bool = False, latent_hw=(16, 16)) -> UNetConfig:
    """unet_config(base, frames, cond_latents, 4) of models.rs; tiny: base 8, mult (1, 2), T=20."""
    del latent_hw  # the UNet is size-agnostic; kept so callers state what they train on
    if name not in CONDS:
        raise ValueError(f"unknown diffusion model {name!r}; expected one of {', '.join(CONDS)}")
    cond = CONDS[name]
    frames = 1 if name == "active_region" else HORIZON
    base = 64 if name == "active_region" else 32
    latent = 4
    cfg = UNetConfig(
        in_channels=latent * len(cond),
        out_channels=latent,
        model_channels=base,
        channel_mult=[1, 2, 2],
        num_res_blocks=1,
        attention_ds=[2, 4],
        num_head_channels=min(32, base),
        norm_groups=min(32, base),
        frames=frames,
        temporal_conv=frames > 1,
        text_emb_dim=TEXT_DIM,
        cond=cond,
        objective="v",
        schedule="cosine",
        timesteps=100,
        latent_channels=latent,
    )
    if tiny:
        cfg.model_channels, cfg.channel_mult, cfg.attention_ds = 8, [1, 2], [2]
        cfg.num_head_channels, cfg.norm_groups, cfg.timesteps = 8, 8, 20
    return cfg


# Architecture fields a training config may change ({"planner": {"unet": {...}}}): widths,
# depth, attention and the text path. The inputs, outputs, frames and diffusion settings are
# fixed by the pipeline and stay as `unet_config` sets them.
SCALABLE = ("model_channels", "channel_mult", "num_res_blocks", "attention_ds", "num_head_channels",
            "norm_groups", "scale_shift_norm", "temporal_attention", "attention_order", "text_ctx_dim")


def scaled_config(cfg: UNetConfig, overrides: dict | None) -> UNetConfig:
    """`cfg` with the SCALABLE fields of `overrides` replaced (anything else is refused). The
    engine reads the architecture from the exported file, so a scaled model needs no Rust change."""
    if not overrides:
        return cfg
    if not isinstance(overrides, dict):
        raise ValueError(f"unet overrides: expected an object of field -> value, got {overrides!r}")
    bad = sorted(set(overrides) - set(SCALABLE))
    if bad:
        raise ValueError(f"unet overrides: {', '.join(bad)} cannot be changed; scalable fields: {', '.join(SCALABLE)}")
    d = cfg.to_dict()
    d.update(overrides)
    out = UNetConfig.from_dict(d)
    width = out.model_channels * min(out.channel_mult)
    if out.model_channels <= 0 or width % out.norm_groups or out.model_channels % out.num_head_channels:
        raise ValueError(f"unet overrides: model_channels {out.model_channels} must be a multiple of "
                         f"norm_groups {out.norm_groups} and num_head_channels {out.num_head_channels}")
    return out


class DiffusionTask(Task):
    def __init__(self, name, cfg: UNetConfig, target, conds, text, p_uncond: float = 0.1, summary=None,
                 tokens=None):
        """target [N, F, C, h, w] clean latents; conds: [N, C, h, w] each, in cfg.cond order after
        x_t; text [N, 384] sentence vectors; tokens, needed when cfg.text_ctx_dim > 0: (states
        [U, S, E], key mask [U, S], index [N] of each clip's row), one row per distinct
        instruction (prep.text_tokens)."""
        self.name, self.cfg = name, cfg
        if len(conds) != len(cfg.cond) - 1:
            raise ValueError(f"{name}: {len(conds)} conditions for cond {cfg.cond}")
        if target.shape[1] != cfg.frames:
            raise ValueError(f"{name}: target has {target.shape[1]} frames, config {cfg.frames}")
        self.target = target.float()
        self.conds = [c.float() for c in conds]
        self.text = text.float()
        if cfg.text_ctx_dim and tokens is None:
            raise ValueError(f"{name}: text_ctx_dim {cfg.text_ctx_dim} needs the instructions' token states")
        if tokens is not None and not cfg.text_ctx_dim:
            tokens = None
        if tokens is not None:
            states, mask, index = tokens
            if states.shape[-1] != cfg.text_ctx_dim or len(index) != len(self.target):
                raise ValueError(f"{name}: token states {list(states.shape)} for {len(index)} clips, "
                                 f"expected [U, S, {cfg.text_ctx_dim}] for {len(self.target)}")
            tokens = (states.float(), mask.long(), torch.as_tensor(index, dtype=torch.long))
        self.tokens = tokens
        self.p_uncond = p_uncond
        ac = make_schedule(cfg.schedule, cfg.timesteps)["alphas_cumprod"]
        self.sqrt_ab = ac.sqrt().float()
        self.sqrt_1mab = (1 - ac).sqrt().float()
        self._summary = summary or {}

    def build(self):
        return UNet(self.cfg)

    def batch(self, gen, size):
        """(x0, conds, text, t, sqrt(abar_t), sqrt(1 - abar_t), noise, (token states, key mask) or
        ()), gathered on the CPU."""
        n = self.target.shape[0]
        idx = torch.randint(0, n, (size,), generator=gen)
        t = torch.randint(0, self.cfg.timesteps, (size,), generator=gen)
        x0 = self.target[idx]
        noise = torch.randn(x0.shape, generator=gen)
        keep = (torch.rand(size, generator=gen) >= self.p_uncond).float()[:, None]
        conds = tuple(c[idx] for c in self.conds)
        a = self.sqrt_ab[t].view(-1, 1, 1, 1, 1)
        s = self.sqrt_1mab[t].view(-1, 1, 1, 1, 1)
        ctx = ()  # no None in a batch: it only holds tensors, nested in tuples
        if self.tokens is not None:
            states, mask, index = self.tokens
            row = index[idx]
            ctx = (states[row] * keep[:, :, None], mask[row])
        return x0, conds, self.text[idx] * keep, t, a, s, noise, ctx

    def loss(self, model, batch, gen):
        x0, conds, text, t, a, s, noise, ctx = batch
        x_t = a * x0 + s * noise
        v = a * noise - s * x0
        tokens, mask = ctx if ctx else (None, None)
        out = model(build_input(x_t, *conds), t, text_emb=text, text_tokens=tokens, text_mask=mask)
        return Fn.mse_loss(out.float(), v)

    def summary(self):
        return {"clips": int(self.target.shape[0]), "cond": self.cfg.cond, "p_uncond": self.p_uncond,
                "text_tokens": self.tokens is not None, **self._summary}
