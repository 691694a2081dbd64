"""Latent inverse dynamics (torch_cpu.md config f): adjacent frame latents -> normalised target.

Pairs are (z_t, z_t+1) with t = 0..5 of each clip, as `ardup-gpu plan` forms them from z0 and
the six planned latents. The target (ardup_ref.idm, `target`) is the action a_t ("delta") or
the tool pose at t+1 ("pose"), as (y - mean) / std per dimension with the training split's
statistics stored in the config, so the exported file denormalises by itself.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as Fn

from ..data import (
    ACTION_NAMES, GRASP_FRAME, POSE_NAMES, RELEASE_FRAME, check_home_start, pick_place_actions, tip_errors, to_unit_range,
    tool_poses,
)
from ..idm import IDMConfig, LatentIDM, action_inputs
from .common import Task


# Stage widths of an IDM on the 64 px RGB frames instead of their 16x16 latents: the first
# stage (where the keypoints are read) at full resolution, then halving down to the latent
# IDM's 4x4 map, so its cost per pair is about twice the latent IDM's rather than 16 times.
FRAME_CHANNELS = [16, 32, 64, 64, 64]


def idm_config(latent_hw, mean, std, tiny: bool = False, target: str = "delta", keypoints: int = 0,
               suction: str = "regress", keypoint_outputs=(), input_channels: int = 4,
               first_frame: bool = False) -> IDMConfig:
    """DefaultConfigs::ardup().idm_config() in src/pipeline/models.rs (tiny: 8-channel, 2 stages).
    A suction logit keeps its output unnormalised (mean 0, std 1): the target is the 0/1 command.
    `input_channels` 3: the IDM reads RGB frames (in [-1, 1]) with FRAME_CHANNELS."""
    mean, std = list(mean), list(std)
    if suction == "logit":
        mean[-1], std[-1] = 0.0, 1.0
    widths = FRAME_CHANNELS if input_channels == 3 else [64, 64, 64]
    return IDMConfig(
        latent_channels=int(input_channels),
        latent_size=[int(latent_hw[0]), int(latent_hw[1])],
        channels=[8, 8] if tiny else list(widths),
        blocks_per_stage=1,
        norm_groups=8,
        norm_eps=1e-5,
        action_dim=len(ACTION_NAMES),
        action_names=list(POSE_NAMES if target == "pose" else ACTION_NAMES),
        action_mean=list(mean),
        action_std=list(std),
        target=target,
        keypoints=0 if tiny and not keypoints else int(keypoints),
        suction=suction,
        keypoint_outputs=[int(i) for i in keypoint_outputs],
        input="frames" if input_channels == 3 else "latents",
        first_frame=bool(first_frame),
    )


def idm_targets(actions, target: str):
    """What the IDM learns per pair, in dataset units: the actions, or the poses they reach."""
    if target == "delta":
        return torch.as_tensor(actions).float()
    if target == "pose":
        check_home_start(actions)
        return tool_poses(actions)
    raise ValueError(f"idm target {target!r}: expected 'delta' or 'pose'")


# Pose rows (the pose at frame row + 1) while the tool carries the object turned: the transfer
# and the place (src/sim/oracle.rs); elsewhere the tool's yaw is that of x0 or home.
CARRIED_ROWS = (3, 4)
YAW = 5


def yaw_periods(symmetry, rows: int = 6) -> torch.Tensor:
    """[N] symmetry orders (k: the object looks the same turned by 2 pi / k; 0 = round) ->
    [N, rows] the period in radians of each pose row's yaw, 0 where it is an ordinary angle."""
    k = torch.as_tensor(symmetry, dtype=torch.float32)
    period = torch.where(k > 0, 2 * math.pi / k.clamp(min=1), torch.zeros_like(k))
    out = torch.zeros(len(k), rows)
    for r in CARRIED_ROWS:
        out[:, r] = period
    return out


def wrap_yaw(err, period):
    """Yaw errors modulo their period (where the period is > 0), into [-period / 2, period / 2]."""
    p = torch.where(period > 0, period, torch.ones_like(period))
    wrapped = err - p * torch.round(err / p)
    return torch.where(period > 0, wrapped, err)


def idm_loss(cfg: IDMConfig, pred, y, yaw_period=None):
    """Mean over outputs of the squared error of the normalised outputs, except: a suction
    logit's by binary cross-entropy; with `yaw_period` [B] (> 0 where the object is carried
    and looks the same turned by that period), the yaw's by 2 (1 - cos(k d)) / (k sigma)^2 with
    k = 2 pi / period and d the error in radians, which is (d / sigma)^2 for small d and zero at
    every turn the object cannot tell apart, so turning a square block by +44 or -46 degrees
    costs the same instead of being a discontinuous target."""
    per = (pred - y) ** 2
    if yaw_period is not None:
        sigma = float(cfg.action_std[YAW])
        k = 2 * math.pi / torch.where(yaw_period > 0, yaw_period, torch.ones_like(yaw_period))
        d = (pred[:, YAW] - y[:, YAW]) * sigma
        circular = 2 * (1 - torch.cos(k * d)) / (k * sigma) ** 2
        per = torch.cat([per[:, :YAW], torch.where(yaw_period > 0, circular, per[:, YAW])[:, None], per[:, YAW + 1 :]], 1)
    if cfg.suction == "logit":
        bce = Fn.binary_cross_entropy_with_logits(pred[:, -1], y[:, -1], reduction="none")
        per = torch.cat([per[:, :-1], bce[:, None]], 1)
    return per.mean()


class IDMTask(Task):
    name = "idm"

    def __init__(self, z, actions, mean, std, tiny: bool = False, target: str = "delta", keypoints: int = 0,
                 suction: str = "regress", noise: float = 0.0, symmetry=None, keypoint_outputs=(),
                 first_frame: bool = False):
        """z [N, 7, C, h, w] scaled latents; actions [N, 6, 7] in dataset units; mean and std
        are the statistics of `idm_targets(actions, target)`. `noise`: std of Gaussian noise
        added to training latents (in units of the latents' own std, about 1), so the model
        holds on latents a planner makes rather than only on encoded frames. `symmetry` [N]: the
        moved object's symmetry order per clip (episode metadata `moved_symmetry`); with it
        the carried yaw is scored modulo the object's symmetry (`idm_loss`). A u8 `z`
        [N, 7, S, S, 3] is the clips' frames: the IDM reads them as RGB in [-1, 1], kept as u8
        and converted per batch. `first_frame`: the IDM also reads the clip's first frame."""
        self.frames = z.dtype == torch.uint8
        self.z = z if self.frames else z.float()
        self.periods = None if symmetry is None else yaw_periods(symmetry, z.shape[1] - 1)
        self.noise = float(noise)
        hw = z.shape[2:4] if self.frames else z.shape[-2:]
        self.cfg = idm_config(hw, mean, std, tiny, target, keypoints, suction, keypoint_outputs,
                              input_channels=3 if self.frames else 4, first_frame=first_frame)
        m, s = torch.tensor(self.cfg.action_mean), torch.tensor(self.cfg.action_std)
        self.target = ((idm_targets(actions, target) - m) / s).float()

    def build(self):
        return LatentIDM(self.cfg)

    def batch(self, gen, size):
        n, f = self.z.shape[:2]
        clip = torch.randint(0, n, (size,), generator=gen)
        t = torch.randint(0, f - 1, (size,), generator=gen)
        frames = [self.z[clip, t], self.z[clip, t + 1]]
        if self.cfg.first_frame:
            frames.insert(0, self.z[clip, 0])
        pair = torch.stack(frames, dim=1)
        if self.frames:
            pair = to_unit_range(pair)
        if self.noise > 0:
            pair = pair + self.noise * torch.randn(pair.shape, generator=gen)
        if self.periods is None:
            return pair, self.target[clip, t]
        return pair, self.target[clip, t], self.periods[clip, t]

    def loss(self, model, batch, gen):
        pair, y, *period = batch
        return idm_loss(self.cfg, model(pair).float(), y, period[0] if period else None)

    def summary(self):
        return {"clips": int(self.z.shape[0]), "input": "frames" if self.frames else "latents",
                "target": self.cfg.target, "keypoints": self.cfg.keypoints,
                "suction": self.cfg.suction, "latent_noise": self.noise,
                "first_frame": self.cfg.first_frame,
                "yaw_loss": "angle" if self.periods is None else "modulo the object's symmetry",
                "action_mean": self.cfg.action_mean, "action_std": self.cfg.action_std}

    def evaluate(self, model, z, actions, symmetry=None) -> dict:
        return evaluate_idm(model, to_unit_range(z) if z.dtype == torch.uint8 else z, actions, symmetry)



@torch.no_grad()
def evaluate_idm(model, z, actions, symmetry=None) -> dict:
    """Validation of an IDM on clips z [N, 7, C, h, w] with recorded actions [N, 6, 7]:
    normalised loss and mean |error| per output dimension (dataset units); the actions executed
    open-loop from the clip's start (`action_mae`); where they put the tool tip at the grasp and
    the release (`tip_error`, see data.tip_errors; `tip_error_pick_place` after
    data.pick_place_actions, as `--actions pick-place` executes them); suction right per frame and at the two
    events (on at the grasp, off at the release); yaw error where the tool carries the object
    turned, modulo the object's symmetry when `symmetry` [N] is given."""
    cfg = model.cfg
    model.eval()
    n, f = z.shape[:2]
    pairs = action_inputs(z, cfg.first_frame).flatten(0, 1)
    pred = torch.cat([model(pairs[i : i + 1024]) for i in range(0, len(pairs), 1024)])
    y_true = idm_targets(actions, cfg.target).reshape(len(pairs), -1)
    err = (model.denormalize(pred) - y_true).abs().mean(0)
    planned = torch.cat([model.plan_actions(z[i : i + 256]) for i in range(0, n, 256)])
    actions = torch.as_tensor(actions).float()
    a_err = (planned - actions).abs().mean((0, 1))
    on_pred, on_true = planned[..., 6] > 0.5, actions[..., 6] > 0.5
    right = on_pred == on_true
    out = {
        "target": cfg.target,
        "keypoints": int(getattr(cfg, "keypoints", 0)),
        "suction": getattr(cfg, "suction", "regress"),
        "val_loss": float(idm_loss(cfg, pred, model.normalize(y_true))),
        "suction_accuracy": float(right.float().mean()),
        # Action GRASP_FRAME - 1 turns suction on, RELEASE_FRAME - 1 turns it off.
        "suction_on_at_grasp": float(on_pred[:, GRASP_FRAME - 1].float().mean()),
        "suction_off_at_release": float((~on_pred[:, RELEASE_FRAME - 1]).float().mean()),
        "val_mae": {k: float(v) for k, v in zip(cfg.action_names, err)},
        "action_mae": {k: float(v) for k, v in zip(ACTION_NAMES, a_err)},
        "tip_error": tip_errors(planned, actions),
        # `--actions pick-place`: the pick and place read from the frames, executed by the primitive.
        "tip_error_pick_place": tip_errors(pick_place_actions(planned), actions),
        "val_pairs": int(len(pairs)),
    }
    if cfg.target == "pose":
        out["val_mse_normalised_pose"] = float(Fn.mse_loss(pred[:, :6], model.normalize(y_true)[:, :6]))
        # Yaw where it matters: the frames the tool carries the object turned (transfer, place).
        yaw_err = model.denormalize(pred)[:, YAW] - y_true[:, YAW]
        if symmetry is None:
            matters = y_true[:, YAW].abs() > 1e-3  # rows where the tool turns
        else:
            # Carried rows of objects whose yaw shows (not round), modulo their symmetry.
            period = yaw_periods(symmetry, f - 1).reshape(-1)
            yaw_err, matters = wrap_yaw(yaw_err, period), period > 0
        yaw_err = yaw_err.abs()[matters]
        out["yaw_median_deg"] = float(yaw_err.median() * 57.29578) if len(yaw_err) else None
        out["yaw_p90_deg"] = float(torch.quantile(yaw_err, 0.9) * 57.29578) if len(yaw_err) else None
    return out
