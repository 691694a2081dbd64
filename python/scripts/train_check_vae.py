"""Parity of an exported VAE between PyTorch and `ardup-gpu vae encode/decode` on a few frames.

    python scripts/train_check_vae.py --vae RUNS/weights/vae.safetensors --data DATA [--n 4]

For each frame: Rust encode vs Python encode (max |latent difference|), then Rust decode of the
Rust latent vs Python decode of the same latent (max |difference| in 0..255 levels), and the
reconstruction L1 against the frame. Prints one JSON object; exits 1 if a file is unreadable.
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
from PIL import Image
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ardup_ref import data as D  # noqa: E402
from ardup_ref.export import load_component, read_metadata  # noqa: E402


def run(cmd):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}): {r.stderr.strip()}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vae", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--bin", default=os.environ.get("ARDUP_BIN", "ardup-gpu"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_component(args.vae)
    files = D.episode_files(args.data)[:: max(1, len(D.episode_files(args.data)) // args.n)][: args.n]
    lat_err, dec_err, l1 = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, f in enumerate(files):
            x0 = D.load_episode(f)["frames"][0]
            png, lat, rec = (Path(tmp) / f"{i}.{s}" for s in ("png", "safetensors", "rec.png"))
            Image.fromarray(x0).save(png)
            run([args.bin, "vae", "encode", png, "--out", lat, "--weights", args.vae])
            z_rust = load_file(str(lat))["latent"].float()
            with torch.no_grad():
                z_py = model.encode(D.to_unit_range(x0[None]))
                lat_err.append(float((z_rust.reshape(z_py.shape) - z_py).abs().max()))
                run([args.bin, "vae", "decode", lat, "--out", rec, "--weights", args.vae])
                y_rust = np.asarray(Image.open(rec).convert("RGB")).astype(np.int16)
                y_py = model.decode(z_rust.reshape(z_py.shape))[0].clamp(-1, 1)
                y_py = ((y_py.permute(1, 2, 0).numpy() + 1) * 127.5).round().astype(np.int16)
            dec_err.append(int(np.abs(y_rust - y_py).max()))
            l1.append(float(np.abs(y_rust - x0.astype(np.int16)).mean()))
    meta = read_metadata(args.vae)
    print(json.dumps({
        "vae": str(args.vae), "dtype": meta.get("dtype"), "frames": len(files),
        "latent_max_abs_err": max(lat_err), "decode_max_abs_err_u8": max(dec_err),
        "rust_recon_l1_u8": float(np.mean(l1)),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
