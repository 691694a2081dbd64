"""What each `python -m ardup_ref.train MODEL` command does: load data, train, finish (EMA
weights to RUN/MODEL.safetensors and a few quality numbers in RUN/metrics.json)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from .. import data as D
from ..export import load_component, save_component
from .common import Trainer, atomic_write_text
from .configs import train_config
from .label import chunk_dirs


def _runs_root(args) -> Path:
    if args.runs is not None:
        return args.runs
    if args.run is not None:
        return args.run.parent
    raise ValueError("give --run RUN_DIR or --runs RUNS_ROOT")


def _run_dir(args) -> Path:
    return args.run if args.run is not None else _runs_root(args) / args.model


def _labels_dirs(args) -> list:
    out = []
    for d in args.labels:
        chunks = chunk_dirs(d)
        out += chunks if chunks else [d]
    return out


def _need_data(args) -> D.Dataset:
    if args.data is None:
        raise ValueError(f"{args.model}: --data DIR (a sim collect folder) is required")
    t = time.time()
    ds = D.load_dataset(args.data, _labels_dirs(args), limit=args.limit)
    print(f"data: {len(ds)} clips ({ds.has_label.sum()} pseudo-labelled) from {args.data} in {time.time() - t:.0f} s", flush=True)
    return ds


def _eval_split(ds):
    """(train, val); a dataset too small for a validation instance is scored on its training clips."""
    train, val = D.split_indices(ds.instances)
    if len(val) == 0:
        print("warning: no validation instance in this dataset; metrics use training clips", flush=True)
        val = train
    return train, val


def save_atomic(path: Path, model, component: str, dtype: str = "f32") -> None:
    tmp = path.with_name(path.stem + ".tmp.safetensors")
    save_component(tmp, model, component, dtype)
    os.chmod(tmp, 0o644)  # safetensors writes 0600
    os.replace(tmp, path)


def _cfg(args):
    cfg = train_config(
        args.model, args.config, steps=args.steps, batch=args.batch, lr=args.lr, precision=args.precision,
        threads=args.threads, seed=args.seed, checkpoint_every=args.checkpoint_every, device=args.device,
    )
    # Threads for data preparation; the training loop tunes its own (common.ThreadTuner).
    torch.set_num_threads(cfg.threads or 2)
    return cfg


def _vae_path(args) -> Path:
    p = _runs_root(args) / "vae" / "vae.safetensors"
    if not p.exists():
        raise FileNotFoundError(f"{p}: the trained VAE is missing; run `python -m ardup_ref.train vae` first")
    return p


def _latents(args, ds):
    from .prep import frame_latents

    return frame_latents(ds, _vae_path(args), _runs_root(args) / "latents" / "frames.pt")


# ---------------------------------------------------------------------------
def run_vae(args) -> int:
    from .vae import VAETask, default_vae_config, encode_frames, latent_std, reconstruct, tiny_vae_config

    cfg = _cfg(args)
    ds = _need_data(args)
    train, val = _eval_split(ds)
    frames = ds.frames[train].reshape(-1, *ds.frames.shape[2:])
    vcfg = tiny_vae_config() if args.tiny else default_vae_config()
    task = VAETask(frames, vcfg, {"clips": int(len(train)), "val_clips": int(len(val)), "dataset": dataset_label(args.data)},
                   edge_weight=float(cfg.extra.get("edge_weight", 0.0)),
                   fg_weight=float(cfg.extra.get("fg_weight", 0.0)),
                   crop=int(cfg.extra.get("crop", 0)), crop_fg=float(cfg.extra.get("crop_fg", 0.0)),
                   full_frac=float(cfg.extra.get("full_frac", 0.0)))
    run = _run_dir(args)
    tr = Trainer(task, cfg, run)
    code = tr.fit()
    if code != 0 or not tr.is_main:  # other torchrun ranks: rank 0 evaluates and saves
        return code
    model = tr.final_model()
    # Latent scale: unit variance for the diffusion models (1/std of posterior-mean latents).
    val_frames = ds.frames[val].reshape(-1, *ds.frames.shape[2:])
    sample = val_frames[np.random.default_rng(0).permutation(len(val_frames))[:2048]]
    std = latent_std(encode_frames(model, sample))
    model.cfg.scaling_factor = 1.0 / std
    rec = reconstruct(model, sample[:512])
    x = D.to_unit_range(sample[:512])
    l1 = float((rec - x).abs().mean())
    l1_u8 = l1 * 127.5
    # The small moved objects are what the planner must keep sharp: L1 on their pixels (the
    # ground-truth masks of x0 frames of validation clips).
    x0v, mv = ds.frames[val[:512], 0], ds.gt_masks[val[:512]] != 0
    r0 = reconstruct(model, x0v)
    e0 = ((r0 - D.to_unit_range(x0v)).abs().mean(1) * 127.5).numpy()
    obj_l1_u8 = float(e0[mv].mean()) if mv.any() else None
    write_recon_png(run / "recon.png", sample[:16], rec[:16])
    metrics = {"val_l1": l1, "val_l1_u8": l1_u8, "val_moved_object_l1_u8": obj_l1_u8, "latent_std": std, "scaling_factor": 1.0 / std,
               "steps": tr.step, "val_frames": int(len(sample))}
    atomic_write_text(run / "metrics.json", json.dumps(metrics, indent=2))
    save_atomic(run / "vae.safetensors", model, "vae")
    print(f"vae: val L1 {l1:.4f} ({l1_u8:.2f}/255), latent std {std:.4f} -> scaling_factor {1 / std:.4f}; {run / 'vae.safetensors'}", flush=True)
    return 0


def run_vae_decoder(args) -> int:
    from .vae import DecoderTask, reconstruct, region_roundtrip_iou, white_decode_mean

    cfg = _cfg(args)
    ds = _need_data(args)
    train, val = _eval_split(ds)
    base, _ = load_component(_vae_path(args))
    # The o images psi learns: x0 with the pseudo mask, white elsewhere (non-empty masks only).
    lab = train[ds.has_label[train]]
    lab = lab[ds.pseudo_masks[lab].reshape(len(lab), -1).sum(1) > 0]
    o = D.active_images(ds.frames[lab, 0], ds.pseudo_masks[lab])
    frames = ds.frames[train].reshape(-1, *ds.frames.shape[2:])
    task = DecoderTask(base, frames, o, o_frac=float(cfg.extra.get("o_frac", 0.5)),
                       fg_weight=float(cfg.extra.get("fg_weight", 10.0)),
                       summary={"clips": int(len(train)), "labelled_clips": int(len(lab)), "dataset": dataset_label(args.data),
                                "base": "vae/vae.safetensors"})
    run = _run_dir(args)
    tr = Trainer(task, cfg, run)
    code = tr.fit()
    if code != 0 or not tr.is_main:  # other torchrun ranks: rank 0 evaluates and saves
        return code
    model = tr.final_model()
    side = ds.frames.shape[2]
    # Validation: ground-truth masks of held-out clips (the decoder trained on pseudo masks).
    vx0, vm = ds.frames[val[:512], 0], ds.gt_masks[val[:512]]
    sample = ds.frames[val].reshape(-1, *ds.frames.shape[2:])
    sample = sample[np.random.default_rng(0).permutation(len(sample))[:512]]

    def frame_l1(m):
        return float((reconstruct(m, sample) - D.to_unit_range(sample)).abs().mean()) * 127.5

    metrics = {
        "steps": tr.step, "val_frames": int(len(sample)), "val_clips": int(len(vx0)),
        "white_decode_mean": white_decode_mean(model, side), "base_white_decode_mean": white_decode_mean(base, side),
        "region_roundtrip_iou": region_roundtrip_iou(model, vx0, vm), "base_region_roundtrip_iou": region_roundtrip_iou(base, vx0, vm),
        "val_l1_u8": frame_l1(model), "base_val_l1_u8": frame_l1(base),
    }
    atomic_write_text(run / "metrics.json", json.dumps(metrics, indent=2))
    shown = np.concatenate([sample[:8], D.active_images(vx0[:8], vm[:8])])
    write_recon_png(run / "recon.png", shown, reconstruct(model, shown))
    save_atomic(run / "vae_decoder.safetensors", model, "vae")
    print(f"vae_decoder: {json.dumps(metrics)}", flush=True)
    return 0


def write_recon_png(path: Path, frames_u8, rec) -> None:
    """Rows: originals, reconstructions, |difference| x4; each tile upscaled x4 (nearest)."""
    from PIL import Image

    orig = np.asarray(frames_u8)
    r = ((rec.permute(0, 2, 3, 1).numpy() + 1) * 127.5).round().clip(0, 255).astype(np.uint8)
    diff = np.clip(np.abs(orig.astype(np.int16) - r.astype(np.int16)) * 4, 0, 255).astype(np.uint8)
    rows = [np.concatenate(list(a), axis=1) for a in (orig, r, diff)]
    img = np.concatenate(rows, axis=0).repeat(4, 0).repeat(4, 1)
    tmp = path.with_name(path.stem + ".tmp.png")
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)


def run_encode(args) -> int:
    ds = _need_data(args)
    t = time.time()
    z = _latents(args, ds)
    print(f"encode: latents {list(z.shape)} std {float(z.std()):.4f} mean {float(z.mean()):.4f} in {time.time() - t:.0f} s", flush=True)
    return 0


def dataset_label(data: Path) -> str:
    """The dataset as the command that made it (from its index.json), for the committed
    config.json: it identifies the data without naming a folder of this machine."""
    try:
        idx = json.loads((Path(data) / "index.json").read_text())
        return (f"ardup-gpu sim collect --suite {idx['suite']} --episodes {idx['instances']} "
                f"--size {idx['size']} --seed {idx['seed']} ({idx['episodes']} clips)")
    except (OSError, ValueError, KeyError):
        return f"{Path(data).name} (no readable index.json)"


def run_idm(args) -> int:
    from .idm import IDMTask, idm_targets

    cfg = _cfg(args)
    ds = _need_data(args)
    source = str(cfg.extra.get("input", "latents"))
    if source not in ("latents", "frames", "roundtrip"):
        raise ValueError(f"idm input {source!r}: expected 'latents', 'frames' or 'roundtrip'")
    # Frames stay u8 ([N, 7, S, S, 3]); IDMTask converts them per batch. "roundtrip": frames
    # 1..6 as the VAE reconstructs them (prep.roundtrip_frames), what the IDM reads in a plan.
    if source == "frames":
        z = torch.from_numpy(ds.frames)
    elif source == "roundtrip":
        from .prep import roundtrip_frames

        z = roundtrip_frames(ds, _vae_path(args), _runs_root(args) / "latents" / "roundtrip.pt")
    else:
        z = _latents(args, ds)
    train, val = _eval_split(ds)
    target = str(cfg.extra.get("target", "delta"))
    y = idm_targets(ds.actions[train], target)
    symmetry, has_symmetry = D.moved_symmetry(ds)
    if cfg.extra.get("yaw") == "symmetric" and not has_symmetry:
        raise D.DataError(f"{args.data}: idm yaw 'symmetric' needs episodes with `moved_symmetry` "
                          "in their metadata (collect them again with this ardup-gpu)")
    mean, std = D.action_stats(y.numpy())
    task = IDMTask(z[train], torch.from_numpy(ds.actions[train]), mean, std, tiny=args.tiny, target=target,
                   keypoints=int(cfg.extra.get("keypoints", 0)), suction=str(cfg.extra.get("suction", "regress")),
                   noise=float(cfg.extra.get("latent_noise", 0.0)),
                   symmetry=symmetry[train] if cfg.extra.get("yaw") == "symmetric" else None,
                   keypoint_outputs=cfg.extra.get("keypoint_outputs", ()),
                   first_frame=bool(cfg.extra.get("first_frame", False)))
    run = _run_dir(args)
    tr = Trainer(task, cfg, run)
    code = tr.fit()
    if code != 0 or not tr.is_main:  # other torchrun ranks: rank 0 evaluates and saves
        return code
    model = tr.final_model()
    m = task.evaluate(model, z[val], torch.from_numpy(ds.actions[val]), symmetry[val] if has_symmetry else None)
    m["steps"] = tr.step
    atomic_write_text(run / "metrics.json", json.dumps(m, indent=2))
    save_atomic(run / "idm.safetensors", model, "idm")
    print(f"idm: val {json.dumps(m)}", flush=True)
    return 0


def run_diffusion(args) -> int:
    from .diffusion import DiffusionTask, scaled_config, unet_config
    from .prep import active_latents, text_embeddings, text_tokens

    from .prep import frame_latents

    cfg = _cfg(args)
    ds = _need_data(args)
    name = args.model
    if name == "active_region":  # psi reads x0 only
        z = frame_latents(ds, _vae_path(args), _runs_root(args) / "latents" / "first_frames.pt", first_only=True)
    else:
        z = _latents(args, ds)
    train, _ = D.split_indices(ds.instances)
    use_o = name in ("active_region", "planner")
    clips = cfg.extra.get("clips", "labelled")
    # o from the pseudo labels (label-free ARDuP) or the simulator's masks (the paper's
    # supervised row); with simulator masks every clip has a label.
    masks = cfg.extra.get("masks", "pseudo")
    if masks not in ("pseudo", "simulator"):
        raise ValueError(f"{name}: `masks` must be 'pseudo' or 'simulator', got {masks!r}")
    if clips == "labelled":
        # The planner without o sees the same clips as the one with o (a fair ablation).
        if masks == "pseudo":
            train = train[ds.has_label[train]]
        label = ds.pseudo_masks if masks == "pseudo" else ds.gt_masks
        # `ardup-gpu label` writes an empty mask where it finds no moving region (about 15 % of
        # clips here); o would be an all-white image, a label failure rather than a target.
        min_px = int(cfg.extra.get("min_mask_pixels", 1))
        pixels = label[train].reshape(len(train), -1).sum(1)
        print(f"{name}: {int((pixels < min_px).sum())} of {len(train)} labelled clips have masks under {min_px} px: left out", flush=True)
        train = train[pixels >= min_px]
        if len(train) == 0:
            raise ValueError(f"{name}: no pseudo-labelled training clips; run the label stage (--labels DIR)")
    elif clips != "all" or use_o:
        raise ValueError(f"{name}: `clips` must be 'labelled'{'' if use_o else ' or all'}, got {clips!r}")
    text = text_embeddings(ds.instructions, _runs_root(args) / "latents" / "text.pt")[train]
    z0 = z[train, 0]
    conds = []
    o_cache = _runs_root(args) / "latents" / f"active_{masks}.pt"
    if name == "active_region":
        target = active_latents(ds, train, _vae_path(args), masks, o_cache)[:, None]
        conds = [z0]
    else:
        target = z[train, 1:]
        if use_o:
            conds = [active_latents(ds, train, _vae_path(args), masks, o_cache), z0]
        else:
            conds = [z0]
    ucfg = scaled_config(unet_config(name, tiny=args.tiny, latent_hw=z.shape[-2:]), cfg.extra.get("unet"))
    tokens = None
    if ucfg.text_ctx_dim:
        states, key_mask, row = text_tokens(ds.instructions, _runs_root(args) / "latents" / "text_tokens.pt")
        tokens = (states, key_mask, row[torch.as_tensor(train)])
    task = DiffusionTask(name, ucfg, target, conds, text, p_uncond=float(cfg.extra.get("p_uncond", 0.1)),
                         summary={"clips": int(len(train)), "clip_set": clips, "masks": masks,
                                  "dataset": dataset_label(args.data)},
                         tokens=tokens)
    run = _run_dir(args)
    tr = Trainer(task, cfg, run)
    code = tr.fit()
    if code != 0 or not tr.is_main:  # other torchrun ranks: rank 0 evaluates and saves
        return code
    model = tr.final_model()
    m = {"steps": tr.step, "final_loss": tr_final_loss(run)}
    atomic_write_text(run / "metrics.json", json.dumps(m, indent=2))
    save_atomic(run / f"{name}.safetensors", model, "planner" if name.startswith("planner") else name)
    print(f"{name}: done, {json.dumps(m)}", flush=True)
    return 0


def tr_final_loss(run: Path):
    from .common import read_log

    rows = read_log(run)[-20:]
    return sum(r["loss"] for r in rows) / len(rows) if rows else None


def run_export(args) -> int:
    from .export_all import export_all

    if args.out is None:
        raise ValueError("export: --out WEIGHTS_DIR is required")
    export_all(_runs_root(args), args.out, args.dtype)
    return 0


COMMANDS = {
    "vae": run_vae,
    "encode": run_encode,
    "vae_decoder": run_vae_decoder,
    "idm": run_idm,
    "active_region": run_diffusion,
    "planner": run_diffusion,
    "planner_no_ar": run_diffusion,
    "export": run_export,
}


def run_command(args) -> int:
    return COMMANDS[args.model](args)
