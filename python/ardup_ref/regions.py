"""psi's active region as a pixel mask, the way scripts score it against the simulator's masks.

psi samples the latent of o = x0 * M + white * (1 - M); decoded, the pixels that differ from the
decoded all-white image are the region. (The VAE saw only tabletop frames in training and
decodes an all-white image grey, mean 0.33, so the reference is the decoded white image, not
white.)
"""

from __future__ import annotations

import numpy as np
import torch

from . import data as D
from .diffusion import ddim_sample, make_schedule
from .unet import build_input


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-image IoU of boolean masks [N, S, S]; 1 where both are empty."""
    inter = (a & b).reshape(len(a), -1).sum(1)
    union = (a | b).reshape(len(a), -1).sum(1)
    return np.where(union == 0, 1.0, inter / np.maximum(union, 1))


@torch.no_grad()
def decode(vae, z: torch.Tensor) -> np.ndarray:
    """Latents [N, C, h, w] -> images [N, S, S, 3] in [0, 1]."""
    return ((vae.decode(z).clamp(-1, 1) + 1) / 2).permute(0, 2, 3, 1).numpy()


@torch.no_grad()
def roundtrip(vae, images_u8: np.ndarray) -> np.ndarray:
    return decode(vae, vae.encode(D.to_unit_range(images_u8)))


def decoded_white(vae, size: int) -> np.ndarray:
    return roundtrip(vae, np.full((1, size, size, 3), 255, np.uint8))


@torch.no_grad()
def sample_regions(psi, vae, x0_u8: np.ndarray, text: torch.Tensor, steps: int, seed: int, tokens=None,
                   guidance: float = 0.0):
    """psi's DDIM sample (eta 0; no guidance by default, as `plan` runs it) of o for each first
    frame and sentence embedding -> (latents [N, C, h, w], decoded images [N, S, S, 3] in [0, 1]).
    The starting noise comes from one generator seeded with `seed`: the same for the same N.
    `tokens` (states [N, S, E], key mask [N, S]) for a psi with token conditioning. `guidance` w
    mixes in the text-dropped prediction as training drops it (sentence vector and token states
    zeroed, key mask kept): eps = (1 + w) eps_text - w eps_dropped."""
    cfg = psi.cfg
    z0 = vae.encode(D.to_unit_range(x0_u8)).float()
    g = torch.Generator().manual_seed(seed)
    x_T = torch.randn(len(z0), 1, cfg.out_channels, *z0.shape[-2:], generator=g)
    sched = make_schedule(cfg.schedule, cfg.timesteps)
    if cfg.text_ctx_dim and tokens is None:
        raise ValueError(f"psi has text_ctx_dim {cfg.text_ctx_dim}: it needs the instructions' token states")
    states, mask = tokens if cfg.text_ctx_dim else (None, None)
    dropped = (torch.zeros_like(text), None if states is None else torch.zeros_like(states))
    o_lat = ddim_sample(lambda x, t: psi(build_input(x, z0), t, text_emb=text, text_tokens=states, text_mask=mask),
                        sched, cfg.objective, x_T, steps, guidance=guidance,
                        uncond_fn=lambda x, t: psi(build_input(x, z0), t, text_emb=dropped[0],
                                                   text_tokens=dropped[1], text_mask=mask))
    return o_lat[:, 0], decode(vae, o_lat[:, 0])


def region_mask(images: np.ndarray, white: np.ndarray, thresh: float) -> np.ndarray:
    return np.abs(images - white).mean(-1) > thresh
