"""A `ardup-gpu sim collect` folder in RAM, for training.

Each episode file (src/sim/dataset.rs) holds `frames` u8 [7, S, S, 3] (x0 and the six frames
after each coarse action), `actions` f32 [6, 7], `active_mask` u8 [S, S] (ground truth),
`object_ids` u8 [S, S] and a JSON metadata entry `episode` (task, seed, instruction, ...).
`ardup-gpu label` writes `<stem>.mask.png` (the pseudo active region, 255 inside) beside each
episode it labels; those masks are the training targets of the active-region models, the
ground truth is only used for scoring.

Splits are by task instance (task, seed), never by clip, so that the pick-and-places of one
demonstration do not straddle train and validation; the choice hashes the instance name, so
it does not change when the dataset grows.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FRAMES = 7
ACTION_DIM = 7
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "suction"]
# Dimensions the oracle never moves (roll, pitch) have std 0; the floor keeps the normalised
# target finite (it is then exactly 0) and the denormalised output negligible.
MIN_ACTION_STD = 1e-4
# Tool pose [x, y, z, roll, pitch, yaw, suction] at every clip's first frame: the oracle starts
# each pick-and-place from HOME with yaw 0 and suction off, and ends it there (src/sim/world.rs
# HOME, src/sim/oracle.rs), so a clip's poses are this plus the running sum of its actions.
HOME_POSE = (0.25, 0.45, 0.2, 0.0, 0.0, 0.0, 0.0)
POSE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "suction"]
# Frames (0 = x0) at which the oracle's suction turns on and off: after phase 2 (descend) and
# phase 5 (descend to the place pose) of src/sim/oracle.rs.
GRASP_FRAME = 2
RELEASE_FRAME = 5


class DataError(ValueError):
    """A dataset file or folder that does not match the expected format."""


@dataclass
class Dataset:
    root: Path
    files: list  # episode paths, sorted
    frames: np.ndarray  # u8 [N, 7, S, S, 3]
    actions: np.ndarray  # f32 [N, 6, 7]
    gt_masks: np.ndarray  # u8 [N, S, S] (0/1)
    instructions: list
    tasks: list
    instances: list  # "task-sSEED", the split unit
    pseudo_masks: np.ndarray  # u8 [N, S, S] (0/1); zeros where has_label is False
    has_label: np.ndarray  # bool [N]
    meta: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.files)

    @property
    def size(self) -> int:
        return self.frames.shape[2]


def _episode_meta(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as f:
        md = f.metadata() or {}
    if "episode" not in md:
        raise DataError(f"{path}: metadata entry `episode` missing (not a sim collect episode?)")
    try:
        return json.loads(md["episode"])
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: metadata `episode` is not JSON: {e}") from e


def _check(path: Path, name: str, arr, dtype, shape) -> np.ndarray:
    if arr is None:
        raise DataError(f"{path}: tensor `{name}` missing")
    if arr.dtype != dtype or tuple(arr.shape) != tuple(shape):
        raise DataError(f"{path}: tensor `{name}`: expected {np.dtype(dtype)} {list(shape)}, found {arr.dtype} {list(arr.shape)}")
    return arr


def load_episode(path: Path, size: int | None = None) -> dict:
    """One episode file -> dict of arrays + metadata, shapes checked."""
    from safetensors.numpy import load_file

    path = Path(path)
    try:
        t = load_file(str(path))
    except Exception as e:  # safetensors raises several types for bad files
        raise DataError(f"{path}: not a readable safetensors file: {e}") from e
    meta = _episode_meta(path)
    s = int(meta.get("size", 0)) if size is None else size
    return {
        "frames": _check(path, "frames", t.get("frames"), np.uint8, (FRAMES, s, s, 3)),
        "actions": _check(path, "actions", t.get("actions"), np.float32, (FRAMES - 1, ACTION_DIM)),
        "active_mask": _check(path, "active_mask", t.get("active_mask"), np.uint8, (s, s)),
        "meta": meta,
    }


def pseudo_mask_path(episode: Path, labels_dir: Path | None = None) -> Path:
    """Where `ardup-gpu label` puts an episode's mask: `<dir>/<stem>.mask.png`."""
    d = Path(labels_dir) if labels_dir is not None else Path(episode).parent
    return d / f"{Path(episode).stem}.mask.png"


def read_mask_png(path: Path, size: int) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        m = np.asarray(im.convert("L"))
    if m.shape != (size, size):
        raise DataError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, expected {size}x{size}")
    return (m > 127).astype(np.uint8)


def episode_files(root: Path) -> list:
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: dataset folder not found")
    files = sorted(p for p in root.iterdir() if p.suffix == ".safetensors")
    if not files:
        raise DataError(f"{root}: no episode files (*.safetensors); run `ardup-gpu sim collect` first")
    return files


def load_dataset(root, labels_dirs=(), limit: int | None = None) -> Dataset:
    """Every episode of `root` into RAM; pseudo masks from `root` and each of `labels_dirs`."""
    files = episode_files(root)
    if limit is not None:
        files = files[:limit]
    first = load_episode(files[0])
    s = first["frames"].shape[1]
    n = len(files)
    frames = np.empty((n, FRAMES, s, s, 3), np.uint8)
    actions = np.empty((n, FRAMES - 1, ACTION_DIM), np.float32)
    gt = np.empty((n, s, s), np.uint8)
    pseudo = np.zeros((n, s, s), np.uint8)
    has = np.zeros(n, bool)
    metas = []
    search = [Path(root)] + [Path(d) for d in labels_dirs]
    for i, f in enumerate(files):
        ep = first if i == 0 else load_episode(f, s)
        frames[i], actions[i], gt[i] = ep["frames"], ep["actions"], ep["active_mask"]
        metas.append(ep["meta"])
        for d in search:
            mp = pseudo_mask_path(f, d)
            if mp.exists():
                pseudo[i], has[i] = read_mask_png(mp, s), True
                break
    return Dataset(
        root=Path(root),
        files=files,
        frames=frames,
        actions=actions,
        gt_masks=(gt != 0).astype(np.uint8),
        instructions=[m["instruction"] for m in metas],
        tasks=[m["task"] for m in metas],
        instances=[f"{m['task']}-s{int(m['seed']):06}" for m in metas],
        pseudo_masks=pseudo,
        has_label=has,
        meta=metas,
    )


def _hash01(name: str) -> float:
    return zlib.crc32(name.encode()) / 2**32


def moved_symmetry(ds: "Dataset"):
    """-> (k [N] int64, all_known): the rotational symmetry order of each clip's moved object
    (metadata `moved_symmetry`, 0 = round); 1 and False where a file predates the field."""
    ks = [m.get("moved_symmetry") or None for m in ds.meta]
    k = np.array([int(v[0]) if v else 1 for v in ks], np.int64)
    return k, all(v is not None for v in ks)


def split_indices(instances, val_fraction: float = 0.05):
    """-> (train idx, val idx) as int arrays, by hashed instance name (stable as data grows)."""
    val = np.array([_hash01(x) < val_fraction for x in instances], bool)
    idx = np.arange(len(instances))
    return idx[~val], idx[val]


def label_subset(files, instances, n: int, val_fraction: float = 0.05) -> list:
    """The first `n` training-split episode files in a hashed order: which clips to pseudo-label.

    The order depends only on the file names, so a larger `n` extends a smaller one.
    """
    train, _ = split_indices(instances, val_fraction)
    order = sorted(train, key=lambda i: (_hash01("label:" + Path(files[i]).name), Path(files[i]).name))
    return [files[i] for i in order[:n]]


def action_stats(actions: np.ndarray) -> tuple[list, list]:
    """Per-dimension mean and std over [N, 6, 7] actions (std floored at MIN_ACTION_STD)."""
    a = actions.reshape(-1, actions.shape[-1]).astype(np.float64)
    mean = a.mean(0)
    std = np.maximum(a.std(0), MIN_ACTION_STD)
    return [float(x) for x in mean], [float(x) for x in std]


def tool_poses(actions, start=HOME_POSE):
    """Tool poses at frames 1..6 of clips [N, 6, 7] (numpy or torch) that start at `start`:
    position and angles are `start` plus the running sum of the deltas, suction the command."""
    import torch

    a = torch.as_tensor(actions).float()
    s = torch.as_tensor(start, dtype=torch.float32)
    return torch.cat([s[:6] + torch.cumsum(a[..., :6], dim=-2), a[..., 6:]], dim=-1)


def pose_actions(poses, start=HOME_POSE):
    """The inverse of `tool_poses`: deltas between consecutive poses [N, 6, 7], the first from
    `start`; suction is the pose's own."""
    import torch

    p = torch.as_tensor(poses).float()
    s = torch.as_tensor(start, dtype=torch.float32).expand(*p.shape[:-2], 1, p.shape[-1])
    prev = torch.cat([s, p[..., :-1, :]], dim=-2)
    return torch.cat([p[..., :6] - prev[..., :6], p[..., 6:]], dim=-1)


def check_home_start(actions, tol: float = 1e-4) -> None:
    """`tool_poses` assumes each clip starts at HOME_POSE; the oracle ends every clip there too,
    so a clip whose deltas do not sum to zero position and yaw breaks the assumption."""
    a = np.asarray(actions, dtype=np.float64)
    net = np.abs(a[..., [0, 1, 2, 5]].sum(-2)).max(-1)
    bad = int((net > tol).sum())
    if bad:
        raise DataError(
            f"{bad} of {len(a)} clips do not return to their start pose (largest net move "
            f"{net.max():.4f}); pose targets need clips that start at HOME_POSE"
        )


# The pick-and-place primitive (src/sim/primitive.rs): travel height, and the frames (1-based)
# that show the tool over the pick (approach, grasp, lift) and over the place (transfer, release).
HOVER = 0.16
PICK_FRAMES = (1, 2, 3)
PLACE_FRAMES = (4, 5)


def pick_place_actions(actions, start=HOME_POSE):
    """`--actions pick-place` (src/models/idm.rs `ActionDecoding::PickPlace`): clips of six
    actions [N, 6, 7] read back into a pick (mean xy of PICK_FRAMES, the grasp frame's height),
    a place (mean xy of PLACE_FRAMES, the release frame's height) and a turn (mean yaw of the
    place frames less the start's), then the primitive's six actions from `start`."""
    import torch

    p = tool_poses(actions, start)
    s = torch.as_tensor(start, dtype=torch.float32)
    pick = [p[:, [f - 1 for f in PICK_FRAMES], k].mean(1) for k in (0, 1)]
    place = [p[:, [f - 1 for f in PLACE_FRAMES], k].mean(1) for k in (0, 1)]
    yaw = p[:, [f - 1 for f in PLACE_FRAMES], 5].mean(1)
    q = torch.zeros_like(p)
    q[:, :3, 0], q[:, :3, 1] = pick[0][:, None], pick[1][:, None]
    q[:, 3:5, 0], q[:, 3:5, 1] = place[0][:, None], place[1][:, None]
    q[:, [0, 2, 3], 2] = HOVER
    q[:, GRASP_FRAME - 1, 2] = p[:, GRASP_FRAME - 1, 2]
    q[:, RELEASE_FRAME - 1, 2] = p[:, RELEASE_FRAME - 1, 2]
    q[:, :3, 5] = s[5]
    q[:, 3:5, 5] = yaw[:, None]
    q[:, 5, :3] = torch.tensor(HOME_POSE[:3])
    q[:, :, 6] = torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    return pose_actions(q, start)


def tip_errors(pred_actions, demo_actions, start=HOME_POSE) -> dict:
    """How far executing `pred_actions` open-loop puts the tool tip from the demonstration's,
    at the grasp and at the release (median and 90th percentile, millimetres), over [N, 6, 7]."""
    pp, pd = tool_poses(pred_actions, start), tool_poses(demo_actions, start)
    out = {}
    for name, k in (("grasp", GRASP_FRAME), ("release", RELEASE_FRAME)):
        e = (pp[:, k - 1, :3] - pd[:, k - 1, :3]).numpy() * 1000.0
        xy, z = np.hypot(e[:, 0], e[:, 1]), np.abs(e[:, 2])
        out[name] = {
            "xy_median_mm": float(np.median(xy)), "xy_p90_mm": float(np.percentile(xy, 90)),
            "z_median_mm": float(np.median(z)), "z_p90_mm": float(np.percentile(z, 90)),
        }
    return out


def to_unit_range(frames_u8):
    """u8 [..., S, S, 3] (numpy or torch) -> f32 torch [..., 3, S, S] in [-1, 1]."""
    import torch

    x = torch.as_tensor(frames_u8)
    x = x.movedim(-1, -3).float()
    return x / 127.5 - 1.0


def from_unit_range(images):
    """f32 torch [..., 3, S, S] in about [-1, 1] -> u8 torch [..., S, S, 3]: clamped and rounded
    to the nearest level, as a decoded frame saved as RGB8 reads back (the inverse of
    `to_unit_range` on its levels)."""
    import torch

    return ((images + 1) * 127.5).round().clamp(0, 255).to(torch.uint8).movedim(-3, -1)


def active_images(x0_u8: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """o = x0 * M + white * (1 - M), as `ardup-gpu label` writes `<stem>.active.png`."""
    return np.where(masks[..., None] != 0, x0_u8, np.uint8(255)).astype(np.uint8)
