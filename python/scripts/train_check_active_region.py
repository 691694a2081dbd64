"""Does the trained active-region model pick the right object? PyTorch samples psi on held-out
validation clips and compares the decoded active region with the simulator's ground-truth mask.

    python scripts/train_check_active_region.py --run RUNS/active_region --vae RUNS/vae/vae.safetensors \
        --data DATA [--n 64 --steps 20 --seed 0] [--png OUT.png]

For each clip: z0 = VAE(x0); o = psi's DDIM sample (eta 0, no guidance, as `plan` runs it);
decoded o; predicted mask = pixels whose mean |o - decoded white image| exceeds --thresh (the
VAE decodes white grey). Prints one JSON object: mean IoU against the ground truth, the share of
clips with IoU > 0.5, and three points of reference: the ground truth's own o through the VAE
(the ceiling this mask extraction allows), and, free of the VAE's decoding, the share of samples
whose latent is nearer to their own clip's ground-truth o latent than to any other clip's, the IoU of the "every non-table pixel" mask (what a region that ignores the
instruction would score) and, over the labelled training clips, the pseudo labels' own IoU
against the ground truth (the ceiling psi was trained towards). --png writes a picture of the
first eight clips: x0 | sampled o | ground-truth o.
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
from ardup_ref.export import load_component  # noqa: E402
from ardup_ref.regions import decoded_white, iou, region_mask, roundtrip, sample_regions  # noqa: E402
from ardup_ref.train.prep import text_embeddings  # noqa: E402


def foreground(frames_u8: np.ndarray, thresh: float) -> np.ndarray:
    """Pixels that differ from each frame's median (table) colour: every object and the arm."""
    f = frames_u8.astype(np.float32) / 255.0
    med = np.median(f.reshape(len(f), -1, 3), axis=1)[:, None, None, :]
    return np.abs(f - med).mean(-1) > thresh


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--vae", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--labels", type=Path, default=None, help="pseudo-label folder (default RUN/../labels)")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thresh", type=float, default=0.1)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    labels = args.labels or args.run.parent / "labels"
    try:
        psi, _ = load_component(args.run / f"{args.run.name}.safetensors")
        vae, _ = load_component(args.vae)
        ds = D.load_dataset(args.data, labels_dirs=sorted(p for p in labels.glob("chunk_*") if p.is_dir()))
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    _, val = D.split_indices(ds.instances)
    idx = val[:: max(1, len(val) // args.n)][: args.n]
    with torch.no_grad():
        text = text_embeddings([ds.instructions[i] for i in idx]).float()
        o_lat, o = sample_regions(psi, vae, ds.frames[idx, 0], text, args.steps, args.seed)
        bg = decoded_white(vae, ds.size)
        gt_o = D.active_images(ds.frames[idx, 0], ds.gt_masks[idx])
        o_ref = roundtrip(vae, gt_o)
        # VAE-free: is each sample nearer (L2 in latent space) to its own clip's ground-truth o
        # latent than to any other clip's? Chance is 1 / clips.
        z_gt = vae.encode(D.to_unit_range(gt_o)).float().flatten(1)
        dist = torch.cdist(o_lat.flatten(1), z_gt)
        retrieval = float((dist.argmin(1) == torch.arange(len(idx))).float().mean())
    pred = region_mask(o, bg, args.thresh)
    gt = ds.gt_masks[idx] != 0
    vae_ceiling = iou(region_mask(o_ref, bg, args.thresh), gt)
    scores = iou(pred, gt)
    fg = iou(foreground(ds.frames[idx, 0], args.thresh), gt)
    lab = np.flatnonzero(ds.has_label)
    pseudo = iou(ds.pseudo_masks[lab] != 0, ds.gt_masks[lab] != 0) if len(lab) else np.array([np.nan])
    print(json.dumps({
        "run": str(args.run), "clips": int(len(idx)), "steps": args.steps,
        "latent_retrieval_top1": retrieval, "chance": 1.0 / len(idx),
        "iou_mean": float(scores.mean()), "iou_gt_0_5": float((scores > 0.5).mean()),
        "all_foreground_iou_mean": float(fg.mean()),
        "vae_roundtrip_gt_iou_mean": float(vae_ceiling.mean()),
        "pseudo_label_iou_mean": float(pseudo.mean()), "pseudo_labelled_clips": int(len(lab)),
    }))
    if args.png is not None:
        from PIL import Image

        k = min(8, len(idx))
        gt_o = gt_o[:k]
        rows = [np.concatenate([ds.frames[i, 0], (o[j] * 255).round().astype(np.uint8), gt_o[j]], 1)
                for j, i in enumerate(idx[:k])]
        Image.fromarray(np.concatenate(rows, 0)).save(args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
