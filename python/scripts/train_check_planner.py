"""How good are a planner's latent plans? PyTorch samples the planner on held-out validation
clips and the trained IDM turns each plan into actions, compared with the demonstration's.

    python scripts/train_check_planner.py --run RUNS/planner --runs RUNS --data DATA \
        [--checkpoint] [--n 64 --steps 10 --seed 0] [--idm FILE] [--actions frames|pick-place]

--checkpoint scores the EMA weights of RUN/checkpoint.pt (a run still training) instead of
RUN/<name>.safetensors. For each clip: z0 = VAE(x0), and for a planner that takes an active
region, o = VAE(x0 M + white (1 - M)) with the simulator's ground-truth mask M (the `gt-ar`
variant); six latents by DDIM (eta 0, no guidance, as `plan` runs it); the IDM on (z0, z1),
(z1, z2), ... Prints one JSON object:

- `plan_action_nmae`: mean |IDM(plan) - demo action| / std over the moving action dimensions;
- `true_latent_action_nmae`: the IDM on the demonstration's own latents (the ceiling the IDM
  allows), and `mean_action_nmae`: predicting the training mean (no plan at all);
- `shuffled_region_action_nmae` (planners with o): the same plans, but each conditioned on
  another clip's active region and instruction; near `plan_action_nmae` means the planner
  ignores its conditioning;
- `plan_latent_mse`: mean squared error of the planned latents against the true ones.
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
from ardup_ref.diffusion import ddim_sample, make_schedule  # noqa: E402
from ardup_ref.export import load_component  # noqa: E402
from ardup_ref.train.diffusion import unet_config  # noqa: E402
from ardup_ref.train.prep import text_embeddings  # noqa: E402
from ardup_ref.unet import UNet, build_input  # noqa: E402

MOVING_STD = 1e-3  # action dimensions with a smaller std never move (roll, pitch)


def load_planner(run: Path, checkpoint: bool):
    if not checkpoint:
        return load_component(run / f"{run.name}.safetensors")[0]
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    model = UNet(unet_config(run.name))
    model.load_state_dict(ck["ema"])
    print(f"{run.name}: EMA weights of the checkpoint at step {ck['step']}", file=sys.stderr)
    return model.eval()


def nmae(pred, target, std, moving):
    return float(((pred - target).abs() / std)[..., moving].mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--runs", type=Path, default=None, help="folder with vae/ and idm/ (default: RUN/..)")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--checkpoint", action="store_true")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--idm", type=Path, default=None, help="IDM file (default: RUNS/idm/idm.safetensors)")
    ap.add_argument("--actions", choices=["frames", "pick-place"], default="frames",
                    help="score the frames' actions, or the pick-and-place primitive read from them (`--actions`)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    runs = args.runs or args.run.parent
    try:
        phi = load_planner(args.run, args.checkpoint)
        vae, _ = load_component(runs / "vae" / "vae.safetensors")
        idm, _ = load_component(args.idm or runs / "idm" / "idm.safetensors")
        ds = D.load_dataset(args.data, labels_dirs=[])
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    train_idx, val = D.split_indices(ds.instances)
    idx = val[:: max(1, len(val) // args.n)][: args.n]
    cfg = phi.cfg
    uses_region = "active_region" in cfg.cond
    g = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        frames = ds.frames[idx]  # [N, 7, S, S, 3]
        z = vae.encode(D.to_unit_range(frames.reshape(-1, *frames.shape[2:]))).float()
        z = z.reshape(len(idx), frames.shape[1], *z.shape[1:])
        z0 = z[:, 0]
        text = text_embeddings([ds.instructions[i] for i in idx]).float()
        o = vae.encode(D.to_unit_range(D.active_images(frames[:, 0], ds.gt_masks[idx]))).float()
        sched = make_schedule(cfg.schedule, cfg.timesteps)
        x_T = torch.randn(len(idx), cfg.frames, cfg.out_channels, *z0.shape[-2:], generator=g)

        def plan(o_lat, emb):
            conds = [o_lat, z0] if uses_region else [z0]
            fn = lambda x, t: phi(build_input(x, *conds), t, text_emb=emb)  # noqa: E731
            return ddim_sample(fn, sched, cfg.objective, x_T, args.steps)

        def actions(latents):
            # Every clip starts at HOME (checked in training), which a pose-target IDM needs.
            a = idm.plan_actions(torch.cat([z0[:, None], latents], dim=1))
            return D.pick_place_actions(a) if args.actions == "pick-place" else a

        demo = torch.from_numpy(ds.actions[idx]).float()
        # Action statistics of the training split: a pose-target IDM's own are of poses.
        train_actions = torch.from_numpy(ds.actions[train_idx]).float().flatten(0, 1)
        std, mean_action = train_actions.std(0), train_actions.mean(0)
        moving = std > MOVING_STD
        planned = plan(o, text)
        out = {
            "run": args.run.name, "clips": int(len(idx)), "steps": args.steps, "actions": args.actions,
            "plan_action_nmae": nmae(actions(planned), demo, std, moving),
            "true_latent_action_nmae": nmae(actions(z[:, 1:]), demo, std, moving),
            "mean_action_nmae": nmae(mean_action.expand_as(demo), demo, std, moving),
            "plan_latent_mse": float(((planned - z[:, 1:]) ** 2).mean()),
        }
        if uses_region:
            # Each clip conditioned on another clip's region and instruction, from the same noise.
            perm = torch.roll(torch.arange(len(idx)), 1)
            out["shuffled_region_action_nmae"] = nmae(actions(plan(o[perm], text[perm])), demo, std, moving)
        per_dim = (actions(planned) - demo).abs().mean((0, 1))
        out["plan_action_mae"] = {k: float(v) for k, v in zip(D.ACTION_NAMES, per_dim)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
