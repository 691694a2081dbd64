"""bf16 autocast against fp32 for one training step of each default model, on random data.

    python scripts/train_bench.py [--threads 1] [--steps 3] [--models vae,idm,...]

Reports the median wall and CPU (process) seconds per step and the fp32/bf16 ratio. The two
precisions alternate step by step in one process, so both see the same machine load; on a
shared machine the CPU-time ratio is the steadier number.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ardup_ref.train.common import TrainConfig, Trainer  # noqa: E402
from ardup_ref.train.configs import DEFAULTS  # noqa: E402
from ardup_ref.train.diffusion import DiffusionTask, unet_config  # noqa: E402
from ardup_ref.train.idm import IDMTask  # noqa: E402
from ardup_ref.train.vae import VAETask  # noqa: E402


def task_for(name: str, n: int = 64):
    g = torch.Generator().manual_seed(0)
    z = torch.randn(n, 7, 4, 16, 16, generator=g)
    text = torch.randn(n, 384, generator=g)
    if name == "vae":
        return VAETask(torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8, generator=g).numpy())
    if name == "idm":
        return IDMTask(z, torch.randn(n, 6, 7, generator=g), [0.0] * 7, [1.0] * 7)
    cfg = unet_config(name)
    if name == "active_region":
        return DiffusionTask(name, cfg, z[:, :1], [z[:, 0]], text)
    conds = [z[:, 0], z[:, 0]] if name == "planner" else [z[:, 0]]
    return DiffusionTask(name, cfg, z[:, 1:], conds, text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--models", default="vae,idm,active_region,planner")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for name in args.models.split(","):
        batch = DEFAULTS[name]["batch"]
        trainers = {}
        for prec in ("bf16", "fp32"):
            cfg = TrainConfig(steps=10**6, batch=batch, precision=prec, threads=args.threads)
            import tempfile

            trainers[prec] = Trainer(task_for(name), cfg, Path(tempfile.mkdtemp()), quiet=True)
        times = {p: {"wall": [], "cpu": []} for p in trainers}
        for i in range(args.steps + 1):
            for prec, tr in trainers.items():
                w, c = time.perf_counter(), time.process_time()
                tr.train_step()
                if i > 0:  # the first step is a warm-up
                    times[prec]["wall"].append(time.perf_counter() - w)
                    times[prec]["cpu"].append(time.process_time() - c)
        med = {p: {k: statistics.median(v) for k, v in t.items()} for p, t in times.items()}
        print(json.dumps({
            "model": name, "batch": batch, "threads": args.threads,
            "bf16_s_per_step": med["bf16"], "fp32_s_per_step": med["fp32"],
            "fp32_over_bf16_cpu": med["fp32"]["cpu"] / med["bf16"]["cpu"],
            "fp32_over_bf16_wall": med["fp32"]["wall"] / med["bf16"]["wall"],
        }), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
