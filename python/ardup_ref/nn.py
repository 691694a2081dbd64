"""Building blocks shared by the ARDuP networks (ADM/AVDC `nn.py` counterparts).

Internal video layout of the UNet blocks is NCFHW ([B, C, F, H, W]) like AVDC,
so that a 5-D GroupNorm spans all frames. The public UNet entry point takes
and returns the engine's [B, F, C, H, W] layout (see unet.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as Fn


# ---------------------------------------------------------------------------
# timestep_embedding
# ---------------------------------------------------------------------------
def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """ADM sinusoid: [cos(t f_i), sin(t f_i)], f_i = exp(-ln(max_period) i / half).

    Cosine first and `half` (not half-1) in the denominator: this is the
    guided-diffusion/AVDC convention, which differs from CompVis/DDPM.
    t is used as given (AVDC passes the integer step 0..T-1, not rescaled).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.to(torch.float32)[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        # Odd widths get one zero column, as in ADM.
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


# ---------------------------------------------------------------------------
# GroupNorm32
# ---------------------------------------------------------------------------
class GroupNorm32(nn.GroupNorm):
    """GroupNorm whose statistics are taken in fp32 whatever the input dtype.

    On a 5-D [B, C, F, H, W] input the groups span C/G x F x H x W, i.e. all
    frames together (the AVDC ResBlock behaviour).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.float()).type(x.dtype)


def normalization(channels: int, groups: int = 32, eps: float = 1e-5) -> GroupNorm32:
    return GroupNorm32(groups, channels, eps=eps)


# ---------------------------------------------------------------------------
# PseudoConv3d (AVDC nn.Conv3d replacement)
# ---------------------------------------------------------------------------
class PseudoConv3d(nn.Module):
    """Per-frame 2-D conv, then (only for k > 1) a k=3 conv over frames.

    Keys: `spatial_conv.{weight [O, I, k, k], bias}` and
    `temporal_conv.{weight [O, O, 3], bias}`. The temporal conv uses symmetric
    zero padding of 1 (AVDC's comment says causal but its padding is not), and
    is initialised to identity with zero bias so an untrained temporal path is
    a no-op. With F=1 only its centre tap contributes, but it still applies.
    """

    def __init__(self, cin: int, cout: int, kernel_size: int, stride: int = 1):
        super().__init__()
        self.kernel_size = kernel_size
        self.spatial_conv = nn.Conv2d(cin, cout, kernel_size, stride=stride, padding=kernel_size // 2)
        if kernel_size > 1:
            self.temporal_conv = nn.Conv1d(cout, cout, 3, padding=1)
            with torch.no_grad():
                self.temporal_conv.weight.zero_()
                self.temporal_conv.weight[:, :, 1] = torch.eye(cout)
                self.temporal_conv.bias.zero_()
        else:
            self.temporal_conv = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, f, h, w = x.shape
        y = self.spatial_conv(x.permute(0, 2, 1, 3, 4).reshape(b * f, c, h, w))
        co, ho, wo = y.shape[1:]
        y = y.reshape(b, f, co, ho, wo)
        if self.temporal_conv is not None:
            # [B, F, C, H, W] -> [(B H W), C, F]: one sequence over frames per pixel.
            t = y.permute(0, 3, 4, 2, 1).reshape(b * ho * wo, co, f)
            t = self.temporal_conv(t)
            y = t.reshape(b, ho, wo, co, f).permute(0, 4, 3, 1, 2)
        return y.permute(0, 2, 1, 3, 4).contiguous()


class FrameConv2d(nn.Conv2d):
    """Plain ADM conv (keys `weight`, `bias` directly) applied to every frame.

    Used when a config turns temporal convs off (e.g. the F=1 active-region
    generator), so that plain guided-diffusion key names result.
    """

    def __init__(self, cin: int, cout: int, kernel_size: int, stride: int = 1):
        super().__init__(cin, cout, kernel_size, stride=stride, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, f, h, w = x.shape
        y = super().forward(x.permute(0, 2, 1, 3, 4).reshape(b * f, c, h, w))
        return y.reshape(b, f, *y.shape[1:]).permute(0, 2, 1, 3, 4).contiguous()


def video_conv(cin: int, cout: int, kernel_size: int, stride: int = 1, temporal: bool = True) -> nn.Module:
    if temporal:
        return PseudoConv3d(cin, cout, kernel_size, stride)
    return FrameConv2d(cin, cout, kernel_size, stride)


# ---------------------------------------------------------------------------
# attention kernels (QKVAttentionLegacy / QKVAttention with GLIDE kv prefix)
# ---------------------------------------------------------------------------
def split_heads(x: torch.Tensor, n_heads: int, parts: int, order: str):
    """Split a [N, parts*H*ch, L] projection into `parts` tensors [N*H, ch, L].

    order "legacy": channel axis is [head][part][ch] (QKVAttentionLegacy, AVDC).
    order "new":    channel axis is [part][head][ch] (QKVAttention).
    """
    n, width, length = x.shape
    ch = width // (parts * n_heads)
    if order == "legacy":
        return x.reshape(n * n_heads, parts * ch, length).split(ch, dim=1)
    if order == "new":
        return tuple(p.reshape(n * n_heads, ch, length) for p in x.chunk(parts, dim=1))
    raise ValueError(f"unknown attention order {order!r}")


def qkv_attention(
    qkv: torch.Tensor,
    n_heads: int,
    order: str,
    encoder_kv: torch.Tensor | None = None,
    encoder_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """ADM attention on qkv [N, 3*H*ch, L] -> [N, H*ch, L].

    q and k are each scaled by ch^-1/4 (ADM's numerically safer split of
    1/sqrt(ch)); softmax in fp32. If `encoder_kv` [N, 2*H*ch, S] is given its
    keys/values are prepended (GLIDE), split in the same `order` as qkv;
    `encoder_mask` [N, S] (1 = keep) masks padded text tokens.
    """
    n, _, length = qkv.shape
    q, k, v = split_heads(qkv, n_heads, 3, order)
    ch = q.shape[1]
    if encoder_kv is not None:
        ek, ev = split_heads(encoder_kv, n_heads, 2, order)
        k = torch.cat([ek, k], dim=-1)
        v = torch.cat([ev, v], dim=-1)
    scale = 1.0 / math.sqrt(math.sqrt(ch))
    w = torch.einsum("bct,bcs->bts", q * scale, k * scale)
    if encoder_kv is not None and encoder_mask is not None:
        s = encoder_kv.shape[-1]
        keep = torch.cat(
            [encoder_mask.to(torch.bool), torch.ones(n, k.shape[-1] - s, dtype=torch.bool, device=k.device)], dim=1
        )
        keep = keep.repeat_interleave(n_heads, dim=0)[:, None, :]
        w = w.masked_fill(~keep, float("-inf"))
    w = torch.softmax(w.float(), dim=-1).type(w.dtype)
    a = torch.einsum("bts,bcs->bct", w, v)
    return a.reshape(n, -1, length)
