"""Latent diffusion training for psi (active region, F=1) and phi (planner, F=6): v objective,
cosine schedule, T=100, the instruction's MiniLM vector added to the time embedding and
dropped to all zeros with p=0.1 (the unconditional branch of classifier-free guidance).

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


class DiffusionTask(Task):
    def __init__(self, name, cfg: UNetConfig, target, conds, text, p_uncond: float = 0.1, summary=None):
        """target [N, F, C, h, w] clean latents; conds: [N, C, h, w] each, in cfg.cond order after
        x_t; text [N, 384] sentence vectors."""
        self.name, self.cfg = name, cfg
        if len(conds) != len(cfg.cond) - 1:
            raise ValueError(f"{name}: {len(conds)} conditions for cond {cfg.cond}")
        if target.shape[1] != cfg.frames:
            raise ValueError(f"{name}: target has {target.shape[1]} frames, config {cfg.frames}")
        self.target = target.float()
        self.conds = [c.float() for c in conds]
        self.text = text.float()
        self.p_uncond = p_uncond
        ac = make_schedule(cfg.schedule, cfg.timesteps)["alphas_cumprod"]
        self.sqrt_ab = ac.sqrt().float()
        self.sqrt_1mab = (1 - ac).sqrt().float()
        self._summary = summary or {}

    def build(self):
        return UNet(self.cfg)

    def batch(self, gen, size):
        n = self.target.shape[0]
        idx = torch.randint(0, n, (size,), generator=gen)
        t = torch.randint(0, self.cfg.timesteps, (size,), generator=gen)
        noise = torch.randn(self.target[idx].shape, generator=gen)
        keep = (torch.rand(size, generator=gen) >= self.p_uncond).float()[:, None]
        return idx, t, noise, keep

    def loss(self, model, batch, gen):
        idx, t, noise, keep = batch
        x0 = self.target[idx]
        a = self.sqrt_ab[t].view(-1, 1, 1, 1, 1)
        s = self.sqrt_1mab[t].view(-1, 1, 1, 1, 1)
        x_t = a * x0 + s * noise
        v = a * noise - s * x0
        inp = build_input(x_t, *[c[idx] for c in self.conds])
        out = model(inp, t, text_emb=self.text[idx] * keep)
        return Fn.mse_loss(out.float(), v)

    def summary(self):
        return {"clips": int(self.target.shape[0]), "cond": self.cfg.cond, "p_uncond": self.p_uncond, **self._summary}
