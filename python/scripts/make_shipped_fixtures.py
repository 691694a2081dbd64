"""Golden outputs of the trained UNets, for `tests/shipped_weights.rs`: PyTorch runs each run's
f32 weights (RUNS/<run>/<run>.safetensors) on seeded inputs, and the Rust test runs the f16 file
shipped in weights/ on the same inputs.

    python python/scripts/make_shipped_fixtures.py [--runs python/runs] [--out tests/fixtures/shipped]

Writes `<run>.safetensors` per trained UNet run (active_region, planner, planner_no_ar) with
`input.x` [B, F, C_in, 16, 16] (x_t with its conditions concatenated by `build_input`, all
unit-variance like the scaled latents), `input.t` (an early and a late timestep), `input.text_emb` (random
unit vectors, as MiniLM's normalised output is), for a UNet with `text_ctx_dim` also
`input.text_tokens` [B, 6, E] and `input.text_mask` [B, 6], and `output.y`. The metadata names the
weights/ file the fixture belongs to and the sha256 of the run file it was made from, so a
test can tell a stale fixture from a wrong engine. Runs not trained yet are skipped.

`--idm RUN_FILE` also writes `idm.safetensors`: `input.z_pair` [8, 2, C, H, W] (for an IDM that
reads frames, random images at 8-bit levels in [-1, 1]; else unit-variance latents) and
`output.action_norm`, the network's normalised output, for the shipped weights/idm.safetensors.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "python"))

from ardup_ref.export import load_component  # noqa: E402
from ardup_ref.train.export_all import FILES  # noqa: E402
from ardup_ref.unet import build_input  # noqa: E402

UNET_RUNS = ["active_region", "planner", "planner_no_ar"]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def make(run_file: Path, weights_name: str, seed: int) -> tuple[dict, dict]:
    model, meta = load_component(run_file)
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    b, hw = 2, 16
    x_t = torch.randn(b, cfg.frames, cfg.out_channels, hw, hw, generator=g)
    conds = [torch.randn(b, cfg.latent_channels, hw, hw, generator=g) for _ in cfg.cond[1:]]
    x = build_input(x_t, *conds)
    assert x.shape[2] == cfg.in_channels, (x.shape, cfg.in_channels)
    t = torch.tensor([3, cfg.timesteps - 8], dtype=torch.int64)
    text = torch.randn(b, cfg.text_emb_dim, generator=g)
    text = text / text.norm(dim=1, keepdim=True)
    tensors = {"input.x": x, "input.t": t, "input.text_emb": text}
    kw = {}
    if cfg.text_ctx_dim:
        # Token states as MiniLM gives them (zero at padding); the second sample has two
        # padded slots, so the key mask is exercised.
        mask = torch.tensor([[1] * 6, [1] * 4 + [0] * 2], dtype=torch.int64)
        tokens = torch.randn(b, 6, cfg.text_ctx_dim, generator=g) * mask[..., None]
        tensors.update({"input.text_tokens": tokens, "input.text_mask": mask})
        kw = {"text_tokens": tokens, "text_mask": mask}
    with torch.no_grad():
        y = model(x, t, text_emb=text, **kw)
    tensors["output.y"] = y.float().contiguous()
    info = {"weights": weights_name, "run_sha256": sha256(run_file), "config": meta["config"], "layout": "BFCHW"}
    return tensors, info


def make_idm(run_file: Path, seed: int) -> tuple[dict, dict]:
    model, meta = load_component(run_file)
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    shape = (8, 2, cfg.latent_channels, *cfg.latent_size)
    if getattr(cfg, "input", "latents") == "frames":
        x = torch.randint(0, 256, shape, generator=g).float() / 127.5 - 1
    else:
        x = torch.randn(shape, generator=g)
    with torch.no_grad():
        y = model(x)
    tensors = {"input.z_pair": x.contiguous(), "output.action_norm": y.float().contiguous()}
    return tensors, {"weights": "idm.safetensors", "run_sha256": sha256(run_file), "config": meta["config"]}


def save(tensors: dict, info: dict, out: Path) -> None:
    tmp = out.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=info)
    tmp.replace(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=Path, default=ROOT / "python" / "runs")
    ap.add_argument("--out", type=Path, default=ROOT / "tests" / "fixtures" / "shipped")
    ap.add_argument("--idm", type=Path, default=None, help="the run file weights/idm.safetensors was exported from")
    ap.add_argument("--skip-unets", action="store_true", help="only the IDM fixture")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.idm is not None:
        tensors, info = make_idm(args.idm, 2000)
        save(tensors, info, args.out / "idm.safetensors")
        print(f"idm: {args.out / 'idm.safetensors'} (output peak {float(tensors['output.action_norm'].abs().max()):.3f})")
    for i, run in enumerate([] if args.skip_unets else UNET_RUNS):
        run_file = args.runs / run / f"{run}.safetensors"
        if not run_file.exists():
            print(f"{run}: not trained yet, skipped")
            continue
        tensors, info = make(run_file, FILES[run][1], 1000 + i)
        out = args.out / f"{run}.safetensors"
        save(tensors, info, out)
        print(f"{run}: {out} (output peak {float(tensors['output.y'].abs().max()):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
