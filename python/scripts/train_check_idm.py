"""Parity of an exported IDM between PyTorch and `ardup-gpu idm` on a few held-out clips.

    python scripts/train_check_idm.py --idm RUNS/weights/idm.safetensors --ref RUNS/idm/idm.safetensors \
        --vae RUNS/weights/vae.safetensors --data DATA [--n 8]

For each clip (validation clips, by the training split's hashed instance names): PyTorch encodes
the 7 frames with the VAE, then `ardup-gpu idm` decodes the 6 actions from those latents with the
exported file (`--idm`, f16 or f32), and PyTorch does the same with the reference weights (`--ref`,
the run's f32 file). Prints one JSON object: the largest action difference in normalised units
(difference / the dataset std of that dimension) and in dataset units, and each side's mean
|error| against the recorded actions. Exits 1 if a command or file fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ardup_ref import data as D  # noqa: E402
from ardup_ref.export import load_component, read_metadata  # noqa: E402


def rust_actions(bin_, idm: Path, latents: torch.Tensor, tmp: Path) -> np.ndarray:
    path = tmp / "latents.safetensors"
    save_file({"latents": latents.contiguous()}, str(path))
    r = subprocess.run([str(bin_), "idm", str(path), "--weights", str(idm)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"ardup-gpu idm failed ({r.returncode}): {r.stderr.strip()}")
    return np.asarray(json.loads(r.stdout)["actions"], np.float32)


def validation_clips(data: Path, n: int) -> list:
    """-> [(frames u8 [7, S, S, 3], actions [6, 7])] of n validation clips, evenly spaced."""
    ds = D.load_dataset(data)
    _, val = D.split_indices(ds.instances)
    return [(ds.frames[i], ds.actions[i]) for i in val[:: max(1, len(val) // n)][:n]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--idm", type=Path, required=True, help="exported IDM file Rust runs")
    ap.add_argument("--ref", type=Path, required=True, help="reference IDM file PyTorch runs (f32)")
    ap.add_argument("--vae", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--bin", default=os.environ.get("ARDUP_BIN", "ardup-gpu"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    try:
        vae, _ = load_component(args.vae)
        idm, _ = load_component(args.ref)
        clips = validation_clips(args.data, args.n)
    except (OSError, ValueError, D.DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    vae.eval()
    idm.eval()
    # Differences are in action units; a pose IDM's statistics are poses', of about the same scale.
    std = idm.action_std.numpy()
    diff_norm, diff_units, err_rust, err_py = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for frames, actions in clips:
            with torch.no_grad():
                z = vae.encode(D.to_unit_range(frames)).float()
                a_py = idm.plan_actions(z[None])[0].numpy()
            try:
                a_rust = rust_actions(args.bin, args.idm, z, Path(tmp))
            except RuntimeError as e:
                print(f"error: {e}", file=sys.stderr)
                return 1
            d = np.abs(a_rust - a_py)
            diff_units.append(float(d.max()))
            diff_norm.append(float((d / std).max()))
            err_rust.append(np.abs(a_rust - actions).mean(0))
            err_py.append(np.abs(a_py - actions).mean(0))
    names = D.ACTION_NAMES  # plan_actions gives actions whatever the IDM's target
    print(json.dumps({
        "idm": str(args.idm), "dtype": read_metadata(args.idm).get("dtype"), "clips": len(clips),
        "max_abs_diff_normalised": max(diff_norm), "max_abs_diff": max(diff_units),
        "rust_mae": dict(zip(names, map(float, np.mean(err_rust, 0)))),
        "torch_mae": dict(zip(names, map(float, np.mean(err_py, 0)))),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
