"""KL-VAE f=4 (torch_cpu.md config e) on single frames: L1 + a small KL.

The KL weight is LDM's 1e-6 on their scale: LDM sums the L1 over pixels and the KL over latent
elements per image; here the L1 is a per-pixel mean, so the KL sum is divided by the pixel
count, which keeps the same balance. Training uses a posterior sample (LDM); the exported
encoder and the latent cache use the posterior mean.
"""

from __future__ import annotations

import numpy as np
import torch

from ..data import active_images, to_unit_range
from ..vae import AutoencoderKL, VAEConfig
from .common import Task

KL_WEIGHT = 1e-6


def default_vae_config() -> VAEConfig:
    """DefaultConfigs::ardup().vae in src/pipeline/models.rs, trained at unit latent scale."""
    return VAEConfig(block_out_channels=[32, 64, 128], layers_per_block=1, latent_channels=4, scaling_factor=1.0)


def edge_l1(rec: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean |difference| of horizontal and vertical pixel differences: penalises blurred edges."""
    dx = lambda t: t[..., :, 1:] - t[..., :, :-1]  # noqa: E731
    dy = lambda t: t[..., 1:, :] - t[..., :-1, :]  # noqa: E731
    return 0.5 * ((dx(rec) - dx(x)).abs().mean() + (dy(rec) - dy(x)).abs().mean())


def foreground_mask(x: torch.Tensor, threshold: float = 0.1) -> torch.Tensor:
    """[N, 1, S, S] 1.0 where a pixel differs from its frame's per-channel median (the table) by
    more than `threshold` (in [-1, 1] units) in any channel: objects, bowls, boxes and the arm."""
    bg = x.flatten(2).median(dim=2).values[..., None, None]
    return ((x - bg).abs().amax(1, keepdim=True) > threshold).to(x.dtype)


def vae_loss(model: AutoencoderKL, x: torch.Tensor, noise: torch.Tensor, edge_weight: float = 0.0,
             fg_weight: float = 0.0) -> tuple:
    """-> (total, l1, kl per image). x [N, 3, S, S] in [-1, 1]; noise like the latent.

    fg_weight > 0 weights the L1 of non-table pixels (1 + fg_weight) times, normalised so the
    loss stays a per-pixel mean. The scenes are mostly empty table, so a plain L1 is satisfied
    by blurred, desaturated 6-px objects (step 2000: 1.7 levels over frames, 28.7 on the moved
    objects, red blocks decoded orange); the instructions name objects by colour.
    edge_weight > 0 adds an edge term, the cheap stand-in for LDM's perceptual loss.
    """
    mean, logvar = model.encode_moments(x)
    z = mean + torch.exp(0.5 * logvar) * noise
    rec = model.decoder(model.post_quant_conv(z)).float()
    err = (rec - x).abs()
    if fg_weight > 0:
        w = 1.0 + fg_weight * foreground_mask(x)
        l1 = (err * w).mean() / w.mean()
    else:
        l1 = err.mean()
    mean, logvar = mean.float(), logvar.float()
    kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).flatten(1).sum(1).mean()
    pixels = x[0].numel()
    total = l1 + KL_WEIGHT * kl / pixels
    if edge_weight > 0:
        total = total + edge_weight * edge_l1(rec, x)
    return total, l1, kl


def crop_windows(x: torch.Tensor, crop: int, p_foreground: float, gen: torch.Generator) -> torch.Tensor:
    """[N, 3, H, W] -> [N, 3, crop, crop]: per image, with probability p_foreground a window
    centred (then clamped inside the frame) on a uniformly drawn foreground pixel, otherwise a
    uniform window. Images without foreground get a uniform window."""
    n, _, h, w = x.shape
    fg = foreground_mask(x)[:, 0].flatten(1)  # [N, H*W]
    use_fg = torch.rand(n, generator=gen) < p_foreground
    top = torch.randint(0, h - crop + 1, (n,), generator=gen)
    left = torch.randint(0, w - crop + 1, (n,), generator=gen)
    has_fg = fg.sum(1) > 0
    pick = use_fg & has_fg
    if pick.any():
        centre = torch.multinomial(fg[pick], 1, generator=gen)[:, 0]
        top[pick] = (centre // w - crop // 2).clamp(0, h - crop)
        left[pick] = (centre % w - crop // 2).clamp(0, w - crop)
    return torch.stack([x[i, :, t : t + crop, l : l + crop] for i, (t, l) in enumerate(zip(top.tolist(), left.tolist()))])


class VAETask(Task):
    name = "vae"

    def __init__(self, frames_u8: np.ndarray, cfg: VAEConfig | None = None, summary: dict | None = None,
                 edge_weight: float = 0.0, fg_weight: float = 0.0, crop: int = 0, crop_fg: float = 0.0,
                 full_frac: float = 0.0):
        """frames_u8 [M, S, S, 3]: the training frames (all frames of the training clips).

        crop > 0 trains on crop x crop windows (a multiple of the downsample factor; the VAE is
        fully convolutional and its attention size-agnostic), each centred on a random
        foreground pixel with probability crop_fg, else placed uniformly. Pixel cost is what
        limits CPU training, and the table is learnt in a few hundred steps: object-centred
        windows spend the pixels on the objects the instructions name. With probability
        full_frac a step instead takes whole frames, as many as hold the same pixels: the
        encoder and decoder normalise each image over all its pixels (group norm), so a model
        that only saw object-rich windows shifted the table colour of whole frames (crops only,
        step 2000: 14.3 levels off over whole frames, 15.5 on the moved objects)."""
        self.frames = torch.from_numpy(np.ascontiguousarray(frames_u8))
        self.edge_weight = edge_weight
        self.fg_weight = fg_weight
        self.cfg = cfg or default_vae_config()
        self._summary = summary or {}
        f = self.cfg.downsample_factor
        side = self.frames.shape[1]
        if crop and (crop % f or not f <= crop <= side):
            raise ValueError(f"vae crop {crop}: expected a multiple of the downsample factor {f} in [{f}, {side}]")
        if not 0.0 <= crop_fg <= 1.0:
            raise ValueError(f"vae crop_fg {crop_fg}: expected a probability in [0, 1]")
        if not 0.0 <= full_frac <= 1.0:
            raise ValueError(f"vae full_frac {full_frac}: expected a probability in [0, 1]")
        self.crop, self.crop_fg, self.full_frac = (0 if crop == side else crop), crop_fg, full_frac

    def build(self):
        return AutoencoderKL(self.cfg)

    def batch(self, gen, size):
        crop = self.crop
        if crop and self.full_frac > 0 and float(torch.rand((), generator=gen)) < self.full_frac:
            side = self.frames.shape[1]
            size, crop = max(1, size * crop * crop // (side * side)), 0
        idx = torch.randint(0, self.frames.shape[0], (size,), generator=gen)
        x = to_unit_range(self.frames[idx])
        if crop:
            x = crop_windows(x, crop, self.crop_fg, gen)
        f = self.cfg.downsample_factor
        noise = torch.randn((size, self.cfg.latent_channels, x.shape[-2] // f, x.shape[-1] // f), generator=gen)
        return x, noise

    def loss(self, model, batch, gen):
        x, noise = batch
        total, _, _ = vae_loss(model, x, noise, self.edge_weight, self.fg_weight)
        return total

    def summary(self):
        return {"frames": int(self.frames.shape[0]), "edge_weight": self.edge_weight, "fg_weight": self.fg_weight,
                "crop": self.crop, "crop_fg": self.crop_fg, "full_frac": self.full_frac, **self._summary}


@torch.no_grad()
def encode_frames(model: AutoencoderKL, frames_u8, batch: int = 256) -> torch.Tensor:
    """u8 [M, S, S, 3] -> posterior-mean latents [M, C, h, w] times the model's scaling_factor."""
    model.eval()
    out = []
    for i in range(0, len(frames_u8), batch):
        out.append(model.encode(to_unit_range(frames_u8[i : i + batch])).float())
    return torch.cat(out)


@torch.no_grad()
def reconstruct(model: AutoencoderKL, frames_u8) -> torch.Tensor:
    """u8 [M, S, S, 3] -> reconstructions in [-1, 1], [M, 3, S, S] (posterior mean)."""
    model.eval()
    x = to_unit_range(frames_u8)
    return model.decode(model.encode(x)).clamp(-1, 1)


def latent_std(latents: torch.Tensor) -> float:
    """One std over all latent elements (LDM's scale_factor = 1/std of the first batch; here of many)."""
    return float(latents.double().std())


def tiny_vae_config() -> VAEConfig:
    """A few-thousand-parameter VAE of the same structure, for tests and smoke runs."""
    return VAEConfig(block_out_channels=[8, 16, 16], layers_per_block=1, latent_channels=4, norm_num_groups=8, scaling_factor=1.0)


class DecoderTask(Task):
    """Fine-tunes the decoder of a trained VAE so that it also renders active-region images
    o = x0 M + white (1 - M). The VAE saw only tabletop frames, and it decodes an all-white
    image grey (mean 0.33 of 1), so `plan`'s decoded active region was unreadable. The encoder
    (and quant_conv) is frozen: every latent, and so every model trained on the latents (psi,
    the planners, the IDM), stays valid. Each sample is an o image with probability `o_frac`,
    else a tabletop frame, so frames keep their quality; whole images (group norm sees the
    whole picture), the same foreground-weighted L1 as the VAE."""

    name = "vae_decoder"

    def __init__(self, base: AutoencoderKL, frames_u8: np.ndarray, o_u8: np.ndarray, o_frac: float = 0.5,
                 fg_weight: float = 10.0, summary: dict | None = None):
        if len(o_u8) == 0:
            raise ValueError("vae_decoder: no active-region images (run the label stage first)")
        if not 0.0 < o_frac < 1.0:
            raise ValueError(f"vae_decoder o_frac {o_frac}: expected a probability in (0, 1)")
        self.base = base
        self.frames = torch.from_numpy(np.ascontiguousarray(frames_u8))
        self.o = torch.from_numpy(np.ascontiguousarray(o_u8))
        self.o_frac, self.fg_weight = o_frac, fg_weight
        self.cfg = base.cfg
        self._summary = summary or {}

    def build(self):
        import copy

        model = copy.deepcopy(self.base)
        for module in (model.encoder, model.quant_conv):
            for p in module.parameters():
                p.requires_grad_(False)
        return model

    def batch(self, gen, size):
        is_o = torch.rand(size, generator=gen) < self.o_frac
        f_idx = torch.randint(0, self.frames.shape[0], (size,), generator=gen)
        o_idx = torch.randint(0, self.o.shape[0], (size,), generator=gen)
        imgs = torch.where(is_o[:, None, None, None], self.o[o_idx], self.frames[f_idx])
        x = to_unit_range(imgs)
        f = self.cfg.downsample_factor
        noise = torch.randn((size, self.cfg.latent_channels, x.shape[-2] // f, x.shape[-1] // f), generator=gen)
        return x, noise

    def loss(self, model, batch, gen):
        x, noise = batch
        total, _, _ = vae_loss(model, x, noise, fg_weight=self.fg_weight)
        return total

    def summary(self):
        return {"frames": int(self.frames.shape[0]), "active_images": int(self.o.shape[0]), "o_frac": self.o_frac,
                "fg_weight": self.fg_weight, "frozen": ["encoder", "quant_conv"], **self._summary}


@torch.no_grad()
def white_decode_mean(model: AutoencoderKL, side: int) -> float:
    """Mean of the decoded all-white image in [0, 1] (1.0 is right)."""
    white = np.full((1, side, side, 3), 255, np.uint8)
    return float(((reconstruct(model, white) + 1) / 2).mean())


@torch.no_grad()
def region_roundtrip_iou(model: AutoencoderKL, x0_u8: np.ndarray, masks: np.ndarray, thresh: float = 0.1) -> float:
    """Mean IoU of the region read back from decoded o images (pixels not near white) against
    the masks the o images were made from."""
    o = active_images(x0_u8, masks)
    rec = ((reconstruct(model, o) + 1) / 2).permute(0, 2, 3, 1).numpy()
    pred = (1.0 - rec).mean(-1) > thresh
    gt = masks != 0
    inter = (pred & gt).reshape(len(gt), -1).sum(1)
    union = (pred | gt).reshape(len(gt), -1).sum(1)
    return float(np.where(union == 0, 1.0, inter / np.maximum(union, 1)).mean())
