"""A reconstruction picture and L1 from a VAE run's current checkpoint (EMA weights), while it trains.

    python scripts/train_preview_vae.py --run RUNS/vae --data DATA [--n 16]

Writes RUN/recon_step<N>.png (rows: frames, reconstructions, |difference| x4; tiles x4) and
prints the L1 in 0..255 levels over the whole frames and over the moved objects' pixels.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ardup_ref import data as D  # noqa: E402
from ardup_ref.train.common import CHECKPOINT  # noqa: E402
from ardup_ref.train.run import write_recon_png  # noqa: E402
from ardup_ref.train.vae import default_vae_config, reconstruct  # noqa: E402
from ardup_ref.vae import AutoencoderKL, VAEConfig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--tiny", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = torch.load(args.run / CHECKPOINT, map_location="cpu", weights_only=False)
    from ardup_ref.train.vae import tiny_vae_config

    cfg: VAEConfig = tiny_vae_config() if args.tiny else default_vae_config()
    model = AutoencoderKL(cfg)
    model.load_state_dict(ck["ema"])
    files = D.episode_files(args.data)
    instances = [f.stem.rsplit("-p", 1)[0] for f in files]
    _, val = D.split_indices(instances)
    pick = val[:: max(1, len(val) // args.n)][: args.n] if len(val) else np.arange(min(args.n, len(files)))
    eps = [D.load_episode(files[i]) for i in pick]
    frames = np.stack([e["frames"][0] for e in eps])
    masks = np.stack([e["active_mask"] for e in eps]) != 0
    rec = reconstruct(model, frames)
    r = ((rec.permute(0, 2, 3, 1).numpy() + 1) * 127.5).round().clip(0, 255)
    err = np.abs(r - frames.astype(np.float64)).mean(-1)
    out = args.run / f"recon_step{ck['step']}.png"
    write_recon_png(out, frames, rec)
    print(json.dumps({"step": ck["step"], "l1_u8": float(err.mean()), "l1_u8_moved_object": float(err[masks].mean()),
                      "picture": str(out)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
