"""The PyTorch side of `ardup-gpu plan`: the same six stages on the same weight files, timed on
the CPU, so the Rust/lavapipe plan can be compared with its reference in one run.

    # 1. random-initialised weights of the default config (what `plan` uses until trained
    #    weights ship), written once with the exporter the Rust loader reads:
    python python/scripts/bench_plan.py --export /tmp/plan_w
    # 2. the Rust plan on those files (a symlink to the shipped text encoder is made beside them):
    ardup-gpu plan --weights /tmp/plan_w --image /tmp/plan_w/x0.png --task "..." --out /tmp/p --json
    # 3. the same plan in PyTorch, per-stage medians:
    python python/scripts/bench_plan.py --weights /tmp/plan_w --runs 3 --threads 2
    # 4. on a machine with an NVIDIA GPU, PyTorch CUDA eager as the baseline of a GPU run
    #    (python/scripts/gpu_check.sh runs all of this):
    python python/scripts/bench_plan.py --weights /tmp/plan_w --runs 5 --device cuda

Stages mirror src/pipeline/mod.rs: encode x0 (posterior mean x scaling factor), text (MiniLM
tokenise + mean-pooled, L2-normalised sentence vector), active_region (psi, DDIM over F=1),
planner (phi, DDIM over the 6 frames, each concatenated with [z_o, z0]), idm (6 adjacent latent
pairs), decode (o and the 6 frames). Guidance 0 (the plan default): one UNet call per step.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ardup_ref.diffusion import ddim_sample, make_schedule  # noqa: E402
from ardup_ref.export import load_component, save_component  # noqa: E402
from ardup_ref.idm import LatentIDM  # noqa: E402
from ardup_ref.text import load_minilm, tokenize  # noqa: E402
from ardup_ref.train.diffusion import unet_config  # noqa: E402
from ardup_ref.train.idm import idm_config  # noqa: E402
from ardup_ref.train.vae import default_vae_config  # noqa: E402
from ardup_ref.unet import UNet, build_input  # noqa: E402
from ardup_ref.vae import AutoencoderKL  # noqa: E402

INSTRUCTION = "put the red block in the green bowl"
REPO = Path(__file__).resolve().parents[2]


def export_defaults(out: Path, seed: int) -> None:
    torch.manual_seed(seed)
    # The training package's configs are the ones equal to DefaultConfigs::ardup().
    vae = AutoencoderKL(default_vae_config())
    psi = UNet(unet_config("active_region"))
    phi = UNet(unet_config("planner"))
    idm = LatentIDM(idm_config((16, 16), [0.0] * 7, [1.0] * 7))
    for name, model in [("vae", vae), ("active_region", psi), ("planner", phi), ("idm", idm)]:
        save_component(out / f"{name}.safetensors", model.eval(), name)
    text = out / "all-minilm-l6-v2"
    if not text.exists():
        text.symlink_to(REPO / "weights" / "all-minilm-l6-v2")
    rng = np.random.default_rng(seed)
    from PIL import Image  # noqa: PLC0415

    Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)).save(out / "x0.png")
    print(f"wrote random-initialised default weights and x0.png to {out}")


def load_x0(path: Path) -> torch.Tensor:
    from PIL import Image  # noqa: PLC0415

    a = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 127.5 - 1.0
    return torch.from_numpy(a).permute(2, 0, 1)[None].contiguous()


def sampler(unet, sched, conds, text, steps, shape):
    def model_fn(x, t):
        return unet(build_input(x, *conds), t, text_emb=text)

    noise = torch.randn(shape, device=conds[0].device)
    return ddim_sample(model_fn, sched, unet.cfg.objective, noise, steps)


def synchronize(device: torch.device) -> None:
    """A stage's time ends when its kernels have run, not when they were queued."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def plan_once(m, x0, steps, timings):
    def timed(name, fn):
        synchronize(x0.device)
        t = time.perf_counter()
        r = fn()
        synchronize(x0.device)
        timings.setdefault(name, []).append(time.perf_counter() - t)
        return r

    vae, psi, phi, idm, bert, tok = m
    z0 = timed("encode", lambda: vae.encode(x0))
    _, c, h, w = z0.shape

    def embed():
        ids, mask = tokenize(tok, [INSTRUCTION])
        return bert(ids.to(x0.device), mask.to(x0.device))["embedding"]

    text = timed("text", embed)
    sched_psi = make_schedule(psi.cfg.schedule, psi.cfg.timesteps)
    zo = timed("active_region", lambda: sampler(psi, sched_psi, [z0], text, steps, (1, 1, c, h, w)))[:, 0]
    sched_phi = make_schedule(phi.cfg.schedule, phi.cfg.timesteps)
    frames = timed("planner", lambda: sampler(phi, sched_phi, [zo, z0], text, steps, (1, 6, c, h, w)))
    timed("idm", lambda: idm.plan_actions(torch.cat([z0[:, None], frames], dim=1)))
    timed("decode", lambda: vae.decode(torch.cat([zo, frames[0]], dim=0)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--export", type=Path, help="write random-initialised default weights here and exit")
    ap.add_argument("--weights", type=Path, help="weights folder (vae, active_region, planner, idm)")
    ap.add_argument("--image", type=Path, help="x0 PNG (default: WEIGHTS/x0.png)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="cpu, or cuda (eager, f32) as a GPU run's baseline")
    a = ap.parse_args()
    if a.export:
        export_defaults(a.export, a.seed)
        return
    if not a.weights:
        ap.error("give --export DIR or --weights DIR")
    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit(f"--device {a.device}: this PyTorch ({torch.__version__}) sees no CUDA device")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    comps = [load_component(a.weights / f"{n}.safetensors")[0].to(device)
             for n in ("vae", "active_region", "planner", "idm")]
    bert, tok = load_minilm()
    bert = bert.to(device)
    x0 = load_x0(a.image or a.weights / "x0.png").to(device)
    timings: dict[str, list[float]] = {}
    with torch.inference_mode():
        plan_once((*comps, bert, tok), x0, a.steps, {})  # warm-up (allocator, oneDNN kernels)
        for _ in range(a.runs):
            plan_once((*comps, bert, tok), x0, a.steps, timings)
    ms = {k: round(statistics.median(v) * 1e3, 1) for k, v in timings.items()}
    report = {"torch": torch.__version__, "device": str(device),
              "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
              "threads": a.threads, "steps": a.steps, "runs": a.runs,
              "stage_ms_median": ms, "total_ms": round(sum(ms.values()), 1)}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
