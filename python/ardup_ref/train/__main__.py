"""python -m ardup_ref.train MODEL --data DIR --run RUN_DIR [--steps N --batch B --lr LR ...]

MODEL: vae | idm | vae_decoder | active_region | planner | planner_no_ar (train, resumable), or
       encode (cache the frame latents) | export (all finished models to a weights folder).
Runs resume from RUN_DIR/checkpoint.pt; a finished model is written to RUN_DIR/MODEL.safetensors
(EMA weights, f32). The diffusion models and the IDM need the trained VAE: --runs ROOT (default:
the parent of RUN_DIR) must hold vae/vae.safetensors.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .configs import MODELS


def parse(argv):
    ap = argparse.ArgumentParser(prog="python -m ardup_ref.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", choices=list(MODELS) + ["encode", "export"])
    ap.add_argument("--data", type=Path, help="sim collect folder")
    ap.add_argument("--run", type=Path, help="run folder (default RUNS/MODEL)")
    ap.add_argument("--runs", type=Path, help="folder of all runs (default: parent of --run)")
    ap.add_argument("--labels", type=Path, action="append", default=[],
                    help="folder(s) with `<stem>.mask.png` pseudo labels, or a folder of chunk_NNN folders")
    ap.add_argument("--config", type=Path, help="JSON of per-model training settings")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--batch", type=int)
    ap.add_argument("--lr", type=float)
    ap.add_argument("--precision", choices=["auto", "bf16", "fp32"])
    ap.add_argument("--threads", type=int)
    ap.add_argument("--device", help="auto (default: cuda, else mps, else cpu), cpu, cuda, cuda:N, mps")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--checkpoint-every", type=int, dest="checkpoint_every")
    ap.add_argument("--limit", type=int, help="load only the first N episode files (smoke tests)")
    ap.add_argument("--tiny", action="store_true", help="a tiny network of the same kind (smoke tests)")
    ap.add_argument("--out", type=Path, help="export: weights folder")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f16", help="export: storage dtype")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from .run import run_command

    try:
        return run_command(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
