#!/usr/bin/env python3
"""How well does rotational template matching read the turn of a pick-and-place? The NumPy twin
of the Rust op `ops::turn_match` (same windows, masks, centroids and bilinear sampling): the
carried object's colour mask around the pick in x0 is rotated about its centroid onto the mask
around the place in the last frame, and the best of `angles` turns is the reading.

    python python/scripts/turn_match_probe.py DATA [--vae weights/vae.safetensors]
        [--sigma 45] [--radius 8] [--angles 360] [--out results/turn_match_probe.json]

DATA: a `sim collect` folder (train suite). Scored on the validation clips (hashed instance
split) whose moved object is not round, as the error modulo the object's symmetry, in degrees;
with --vae the last frame is first round-tripped through the VAE (encode, decode, 8-bit
levels), as a plan's decoded frames are, x0 stays as observed. With --all every clip is scored (a test-suite collection). Picks and places are the
demonstration's (the IDM reads them to about 3 mm). Prints one JSON object."""
import argparse, json, math, sys, time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
from ardup_ref import data as D

TABLE = 0.5  # metres the camera covers (src/sim/world.rs)


def mask(img, u, v, radius, side, inv2s2):
    """img [S, S, 3] in [-1, 1]; -> (cells [side, side], sum, centroid (x, y) window-local)."""
    s = img.shape[0]
    x = np.clip(u - 0.5, 0, s - 1); y = np.clip(v - 0.5, 0, s - 1)
    x0, y0 = int(math.floor(x)), int(math.floor(y)); x1, y1 = min(x0 + 1, s - 1), min(y0 + 1, s - 1)
    fx, fy = x - x0, y - y0
    col = (img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy) + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy
    ox, oy = math.floor(u - radius), math.floor(v - radius)
    cj, ci = np.mgrid[0:side, 0:side]
    i, j = ox + ci, oy + cj
    inside = (i >= 0) & (j >= 0) & (i < s) & (j < s)
    near = (i + 0.5 - u) ** 2 + (j + 0.5 - v) ** 2 < radius ** 2
    px = img[np.clip(j, 0, s - 1), np.clip(i, 0, s - 1)]
    w = np.exp(-((px - col) ** 2).sum(-1) * inv2s2) * (inside & near)
    total = w.sum()
    c = np.array([(w * (ci + 0.5)).sum(), (w * (cj + 0.5)).sum()]) / max(total, 1e-30)
    return w, total, c


def turn_scores(first, last, pick, place, radius=8.0, sigma=45 / 127.5, angles=360, keep=0.05):
    """Scores [angles] of turns -pi + 2 pi j / angles, as `TurnMatch` computes them."""
    side = int(math.floor(2 * radius)) + 2
    inv2s2 = 1 / (2 * sigma * sigma)
    a, sa, ca = mask(first, *pick, radius, side, inv2s2)
    b, sb, cb = mask(last, *place, radius, side, inv2s2)
    if not (sa > 0 and sb > 0):
        return np.zeros(angles)
    cj, ci = np.nonzero(a > keep)
    wa = a[cj, ci]
    dx, dy = ci + 0.5 - ca[0], cj + 0.5 - ca[1]
    theta = -math.pi + 2 * math.pi * np.arange(angles) / angles
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x = c * dx - s * dy + cb[0] - 0.5
    y = s * dx + c * dy + cb[1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0

    def at(i, j):
        ok = (i >= 0) & (j >= 0) & (i < side) & (j < side)
        return np.where(ok, b[np.clip(j, 0, side - 1), np.clip(i, 0, side - 1)], 0.0)

    v = (at(x0, y0) * (1 - fx) + at(x0 + 1, y0) * fx) * (1 - fy) + (at(x0, y0 + 1) * (1 - fx) + at(x0 + 1, y0 + 1) * fx) * fy
    return (v * wa).sum(1)


def best_turn(scores):
    j = int(np.argmax(scores))
    return None if scores[j] <= 0 else -math.pi + 2 * math.pi * j / len(scores)


def peak_contrast(scores):
    """(max - min) / max of a clip's scores, 0 when nothing matched: how far the best turn stands
    out of the curve (a blurred block scores nearly the same at every turn)."""
    top = float(np.max(scores))
    return 0.0 if top <= 0 else (top - float(np.min(scores))) / top


GATES = (0.0, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.10, 0.15)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--vae", default=None)
    ap.add_argument("--sigma", type=float, default=45.0, help="colour scale in 8-bit levels")
    ap.add_argument("--radius", type=float, default=8.0, help="pixels at 64 px (scaled with the image)")
    ap.add_argument("--angles", type=int, default=360)
    ap.add_argument("--out", default=None)
    ap.add_argument("--all", action="store_true", help="score every clip (held-out test data), not the validation split")
    args = ap.parse_args()
    t0 = time.time()
    ds = D.load_dataset(args.data)
    k, _ = D.moved_symmetry(ds)
    poses = D.tool_poses(ds.actions).numpy()
    keep = np.where(k > 0)[0]
    _, va = D.split_indices([ds.instances[i] for i in keep])
    va = keep if args.all else keep[va]
    size = ds.size
    last = ds.frames[va, 6]
    if args.vae:
        import torch
        from ardup_ref.train.prep import load_vae
        from ardup_ref.train.vae import reconstruct
        torch.set_num_threads(2)
        vae = load_vae(Path(args.vae)).float()
        with torch.no_grad():
            last = np.concatenate([D.from_unit_range(reconstruct(vae, last[j:j + 128])).numpy()
                                   for j in range(0, len(last), 128)])
    radius = args.radius * size / 64
    errs, tasks, none, contrasts = [], [], 0, []
    for n, i in enumerate(va):
        to_px = lambda xy: (xy[0] / TABLE * size, xy[1] / TABLE * size)
        pick = to_px(poses[i, 0:3, :2].mean(0))
        place = to_px(poses[i, 3:5, :2].mean(0))
        first = ds.frames[i, 0].astype(np.float64) / 127.5 - 1
        lastf = last[n].astype(np.float64) / 127.5 - 1
        scores = turn_scores(first, lastf, pick, place, radius, args.sigma / 127.5, args.angles)
        contrasts.append(peak_contrast(scores))
        t = best_turn(scores)
        if t is None:
            none += 1
            t = 0.0
        truth = poses[i, 3:5, 5].mean()
        p = 2 * math.pi / k[i]
        errs.append(math.degrees(abs((t - truth + p / 2) % p - p / 2)))
        tasks.append(ds.tasks[i])
    e = np.array(errs)
    zero = np.array([math.degrees(abs((0 - poses[i, 3:5, 5].mean() + math.pi / k[i]) % (2 * math.pi / k[i]) - math.pi / k[i])) for i in va])
    cs = np.array(contrasts)
    per = {t: {"median_deg": round(float(np.median(e[[x == t for x in tasks]])), 1),
               "no_turn_median_deg": round(float(np.median(zero[[x == t for x in tasks]])), 1),
               "median_peak_contrast": round(float(np.median(cs[[x == t for x in tasks]])), 3)}
           for t in sorted(set(tasks))}
    # The gated reading: the match where its peak stands out by at least g, else no turn (what
    # the IDM reads).
    gated = {}
    for g in GATES:
        eg = np.where(cs >= g, e, zero)
        gated[f"{g:.2f}"] = {"median_deg": round(float(np.median(eg)), 1), "mean_deg": round(float(eg.mean()), 1),
                             "matched": round(float((cs >= g).mean()), 3),
                             "per_task_mean_deg": {t: round(float(eg[[x == t for x in tasks]].mean()), 1)
                                                   for t in sorted(set(tasks))}}
    out = {"data": Path(args.data).name, "clips": len(va), "last_frame": "vae round trip" if args.vae else "as rendered",
           "sigma_levels": args.sigma, "radius_px_at_64": args.radius, "angles": args.angles,
           "median_deg": round(float(np.median(e)), 1), "p90_deg": round(float(np.percentile(e, 90)), 1),
           "no_turn_median_deg": round(float(np.median(zero)), 1), "no_match": none, "per_task": per, "gated_by_peak_contrast": gated,
           "seconds": round(time.time() - t0)}
    print(json.dumps(out))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
