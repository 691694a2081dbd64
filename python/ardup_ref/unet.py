"""Config-driven ADM/AVDC latent UNet for the ARDuP active-region generator
(psi, F=1) and video planner (phi, F=H=6).

Key names follow openai/guided-diffusion `UNetModel` as AVDC uses it
(models.md section 2.6): `time_embed.{0,2}`, `input_blocks.N.M.*`,
`middle_block.{0,1,2}.*`, `output_blocks.N.M.*`, `out.{0,2}.*`, with
`.spatial_conv.` / `.temporal_conv.` infixes when temporal convs are on and
plain `.weight` otherwise. Additions, both optional:
  * `text_proj.{weight [4mc, text_emb_dim], bias}`: pooled text vector added to
    the time embedding (AVDC adds its text vector there too).
  * `<attn>.encoder_kv.{weight [2C, text_ctx_dim, 1], bias}`: GLIDE key/value
    prefix from text tokens in every spatial attention block.
  * temporal attention blocks `<block>.M.{norm,qkv,proj_out}` placed right
    after each spatial attention block in the same TimestepEmbedSequential.

Layout: `UNet.forward` takes x as [B, F, C, H, W] (the Rust engine's clip
layout, frames outer) and returns [B, F, out_channels, H, W]. Internally it
permutes once to AVDC's [B, C, F, H, W] and back at the end; inner-layer
fixtures are permuted back to [B, F, C, H, W] by the fixture script.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as Fn

from .nn import normalization, qkv_attention, timestep_embedding, video_conv


@dataclass
class UNetConfig:
    in_channels: int = 12
    out_channels: int = 4
    model_channels: int = 32
    channel_mult: list = field(default_factory=lambda: [1, 2, 2])
    num_res_blocks: int = 1
    attention_ds: list = field(default_factory=lambda: [2, 4])  # downsample factors
    num_head_channels: int = 32
    attention_order: str = "legacy"  # "legacy" ([head][q|k|v][ch]) or "new"
    scale_shift_norm: bool = False
    temporal_conv: bool = True
    temporal_attention: bool = False
    frames: int = 6
    norm_groups: int = 32
    norm_eps: float = 1e-5
    text_emb_dim: int = 0  # pooled text vector added to emb; 0 = off
    text_ctx_dim: int = 0  # token states as kv prefix; 0 = off
    # Conditioning and diffusion settings travel with the weights (models.md 9.4).
    cond: list = field(default_factory=lambda: ["x_t", "active_region", "x0"])
    objective: str = "v"
    schedule: str = "cosine"
    timesteps: int = 100
    latent_channels: int = 4

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "UNetConfig":
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


# ---------------------------------------------------------------------------
# TimestepEmbedSequential
# ---------------------------------------------------------------------------
class TimestepEmbedSequential(nn.Sequential):
    """Sequential that hands emb to ResBlocks and text context to attention."""

    def forward(self, x, emb, ctx=None):
        for layer in self:
            if isinstance(layer, ResBlock):
                x = layer(x, emb)
            elif isinstance(layer, AttentionBlock):
                x = layer(x, ctx)
            else:
                x = layer(x)
        return x


# ---------------------------------------------------------------------------
# ResBlock
# ---------------------------------------------------------------------------
class ResBlock(nn.Module):
    """GN -> SiLU -> conv3; + emb (added, or scale-shift); GN -> SiLU -> conv3; + skip.

    GroupNorm here is 5-D, so statistics span all frames. The skip is a 1x1
    conv without temporal part when widths differ (AVDC: k=1 has none).
    """

    def __init__(self, ch, emb_ch, out_ch, cfg: UNetConfig):
        super().__init__()
        self.scale_shift = cfg.scale_shift_norm
        g, eps, tc = cfg.norm_groups, cfg.norm_eps, cfg.temporal_conv
        self.in_layers = nn.Sequential(normalization(ch, g, eps), nn.SiLU(), video_conv(ch, out_ch, 3, temporal=tc))
        self.emb_layers = nn.Sequential(nn.SiLU(), nn.Linear(emb_ch, 2 * out_ch if self.scale_shift else out_ch))
        # Index 2 is dropout in ADM; kept (p=0) so out_layers.3 keeps its name.
        self.out_layers = nn.Sequential(
            normalization(out_ch, g, eps), nn.SiLU(), nn.Dropout(0.0), video_conv(out_ch, out_ch, 3, temporal=tc)
        )
        self.skip_connection = nn.Identity() if ch == out_ch else video_conv(ch, out_ch, 1, temporal=tc)

    def forward(self, x, emb):
        h = self.in_layers(x)
        e = self.emb_layers(emb)[:, :, None, None, None]
        if self.scale_shift:
            norm, rest = self.out_layers[0], self.out_layers[1:]
            scale, shift = e.chunk(2, dim=1)
            h = rest(norm(h) * (1 + scale) + shift)
        else:
            h = self.out_layers(h + e)
        return self.skip_connection(x) + h


# ---------------------------------------------------------------------------
# AttentionBlock (spatial, per frame; optional GLIDE text prefix)
# ---------------------------------------------------------------------------
class AttentionBlock(nn.Module):
    """Self-attention over H*W within each frame.

    Frames are folded into the batch before the GroupNorm, so here the norm
    is per frame (AVDC). qkv and proj_out are Conv1d(k=1) as in ADM.
    """

    def __init__(self, ch, cfg: UNetConfig):
        super().__init__()
        self.n_heads = ch // cfg.num_head_channels
        self.order = cfg.attention_order
        self.norm = normalization(ch, cfg.norm_groups, cfg.norm_eps)
        self.qkv = nn.Conv1d(ch, 3 * ch, 1)
        self.encoder_kv = nn.Conv1d(cfg.text_ctx_dim, 2 * ch, 1) if cfg.text_ctx_dim else None
        self.proj_out = nn.Conv1d(ch, ch, 1)

    def forward(self, x, ctx=None):
        b, c, f, h, w = x.shape
        xf = x.permute(0, 2, 1, 3, 4).reshape(b * f, c, h * w)
        qkv = self.qkv(self.norm(xf))
        ekv, mask = None, None
        if self.encoder_kv is not None and ctx is not None:
            tokens, mask = ctx  # tokens [B, E, S] (NCL), mask [B, S] or None
            ekv = self.encoder_kv(tokens).repeat_interleave(f, dim=0)
            mask = None if mask is None else mask.repeat_interleave(f, dim=0)
        a = self.proj_out(qkv_attention(qkv, self.n_heads, self.order, ekv, mask))
        y = (xf + a).reshape(b, f, c, h, w).permute(0, 2, 1, 3, 4)
        return y.contiguous()


# ---------------------------------------------------------------------------
# TemporalAttentionBlock
# ---------------------------------------------------------------------------
class TemporalAttentionBlock(nn.Module):
    """Self-attention over the F frames at each spatial position.

    The GroupNorm is taken on the 5-D tensor (all frames and pixels), as
    diffusers' TransformerTemporalModel does; no positional embedding (the
    temporal convs already give frame order). Same qkv order and scaling as
    the spatial block. Keys: norm, qkv [3C, C, 1], proj_out [C, C, 1].
    """

    def __init__(self, ch, cfg: UNetConfig):
        super().__init__()
        self.n_heads = ch // cfg.num_head_channels
        self.order = cfg.attention_order
        self.norm = normalization(ch, cfg.norm_groups, cfg.norm_eps)
        self.qkv = nn.Conv1d(ch, 3 * ch, 1)
        self.proj_out = nn.Conv1d(ch, ch, 1)

    def forward(self, x):
        b, c, f, h, w = x.shape
        n = self.norm(x)
        seq = n.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, f)
        a = self.proj_out(qkv_attention(self.qkv(seq), self.n_heads, self.order))
        a = a.reshape(b, h, w, c, f).permute(0, 3, 4, 1, 2)
        return (x + a).contiguous()


# ---------------------------------------------------------------------------
# Downsample / Upsample
# ---------------------------------------------------------------------------
class Downsample(nn.Module):
    """Stride (1,2,2) conv, symmetric padding 1 (ADM), temporal conv included."""

    def __init__(self, ch, cfg: UNetConfig):
        super().__init__()
        self.op = video_conv(ch, ch, 3, stride=2, temporal=cfg.temporal_conv)

    def forward(self, x):
        return self.op(x)


class Upsample(nn.Module):
    """Nearest x2 on H and W (frames kept), then a 3x3 (pseudo-3D) conv."""

    def __init__(self, ch, cfg: UNetConfig):
        super().__init__()
        self.conv = video_conv(ch, ch, 3, temporal=cfg.temporal_conv)

    def forward(self, x):
        x = Fn.interpolate(x, scale_factor=(1, 2, 2), mode="nearest")
        return self.conv(x)


# ---------------------------------------------------------------------------
# UNet
# ---------------------------------------------------------------------------
class UNet(nn.Module):
    def __init__(self, cfg: UNetConfig):
        super().__init__()
        self.cfg = cfg
        mc = cfg.model_channels
        emb_ch = 4 * mc
        tc = cfg.temporal_conv
        self.time_embed = nn.Sequential(nn.Linear(mc, emb_ch), nn.SiLU(), nn.Linear(emb_ch, emb_ch))
        self.text_proj = nn.Linear(cfg.text_emb_dim, emb_ch) if cfg.text_emb_dim else None

        def attn_layers(ch):
            layers = [AttentionBlock(ch, cfg)]
            if cfg.temporal_attention:
                layers.append(TemporalAttentionBlock(ch, cfg))
            return layers

        ch = mc * cfg.channel_mult[0]
        self.input_blocks = nn.ModuleList([TimestepEmbedSequential(video_conv(cfg.in_channels, ch, 3, temporal=tc))])
        skip_chs = [ch]
        ds = 1
        for level, mult in enumerate(cfg.channel_mult):
            for _ in range(cfg.num_res_blocks):
                layers = [ResBlock(ch, emb_ch, mult * mc, cfg)]
                ch = mult * mc
                if ds in cfg.attention_ds:
                    layers += attn_layers(ch)
                self.input_blocks.append(TimestepEmbedSequential(*layers))
                skip_chs.append(ch)
            if level != len(cfg.channel_mult) - 1:
                self.input_blocks.append(TimestepEmbedSequential(Downsample(ch, cfg)))
                skip_chs.append(ch)
                ds *= 2

        # The middle block always has attention (ADM).
        self.middle_block = TimestepEmbedSequential(
            ResBlock(ch, emb_ch, ch, cfg), *attn_layers(ch), ResBlock(ch, emb_ch, ch, cfg)
        )

        self.output_blocks = nn.ModuleList()
        for level, mult in list(enumerate(cfg.channel_mult))[::-1]:
            for i in range(cfg.num_res_blocks + 1):
                skip = skip_chs.pop()
                layers = [ResBlock(ch + skip, emb_ch, mc * mult, cfg)]
                ch = mc * mult
                if ds in cfg.attention_ds:
                    layers += attn_layers(ch)
                if level and i == cfg.num_res_blocks:
                    layers.append(Upsample(ch, cfg))
                    ds //= 2
                self.output_blocks.append(TimestepEmbedSequential(*layers))

        self.out = nn.Sequential(
            normalization(ch, cfg.norm_groups, cfg.norm_eps), nn.SiLU(), video_conv(ch, cfg.out_channels, 3, temporal=tc)
        )

    def embed(self, t, text_emb=None):
        emb = self.time_embed(timestep_embedding(t, self.cfg.model_channels))
        if self.text_proj is not None and text_emb is not None:
            emb = emb + self.text_proj(text_emb)
        return emb

    def forward(self, x, t, text_emb=None, text_tokens=None, text_mask=None):
        """x [B, F, Cin, H, W]; t [B]; text_emb [B, D]; text_tokens [B, S, E]; text_mask [B, S].

        Returns [B, F, out_channels, H, W].
        """
        emb = self.embed(t, text_emb)
        ctx = None
        if text_tokens is not None:
            ctx = (text_tokens.transpose(1, 2), text_mask)
        h = x.permute(0, 2, 1, 3, 4)
        hs = []
        for block in self.input_blocks:
            h = block(h, emb, ctx)
            hs.append(h)
        h = self.middle_block(h, emb, ctx)
        for block in self.output_blocks:
            h = block(torch.cat([h, hs.pop()], dim=1), emb, ctx)  # [h, skip] order
        return self.out(h).permute(0, 2, 1, 3, 4).contiguous()


def build_input(x_t: torch.Tensor, *conds: torch.Tensor) -> torch.Tensor:
    """Channel-concatenate per-frame noisy latents with per-clip conditions.

    x_t [B, F, C, H, W]; each cond [B, C', H, W] is repeated over F frames.
    psi: build_input(o_t, z_x0) -> [B, 1, 8, H, W];
    phi: build_input(x_t, z_o, z_x0) -> [B, 6, 12, H, W] (the paper's dual
    concatenation; order noisy, active region, first frame).
    """
    f = x_t.shape[1]
    parts = [x_t] + [c[:, None].expand(-1, f, -1, -1, -1) for c in conds]
    return torch.cat(parts, dim=2)
