"""Does psi take *which* object from the instruction? The grounding probe: the same first frames
under two instructions that name different objects, and psi's region scored against each.

    ardup-gpu sim collect --suite put-block-in-bowl-seen-colors --episodes 200 --seed 10000 --out TASK
    ardup-gpu sim collect --suite put-block-in-bowl-seen-colors --episodes 200 --seed 10000 \
        --instructions alternative --out ALT
    python scripts/check_grounding.py --psi weights/active_region.safetensors \
        --vae weights/vae.safetensors --task TASK --alt ALT [--steps 20 --seed 0] [--png OUT.png]

Each first episode (p00) of ALT has a twin in TASK with the same file name and first frame; the
instruction of ALT names another block (metadata `probe`: `swap` exchanges the block and bowl
colours, nearly the same sentence to the pooled text vector; `other-block` names a distractor's
colour). Both instructions are sampled from the same starting noise, so only the text differs.
Per probe kind and overall, one JSON object: psi's IoU on the instructed object (mean and the
share >= 0.5, the grounding goal's measure), the share of samples whose region overlaps the
instructed object more than the twin's ("follows the text"; 0.5 for a coin, and a model that
ignores the text scores 0.5 on the pairs), the IoU between the two samples of a pair (1 when
the text changes nothing), the same "follows" free of the decoding (`follows_text_latent`: the
sample's latent nearer to its own instruction's true o latent than to the twin's), the cosine
of the two sentence vectors, and the ceiling the mask
extraction allows (the true o through the VAE, read back the same way). --png: x0 | region for
the task's instruction | region for the alternative, first eight pairs.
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
from ardup_ref.train.prep import text_embeddings, text_tokens  # noqa: E402


def twins(task: D.Dataset, alt: D.Dataset) -> list:
    """(index in task, index in alt) of every first episode present in both, checked to share
    the first frame."""
    by_name = {Path(f).name: i for i, f in enumerate(task.files)}
    pairs = []
    for j, f in enumerate(alt.files):
        if alt.meta[j].get("step") != 0 or Path(f).name not in by_name:
            continue
        i = by_name[Path(f).name]
        if not np.array_equal(task.frames[i, 0], alt.frames[j, 0]):
            raise D.DataError(f"{f}: first frame differs from its twin in {task.root}; collect both folders with "
                              "the same suite, seed, size and rules")
        pairs.append((i, j))
    if not pairs:
        raise D.DataError(f"{alt.root}: no first episode shares a name with {task.root}")
    return pairs


def instruction_tokens(texts):
    states, mask, row = text_tokens(texts)
    return states[row], mask[row]


def latent_follows(lat_a, lat_b, z_a, z_b) -> np.ndarray:
    """Per sample: is it nearer (L2) to the latent of its own instruction's true o than to the
    twin's? Free of the VAE's decoding; 0.5 for a coin."""
    d = lambda x, y: (x - y).flatten(1).norm(dim=1)  # noqa: E731
    return torch.cat([d(lat_a, z_a) < d(lat_a, z_b), d(lat_b, z_b) < d(lat_b, z_a)]).numpy()


def scores(pred_a, pred_b, mask_a, mask_b, emb_a, emb_b, follows_latent=None) -> dict:
    own_a, own_b = iou(pred_a, mask_a), iou(pred_b, mask_b)
    cross_a, cross_b = iou(pred_a, mask_b), iou(pred_b, mask_a)
    own = np.concatenate([own_a, own_b])
    follows = np.concatenate([own_a > cross_a, own_b > cross_b])
    return {
        "pairs": int(len(own_a)),
        "instructed_iou_mean": float(own.mean()),
        "task_instruction_iou_mean": float(own_a.mean()),
        "alternative_iou_mean": float(own_b.mean()),
        "instructed_iou_ge_0_5": float((own >= 0.5).mean()),
        "follows_text": float(follows.mean()),
        **({} if follows_latent is None else {"follows_text_latent": float(follows_latent.mean())}),
        "pair_region_iou_mean": float(iou(pred_a, pred_b).mean()),
        "text_cosine_mean": float(torch.nn.functional.cosine_similarity(emb_a, emb_b).mean()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--psi", type=Path, required=True, help="active-region component (.safetensors)")
    ap.add_argument("--vae", type=Path, required=True)
    ap.add_argument("--task", type=Path, required=True, help="sim collect folder, the tasks' own instructions")
    ap.add_argument("--alt", type=Path, required=True, help="the same collection with --instructions alternative")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--thresh", type=float, default=0.1)
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--guidance", type=float, default=0.0,
                    help="classifier-free guidance w on the text (0: none, as plan runs psi today)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    try:
        psi, _ = load_component(args.psi)
        vae, _ = load_component(args.vae)
        task, alt = D.load_dataset(args.task), D.load_dataset(args.alt)
        pairs = twins(task, alt)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    ti = np.array([i for i, _ in pairs])
    ai = np.array([j for _, j in pairs])
    x0 = task.frames[ti, 0]
    with torch.no_grad():
        emb_t = text_embeddings([task.instructions[i] for i in ti]).float()
        emb_a = text_embeddings([alt.instructions[j] for j in ai]).float()
        tok_t, tok_a = instruction_tokens([task.instructions[i] for i in ti]), instruction_tokens([alt.instructions[j] for j in ai])
        lat_t, o_t = sample_regions(psi, vae, x0, emb_t, args.steps, args.seed, tok_t, args.guidance)
        lat_a, o_a = sample_regions(psi, vae, x0, emb_a, args.steps, args.seed, tok_a, args.guidance)
        z_t = vae.encode(D.to_unit_range(D.active_images(x0, task.gt_masks[ti]))).float()
        z_a = vae.encode(D.to_unit_range(D.active_images(x0, alt.gt_masks[ai]))).float()
    fl = latent_follows(lat_t, lat_a, z_t, z_a)
    half = len(ti)
    white = decoded_white(vae, task.size)
    pred_t, pred_a = region_mask(o_t, white, args.thresh), region_mask(o_a, white, args.thresh)
    mask_t, mask_a = task.gt_masks[ti] != 0, alt.gt_masks[ai] != 0
    kinds = np.array([alt.meta[j].get("probe", "?") for j in ai])
    # The ceiling this mask extraction allows: the true o through the VAE, read back the same way.
    ceiling = iou(region_mask(roundtrip(vae, D.active_images(x0, mask_t)), white, args.thresh), mask_t)
    out = {"psi": args.psi.name, "steps": args.steps, "seed": args.seed, "guidance": args.guidance,
           "vae_roundtrip_ceiling_iou_mean": float(ceiling.mean()),
           "all": scores(pred_t, pred_a, mask_t, mask_a, emb_t, emb_a, fl)}
    for k in sorted(set(kinds)):
        m = kinds == k
        out[k] = scores(pred_t[m], pred_a[m], mask_t[m], mask_a[m], emb_t[m], emb_a[m],
                        np.concatenate([fl[:half][m], fl[half:][m]]))
    print(json.dumps(out))
    if args.png is not None:
        from PIL import Image

        k = min(8, len(pairs))
        u8 = lambda im: (im * 255).round().astype(np.uint8)  # noqa: E731
        rows = [np.concatenate([x0[n], u8(o_t[n]), u8(o_a[n])], 1) for n in range(k)]
        Image.fromarray(np.concatenate(rows, 0)).save(args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
