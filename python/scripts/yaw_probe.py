#!/usr/bin/env python3
"""Which frames show the turn a pick-and-place gives the object? A small CNN reads the moved
object's turn (modulo its symmetry, as (cos k t, sin k t)) from three choices of input frames of
the same clips: (x0, last frame: the object placed, the arm gone home), (x0, frames 4, 5: what
the IDM's place rows read with first_frame), (frames 4, 5: the plain IDM's pair).

    python python/scripts/yaw_probe.py DATA STEPS   # DATA: a sim collect folder (train suite)

Prints one JSON line per input choice, then a summary line: validation (hashed instance split)
median and p90 error in degrees modulo the object's symmetry, per task, training seconds.
Clips whose moved object is round (symmetry 0) are left out."""
import sys, json, time, math
sys.path.insert(0, 'python')
import numpy as np, torch, torch.nn as nn
from ardup_ref import data as D

torch.manual_seed(0); torch.set_num_threads(2)
ds = D.load_dataset(sys.argv[1])
k, _ = D.moved_symmetry(ds)
yaw = D.tool_poses(ds.actions).numpy()[:, 3:5, 5].mean(1)
keep = np.where(k > 0)[0]
tr, va = D.split_indices([ds.instances[i] for i in keep])
tr, va = keep[tr], keep[va]
frames = torch.as_tensor(ds.frames).permute(0, 1, 4, 2, 3)  # [N, 7, 3, S, S] u8
kt = torch.as_tensor(k).float(); yt = torch.as_tensor(yaw).float()
CHOICES = {"x0+last": [0, 6], "x0+f4+f5": [0, 4, 5], "f4+f5": [4, 5]}

def net(cin):
    c = lambda i, o: [nn.Conv2d(i, o, 3, 2, 1), nn.GroupNorm(8, o), nn.SiLU()]
    return nn.Sequential(*c(cin, 32), *c(32, 64), *c(64, 128), *c(128, 128), nn.Flatten(), nn.Linear(128 * 16, 2))

def batch(idx, sel):
    x = frames[idx][:, sel].flatten(1, 2).float() / 127.5 - 1
    return x, kt[idx], yt[idx]

def err_deg(out, kk, y):
    t = torch.atan2(out[:, 1], out[:, 0]) / kk
    p = 2 * math.pi / kk
    d = (t - y + p / 2) % p - p / 2
    return d.abs() * 57.2958

results = {}
for name, sel in CHOICES.items():
    m = net(3 * len(sel)); opt = torch.optim.AdamW(m.parameters(), 1e-3, weight_decay=1e-4)
    g = torch.Generator().manual_seed(0); t0 = time.time()
    steps = int(sys.argv[2])
    for s in range(steps):
        idx = torch.as_tensor(tr)[torch.randint(0, len(tr), (64,), generator=g)]
        x, kk, y = batch(idx, sel)
        tgt = torch.stack([torch.cos(kk * y), torch.sin(kk * y)], 1)
        loss = ((m(x) - tgt) ** 2).mean()
        opt.zero_grad(); loss.backward(); opt.step()
        for pg in opt.param_groups: pg['lr'] = 1e-3 * 0.5 * (1 + math.cos(math.pi * (s + 1) / steps))
    m.eval(); errs = []; tasks = []
    with torch.no_grad():
        for i in range(0, len(va), 256):
            idx = torch.as_tensor(va[i:i + 256]); x, kk, y = batch(idx, sel)
            errs.append(err_deg(m(x), kk, y))
    e = torch.cat(errs).numpy()
    per = {}
    for t in sorted(set(ds.tasks[i] for i in va)):
        mask = np.array([ds.tasks[i] == t for i in va])
        per[t] = round(float(np.median(e[mask])), 1)
    results[name] = {"median_deg": round(float(np.median(e)), 1), "p90_deg": round(float(np.percentile(e, 90)), 1),
                     "per_task_median_deg": per, "train_s": round(time.time() - t0), "steps": steps}
    print(name, json.dumps(results[name]), flush=True)
print(json.dumps({"clips_train": len(tr), "clips_val": len(va), "results": results}))
