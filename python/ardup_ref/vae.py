"""SD-family KL autoencoder (diffusers `AutoencoderKL` key names) and a
TAESD-style preview decoder (diffusers `AutoencoderTiny` decoder names).

Images are [N, 3, H, W] in [-1, 1]; latents are [N, latent_channels, H/f, W/f]
with f = 2^(len(block_out_channels)-1). Clips in [B, F, C, H, W] are encoded
by folding frames into N (each frame is independent in the VAE).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as Fn


@dataclass
class VAEConfig:
    in_channels: int = 3
    out_channels: int = 3
    block_out_channels: list = field(default_factory=lambda: [32, 64, 128])  # 3 levels: f=4
    layers_per_block: int = 1  # encoder; the decoder has layers_per_block + 1 (LDM)
    latent_channels: int = 4
    norm_num_groups: int = 32
    norm_eps: float = 1e-6
    scaling_factor: float = 0.18215
    mid_block_add_attention: bool = True
    image_range: str = "-1..1"

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    def to_dict(self) -> dict:
        """The fields, plus what diffusers' AutoencoderKL config needs and cannot infer (block
        types, activation), so the metadata is a complete `config.json` for that class."""
        d = dataclasses.asdict(self)
        d["downsample_factor"] = self.downsample_factor
        n = len(self.block_out_channels)
        d["down_block_types"] = ["DownEncoderBlock2D"] * n
        d["up_block_types"] = ["UpDecoderBlock2D"] * n
        d["act_fn"] = "silu"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "VAEConfig":
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


# ---------------------------------------------------------------------------
# ResnetBlock2D
# ---------------------------------------------------------------------------
class ResnetBlock2D(nn.Module):
    """norm1 -> SiLU -> conv1 -> norm2 -> SiLU -> conv2, + shortcut (no time emb)."""

    def __init__(self, cin, cout, groups, eps):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin, eps=eps)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, cout, eps=eps)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        # diffusers `conv_shortcut` == CompVis `nin_shortcut` (1x1).
        self.conv_shortcut = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x):
        h = self.conv1(Fn.silu(self.norm1(x)))
        h = self.conv2(Fn.silu(self.norm2(h)))
        if self.conv_shortcut is not None:
            x = self.conv_shortcut(x)
        return x + h


# ---------------------------------------------------------------------------
# Attention (mid block, single head)
# ---------------------------------------------------------------------------
class Attention(nn.Module):
    """Single-head self-attention over H*W with 1/sqrt(C) scaling.

    Keys `group_norm`, `to_q`, `to_k`, `to_v` (Linear [C, C]), `to_out.0`.
    CompVis stores these as 1x1 Conv2d [C, C, 1, 1] under q/k/v/proj_out.
    """

    def __init__(self, ch, groups, eps):
        super().__init__()
        self.group_norm = nn.GroupNorm(groups, ch, eps=eps)
        self.to_q = nn.Linear(ch, ch)
        self.to_k = nn.Linear(ch, ch)
        self.to_v = nn.Linear(ch, ch)
        self.to_out = nn.ModuleList([nn.Linear(ch, ch)])

    def forward(self, x):
        n, c, h, w = x.shape
        t = self.group_norm(x).reshape(n, c, h * w).transpose(1, 2)  # [N, HW, C]
        q, k, v = self.to_q(t), self.to_k(t), self.to_v(t)
        a = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c), dim=-1) @ v
        a = self.to_out[0](a)
        return x + a.transpose(1, 2).reshape(n, c, h, w)


class MidBlock(nn.Module):
    def __init__(self, ch, groups, eps, attention=True):
        super().__init__()
        self.resnets = nn.ModuleList([ResnetBlock2D(ch, ch, groups, eps), ResnetBlock2D(ch, ch, groups, eps)])
        self.attentions = nn.ModuleList([Attention(ch, groups, eps)]) if attention else None

    def forward(self, x):
        x = self.resnets[0](x)
        if self.attentions is not None:
            x = self.attentions[0](x)
        return self.resnets[1](x)


# ---------------------------------------------------------------------------
# Downsample2D / Upsample2D
# ---------------------------------------------------------------------------
class Downsample2D(nn.Module):
    """Asymmetric zero pad (0,1,0,1) (right, bottom) then 3x3 stride-2, padding 0."""

    def __init__(self, ch):
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, stride=2, padding=0)

    def forward(self, x):
        return self.conv(Fn.pad(x, (0, 1, 0, 1)))


class Upsample2D(nn.Module):
    def __init__(self, ch):
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x):
        return self.conv(Fn.interpolate(x, scale_factor=2.0, mode="nearest"))


class DownBlock(nn.Module):
    def __init__(self, cin, cout, n, groups, eps, down):
        super().__init__()
        self.resnets = nn.ModuleList([ResnetBlock2D(cin if j == 0 else cout, cout, groups, eps) for j in range(n)])
        self.downsamplers = nn.ModuleList([Downsample2D(cout)]) if down else None

    def forward(self, x):
        for r in self.resnets:
            x = r(x)
        if self.downsamplers is not None:
            x = self.downsamplers[0](x)
        return x


class UpBlock(nn.Module):
    def __init__(self, cin, cout, n, groups, eps, up):
        super().__init__()
        self.resnets = nn.ModuleList([ResnetBlock2D(cin if j == 0 else cout, cout, groups, eps) for j in range(n)])
        self.upsamplers = nn.ModuleList([Upsample2D(cout)]) if up else None

    def forward(self, x):
        for r in self.resnets:
            x = r(x)
        if self.upsamplers is not None:
            x = self.upsamplers[0](x)
        return x


# ---------------------------------------------------------------------------
# Encoder / Decoder
# ---------------------------------------------------------------------------
class Encoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        boc, g, eps = cfg.block_out_channels, cfg.norm_num_groups, cfg.norm_eps
        self.conv_in = nn.Conv2d(cfg.in_channels, boc[0], 3, padding=1)
        self.down_blocks = nn.ModuleList()
        prev = boc[0]
        for i, c in enumerate(boc):
            self.down_blocks.append(DownBlock(prev, c, cfg.layers_per_block, g, eps, down=i != len(boc) - 1))
            prev = c
        self.mid_block = MidBlock(boc[-1], g, eps, cfg.mid_block_add_attention)
        self.conv_norm_out = nn.GroupNorm(g, boc[-1], eps=eps)
        # double_z: mean and logvar channels.
        self.conv_out = nn.Conv2d(boc[-1], 2 * cfg.latent_channels, 3, padding=1)

    def forward(self, x):
        x = self.conv_in(x)
        for b in self.down_blocks:
            x = b(x)
        x = self.mid_block(x)
        return self.conv_out(Fn.silu(self.conv_norm_out(x)))


class Decoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        boc, g, eps = cfg.block_out_channels, cfg.norm_num_groups, cfg.norm_eps
        rev = list(reversed(boc))
        self.conv_in = nn.Conv2d(cfg.latent_channels, rev[0], 3, padding=1)
        self.mid_block = MidBlock(rev[0], g, eps, cfg.mid_block_add_attention)
        # diffusers index 0 = lowest resolution (CompVis `up.{L-1-i}`).
        self.up_blocks = nn.ModuleList()
        prev = rev[0]
        for i, c in enumerate(rev):
            self.up_blocks.append(UpBlock(prev, c, cfg.layers_per_block + 1, g, eps, up=i != len(rev) - 1))
            prev = c
        self.conv_norm_out = nn.GroupNorm(g, boc[0], eps=eps)
        self.conv_out = nn.Conv2d(boc[0], cfg.out_channels, 3, padding=1)

    def forward(self, z):
        x = self.mid_block(self.conv_in(z))
        for b in self.up_blocks:
            x = b(x)
        return self.conv_out(Fn.silu(self.conv_norm_out(x)))


# ---------------------------------------------------------------------------
# AutoencoderKL
# ---------------------------------------------------------------------------
class AutoencoderKL(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        L = cfg.latent_channels
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.quant_conv = nn.Conv2d(2 * L, 2 * L, 1)
        self.post_quant_conv = nn.Conv2d(L, L, 1)

    def encode_moments(self, x):
        """-> (mean, logvar) of the posterior; logvar clamped to [-30, 20] like diffusers."""
        m = self.quant_conv(self.encoder(x))
        mean, logvar = m.chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0)

    def encode(self, x, sample_noise=None):
        """Image [-1, 1] -> scaled latent (posterior mean, or mean + std*noise)."""
        mean, logvar = self.encode_moments(x)
        z = mean if sample_noise is None else mean + torch.exp(0.5 * logvar) * sample_noise
        return z * self.cfg.scaling_factor

    def decode(self, z_scaled):
        """Scaled latent -> image in about [-1, 1] (not clamped)."""
        return self.decoder(self.post_quant_conv(z_scaled / self.cfg.scaling_factor))


# ---------------------------------------------------------------------------
# TAESD-style preview decoder
# ---------------------------------------------------------------------------
@dataclass
class TAESDConfig:
    latent_channels: int = 4
    out_channels: int = 3
    channels: int = 64
    num_upsamples: int = 2  # log2(f): 2 for f=4, 3 for f=8 (original TAESD)
    blocks_per_stage: int = 3
    image_range: str = "0..1"
    input: str = "scaled_latent"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TAESDConfig":
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


class Clamp(nn.Module):
    """Soft clamp tanh(x/3)*3, TAESD's first decoder layer."""

    def forward(self, x):
        return torch.tanh(x / 3) * 3


class TAEBlock(nn.Module):
    """conv -> ReLU -> conv -> ReLU -> conv, + skip (identity or 1x1 no bias), ReLU."""

    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(),
            nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU(),
            nn.Conv2d(cout, cout, 3, padding=1),
        )
        self.skip = nn.Conv2d(cin, cout, 1, bias=False) if cin != cout else nn.Identity()
        self.fuse = nn.ReLU()

    def forward(self, x):
        return self.fuse(self.conv(x) + self.skip(x))


class TAESDDecoder(nn.Module):
    """Keys `decoder.layers.{i}.*` as in diffusers AutoencoderTiny.

    Sequence (original TAESD for num_upsamples=3): Clamp, conv(L->c), ReLU,
    then per stage [Block x n, Upsample x2, conv no bias], then Block, conv(c->3).
    Input: the scaled latent (SD latent x scaling_factor). Output: [0, 1]-range
    image (not clamped).
    """

    def __init__(self, cfg: TAESDConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        layers = [Clamp(), nn.Conv2d(cfg.latent_channels, c, 3, padding=1), nn.ReLU()]
        for _ in range(cfg.num_upsamples):
            layers += [TAEBlock(c, c) for _ in range(cfg.blocks_per_stage)]
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c, c, 3, padding=1, bias=False)]
        layers += [TAEBlock(c, c), nn.Conv2d(c, cfg.out_channels, 3, padding=1)]
        self.decoder = nn.Module()
        self.decoder.layers = nn.Sequential(*layers)

    def forward(self, z):
        return self.decoder.layers(z)
