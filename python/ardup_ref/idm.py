"""Latent inverse dynamics model: two adjacent frame latents -> 7-d action.

ARDuP describes it only as "conv layers with skip connections, then a linear
layer" (models.md section 5); this is our concrete, config-driven version:

  stem            Conv2d(2*C, channels[0], 3, pad 1)
  stages.{s}.blocks.{j}   residual block: norm1 GN -> SiLU -> conv1 3x3 ->
                          norm2 GN -> SiLU -> conv2 3x3, + skip (1x1 `skip`
                          only where the width changes, i.e. j == 0 and
                          channels[s-1] != channels[s])
  stages.{s}.down         Conv2d 3x3 stride 2, pad 1 (not after the last stage)
  norm_out        GN, then SiLU
  keypoints       (config `keypoints` K > 0) on stage 0's full-resolution features, before
                  its `down`: `kp_norm` GN -> SiLU -> `kp_conv` 1x1 conv to K maps ->
                  spatial soft-argmax: per map, softmax over the H*W positions and the
                  expected (x, y), each in [-1, 1] (pixel centres, x along W), as
                  [x_0, y_0, x_1, y_1, ...]. Positions come out sub-pixel, where the
                  flatten of the 4x4 map below quantises them to a quarter of the frame.
  head            Linear(channels[-1] * h * w [+ 2K], action_dim), on the C-major
                  flatten of [N, C, h, w] (index c*h*w + y*w + x), then the keypoints

Input: z [B, 2, C, H, W] (frames t, t+1 in the clip layout), concatenated on
channels in frame order; with `first_frame` z [B, 3, C, H, W] = (the clip's first frame x0, t,
t+1), because a pose target's yaw is the turn since the grasp, which two frames of an object
already carried turned cannot show (its yaw at x0 is the reference). The images are: the VAE's latents, or with `input` "frames" the RGB frames themselves
in [-1, 1] (C = 3 at the image size), where a 64 px frame shows the 3 px suction cup that a
16x16 latent blurs into a quarter of one position. Output: the *normalised* target; `denormalize`
applies y * std + mean with the per-dimension statistics stored in the
config (and so in the weights' metadata).

`target` says what the output is:
  "delta"  the action a_t between the two frames (the paper's IDM). Executed
           open-loop, the errors of a plan's six deltas add up.
  "pose"   the tool pose [x, y, z, roll, pitch, yaw, suction] at frame t+1.
           A plan's actions are the differences of consecutive poses, the
           first from the robot's pose at x0 (which a robot knows), so the tip
           lands where each frame shows it and errors do not accumulate.

`suction` says what the last output is: "regress" (the normalised suction command, MSE) or
"logit" (a pose target's suction as a classification: the logit of "on", trained with binary
cross-entropy and read as on when > 0, so a plan's suction is exactly 0 or 1).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as Fn


@dataclass
class IDMConfig:
    latent_channels: int = 4
    latent_size: list = field(default_factory=lambda: [16, 16])  # [H, W]
    channels: list = field(default_factory=lambda: [64, 64, 64])
    blocks_per_stage: int = 1
    norm_groups: int = 8
    norm_eps: float = 1e-5
    action_dim: int = 7
    action_names: list = field(
        default_factory=lambda: ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    )
    action_mean: list = field(default_factory=lambda: [0.0] * 7)
    action_std: list = field(default_factory=lambda: [1.0] * 7)
    target: str = "delta"  # "delta" | "pose", see the module docs
    keypoints: int = 0  # spatial soft-argmax keypoints on stage 0's features (0: none)
    # Outputs read from the keypoints alone (indices; with keypoints > 0): the head's weights
    # from the flattened features to them are zero and stay zero.
    keypoint_outputs: list = field(default_factory=list)
    suction: str = "regress"  # "regress" | "logit", see the module docs
    # "latents" (the VAE's, `latent_channels` of them at the latent size) or "frames" (RGB in
    # [-1, 1] at the image size: a planner's latents are decoded by the VAE first).
    input: str = "latents"
    # The stem also reads the clip's first frame (see the module docs).
    first_frame: bool = False

    @property
    def frames_in(self) -> int:
        """Frames the stem reads per action: (t, t+1), or (x0, t, t+1)."""
        return 3 if self.first_frame else 2

    @property
    def out_size(self):
        n = len(self.channels) - 1
        h, w = self.latent_size
        for _ in range(n):
            # stride-2, k3, pad1 conv: ceil(x / 2)
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w

    def to_dict(self) -> dict:
        """The fields; the keypoint and suction-logit options only when used, so a file of
        the plain architecture keeps the metadata it had before they existed."""
        d = dataclasses.asdict(self)
        if not d["keypoints"]:
            del d["keypoints"]
        if not d["keypoint_outputs"]:
            del d["keypoint_outputs"]
        if d["suction"] == "regress":
            del d["suction"]
        if d["input"] == "latents":
            del d["input"]
        if not d["first_frame"]:
            del d["first_frame"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "IDMConfig":
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


def spatial_soft_argmax(maps):
    """[B, K, H, W] -> [B, 2K]: per map, the softmax-weighted mean pixel centre (x, y), each
    in [-1, 1] (x along W), interleaved [x_0, y_0, x_1, y_1, ...]."""
    b, k, h, w = maps.shape
    p = torch.softmax(maps.float().reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)
    xs = (torch.arange(w, dtype=p.dtype, device=p.device) * 2 + 1) / w - 1
    ys = (torch.arange(h, dtype=p.dtype, device=p.device) * 2 + 1) / h - 1
    ex = (p.sum(2) * xs).sum(-1)
    ey = (p.sum(3) * ys).sum(-1)
    return torch.stack([ex, ey], dim=-1).reshape(b, 2 * k).to(maps.dtype)


def action_inputs(z_seq, first_frame: bool):
    """z_seq [B, T+1, C, H, W] -> [B, T, frames_in, C, H, W]: per action its frames (t, t+1),
    after the clip's first frame when `first_frame`."""
    pairs = [z_seq[:, :-1], z_seq[:, 1:]]
    if first_frame:
        pairs.insert(0, z_seq[:, :1].expand_as(pairs[0]))
    return torch.stack(pairs, dim=2)


class IDMResBlock(nn.Module):
    def __init__(self, cin, cout, groups, eps):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin, eps=eps)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, cout, eps=eps)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x):
        h = self.conv1(Fn.silu(self.norm1(x)))
        h = self.conv2(Fn.silu(self.norm2(h)))
        return (x if self.skip is None else self.skip(x)) + h


class IDMStage(nn.Module):
    def __init__(self, cin, cout, n, groups, eps, down):
        super().__init__()
        self.blocks = nn.ModuleList([IDMResBlock(cin if j == 0 else cout, cout, groups, eps) for j in range(n)])
        self.down = nn.Conv2d(cout, cout, 3, stride=2, padding=1) if down else None

    def forward(self, x, with_features: bool = False):
        """-> the stage's output; with_features: (output, the blocks' output before `down`)."""
        for b in self.blocks:
            x = b(x)
        out = x if self.down is None else self.down(x)
        return (out, x) if with_features else out


class LatentIDM(nn.Module):
    def __init__(self, cfg: IDMConfig):
        super().__init__()
        self.cfg = cfg
        ch = cfg.channels
        self.stem = nn.Conv2d(cfg.frames_in * cfg.latent_channels, ch[0], 3, padding=1)
        self.stages = nn.ModuleList()
        prev = ch[0]
        for s, c in enumerate(ch):
            self.stages.append(IDMStage(prev, c, cfg.blocks_per_stage, cfg.norm_groups, cfg.norm_eps, s != len(ch) - 1))
            prev = c
        self.norm_out = nn.GroupNorm(cfg.norm_groups, ch[-1], eps=cfg.norm_eps)
        h, w = cfg.out_size
        k = cfg.keypoints
        if k:
            self.kp_norm = nn.GroupNorm(cfg.norm_groups, ch[0], eps=cfg.norm_eps)
            self.kp_conv = nn.Conv2d(ch[0], k, 1)
        self.head = nn.Linear(ch[-1] * h * w + 2 * k, cfg.action_dim)
        if cfg.keypoint_outputs:
            if not k:
                raise ValueError("IDM keypoint_outputs need keypoints > 0")
            # Positions are where the arm's tip is in the frame, and the camera is orthographic:
            # read from keypoints only, the head cannot memorise them from the flattened map.
            mask = torch.ones_like(self.head.weight)
            mask[list(cfg.keypoint_outputs), : ch[-1] * h * w] = 0
            self.register_buffer("head_mask", mask, persistent=False)
            with torch.no_grad():
                self.head.weight.mul_(mask)
        else:
            self.head_mask = None
        if cfg.suction not in ("regress", "logit"):
            raise ValueError(f"IDM suction {cfg.suction!r}: expected 'regress' or 'logit'")
        if cfg.suction == "logit" and cfg.target != "pose":
            raise ValueError("IDM suction 'logit' needs the pose target")
        self.register_buffer("action_mean", torch.tensor(cfg.action_mean, dtype=torch.float32), persistent=False)
        if cfg.target not in ("delta", "pose"):
            raise ValueError(f"IDM target {cfg.target!r}: expected 'delta' or 'pose'")
        self.register_buffer("action_std", torch.tensor(cfg.action_std, dtype=torch.float32), persistent=False)

    def forward(self, z_pair):
        """z_pair [B, frames_in, C, H, W] -> normalised action [B, action_dim]."""
        b, f, c, h, w = z_pair.shape
        assert f == self.cfg.frames_in, f"the IDM takes {self.cfg.frames_in} frames per action, found {f}"
        x = self.stem(z_pair.reshape(b, f * c, h, w))
        kp = None
        for i, s in enumerate(self.stages):
            if i == 0 and self.cfg.keypoints:
                x, feat = s(x, with_features=True)
                kp = spatial_soft_argmax(self.kp_conv(Fn.silu(self.kp_norm(feat))))
            else:
                x = s(x)
        x = Fn.silu(self.norm_out(x)).flatten(1)
        x = x if kp is None else torch.cat([x, kp], dim=1)
        if self.head_mask is None:
            return self.head(x)
        # The masked weights get no gradient, and weight decay keeps a zero at zero: the stored
        # weights are the ones used, so the exported file needs no mask.
        return Fn.linear(x, self.head.weight * self.head_mask, self.head.bias)

    def denormalize(self, y):
        """Network outputs -> dataset units; a suction logit becomes the command 0 or 1."""
        out = y * self.action_std + self.action_mean
        if self.cfg.suction == "logit":
            out = torch.cat([out[..., :-1], (y[..., -1:] > 0).to(out.dtype)], dim=-1)
        return out

    def normalize(self, a):
        return (a - self.action_mean) / self.action_std

    def plan_actions(self, z_seq, start=None):
        """z_seq [B, T+1, C, H, W] -> T actions [B, T, action_dim] in dataset units; `start` is
        the tool pose at z_seq[:, 0] for a pose target (default: data.HOME_POSE)."""
        b, t1 = z_seq.shape[:2]
        pairs = action_inputs(z_seq, self.cfg.first_frame).flatten(0, 1)
        out = self.denormalize(self(pairs)).reshape(b, t1 - 1, -1)
        if self.cfg.target == "delta":
            return out
        from .data import HOME_POSE, pose_actions

        return pose_actions(out, HOME_POSE if start is None else start)
