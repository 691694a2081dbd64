"""Scores IDM files on the same held-out clips, one row each, for weights/README's ablation table.

    python scripts/idm_ablation.py --data DATA --vae RUNS/vae/vae.safetensors \\
        --cache RUNS/latents/frames.pt --idm today=runs/idm/idm.safetensors --idm kp=RUNS/idm_kp/idm.safetensors

Validation clips are the training split's held-out instances (hashed names, as every stage uses),
encoded once by the VAE (the latents are cached like the training chain's). Each IDM is scored by
`ardup_ref.train.idm.evaluate_idm`: tool-tip error at the grasp and the release (median and p90 of
the open-loop execution of its actions from the clip's start, or with --actions pick-place of
the primitive read from them), suction right per frame and at the
two events, median yaw error of carried objects whose yaw shows, modulo their symmetry (when
the episodes record it). Prints a Markdown table and, with --json, writes
every figure.

An IDM that reads frames (config `input` "frames") is scored on
the clips' frames; with --roundtrip also on the VAE's reconstructions of them (encoded and
decoded, back to u8), the best a planner's decoded video can look like. Without --cache only
the scored clips are encoded.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ardup_ref import data as D  # noqa: E402
from ardup_ref.export import load_component  # noqa: E402
from ardup_ref.train.idm import evaluate_idm  # noqa: E402
from ardup_ref.train.prep import frame_latents, load_vae  # noqa: E402
from ardup_ref.train.vae import encode_frames, reconstruct  # noqa: E402


def row(name: str, m: dict, actions: str) -> str:
    tip = m["tip_error_pick_place" if actions == "pick-place" else "tip_error"]
    g, r = tip["grasp"], tip["release"]
    yaw = m.get("yaw_median_deg")
    return (f"| {name} | {g['xy_median_mm']:.1f} ({g['xy_p90_mm']:.1f}) | {g['z_median_mm']:.1f} | "
            f"{r['xy_median_mm']:.1f} ({r['xy_p90_mm']:.1f}) | {r['z_median_mm']:.1f} | "
            f"{100 * m['suction_accuracy']:.2f} | {100 * m['suction_on_at_grasp']:.1f} | "
            f"{100 * m['suction_off_at_release']:.1f} | {'-' if yaw is None else f'{yaw:.1f}'} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--vae", type=Path, required=True)
    ap.add_argument("--cache", type=Path, help="latent cache (the training chain's RUNS/latents/frames.pt)")
    ap.add_argument("--idm", action="append", required=True, metavar="NAME=FILE")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--all-clips", action="store_true",
                    help="score every clip (a held-out suite such as `sim collect --suite test`), not the validation split")
    ap.add_argument("--per-task", action="store_true", help="one row per IDM and task")
    ap.add_argument("--actions", choices=["frames", "pick-place"], default="frames",
                    help="tip errors of the frames' actions, or of the pick-and-place primitive read from them")
    ap.add_argument("--roundtrip", action="store_true",
                    help="also score frame IDMs on the VAE's reconstructions of the frames")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ds = D.load_dataset(args.data)
    _, val = D.split_indices(ds.instances)
    if args.all_clips:
        val = list(range(len(ds)))
    models = []
    for spec in args.idm:
        name, _, path = spec.partition("=")
        if not path:
            ap.error(f"--idm {spec!r}: expected NAME=FILE")
        models.append((name, load_component(Path(path))[0]))
    reads_frames = [getattr(m.cfg, "input", "latents") == "frames" for _, m in models]
    vae = load_vae(args.vae) if args.roundtrip or not all(reads_frames) else None
    fv = torch.from_numpy(ds.frames[val])
    n, f = fv.shape[:2]
    flat = ds.frames[val].reshape(n * f, *ds.frames.shape[2:])
    if all(reads_frames):
        zv = None
    elif args.cache is not None:
        zv = frame_latents(ds, args.vae, args.cache)[val]
    else:
        z = encode_frames(vae, flat)
        zv = z.reshape(n, f, *z.shape[1:])
    inputs = {"": (zv, fv)}
    if args.roundtrip:
        rec = torch.cat([reconstruct(vae, flat[i : i + 256]) for i in range(0, len(flat), 256)])
        inputs["on VAE round trip"] = (None, D.from_unit_range(rec).reshape(fv.shape))
    av = torch.from_numpy(ds.actions[val])
    symmetry, known = D.moved_symmetry(ds)
    sym = symmetry[val] if known else None
    results = {}
    print("| IDM | grasp xy mm median (p90) | grasp z | release xy (p90) | release z | suction right % of frames "
          "| on at grasp % | off at release % | yaw median deg |")
    print("|---|---|---|---|---|---|---|---|---|")
    groups = {"": list(range(len(val)))}
    if args.per_task:
        groups = {}
        for j, i in enumerate(val):
            groups.setdefault(ds.tasks[i], []).append(j)
    for (name, model), frames in zip(models, reads_frames):
        for how, (z, fr) in inputs.items():
            if (z if not frames else fr) is None:
                continue
            x = D.to_unit_range(fr) if frames else z
            for task, idx in groups.items():
                label = " ".join(p for p in (name, task, how) if p)
                m = evaluate_idm(model, x[idx], av[idx], None if sym is None else sym[idx])
                m["val_clips"] = len(idx)
                results[label] = m
                print(row(label, m, args.actions), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
