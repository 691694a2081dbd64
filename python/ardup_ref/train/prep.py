"""Computed once, kept in RAM: MiniLM sentence embeddings of the instructions, VAE latents of
every frame, and latents of the pseudo-labelled active-region images o.

Caches are torch files written atomically; each records what it was computed from (file
names, the VAE file's size and mtime), and a stale cache is recomputed instead of used.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..data import Dataset, active_images, from_unit_range
from .common import atomic_torch_save


def _vae_stamp(vae_path: Path) -> str:
    st = os.stat(vae_path)
    return f"{Path(vae_path).name}:{st.st_size}:{int(st.st_mtime)}"


@torch.no_grad()
def text_embeddings(instructions, cache: Path | None = None, batch: int = 64) -> torch.Tensor:
    """[N, 384] L2-normalised mean-pooled MiniLM vectors (what Rust's plan feeds the UNets).

    Only the distinct instructions are embedded.
    """
    from ..text import load_minilm, tokenize

    uniq = sorted(set(instructions))
    table = None
    if cache is not None and Path(cache).exists():
        c = torch.load(cache, weights_only=False)
        if c.get("texts") == uniq:
            table = c["emb"]
    if table is None:
        model, tok = load_minilm()
        parts = []
        for i in range(0, len(uniq), batch):
            ids, mask = tokenize(tok, uniq[i : i + batch])
            parts.append(model(ids, mask)["embedding"].float())
        table = torch.cat(parts)
        if cache is not None:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            atomic_torch_save({"texts": uniq, "emb": table}, Path(cache))
    pos = {t: i for i, t in enumerate(uniq)}
    return table[torch.tensor([pos[t] for t in instructions])]


def load_vae(vae_path: Path):
    from ..export import load_component

    model, meta = load_component(vae_path)
    if meta.get("arch") != "autoencoder_kl":
        raise ValueError(f"{vae_path}: arch is {meta.get('arch')!r}, expected autoencoder_kl")
    return model


def _cached(cache: Path | None, ds: Dataset, stamp: str, key: str, compute) -> torch.Tensor:
    """`compute()`, or the cache's `key` when it was computed from the same episode files and
    VAE stamp; a fresh result is written to the cache."""
    names = [Path(f).name for f in ds.files]
    if cache is not None and Path(cache).exists():
        c = torch.load(cache, weights_only=False)
        if c.get("files") == names and c.get("vae") == stamp:
            return c[key]
    value = compute()
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        atomic_torch_save({"files": names, "vae": stamp, key: value}, Path(cache))
    return value


def frame_latents(ds: Dataset, vae_path: Path, cache: Path | None = None) -> torch.Tensor:
    """Scaled posterior-mean latents of every frame: [N, 7, C, h, w]."""
    from .vae import encode_frames

    def compute():
        n, f = ds.frames.shape[:2]
        z = encode_frames(load_vae(vae_path), ds.frames.reshape(n * f, *ds.frames.shape[2:]))
        return z.reshape(n, f, *z.shape[1:])

    return _cached(cache, ds, _vae_stamp(vae_path), "z", compute)


@torch.no_grad()
def roundtrip_frames(ds: Dataset, vae_path: Path, cache: Path | None = None, bf16: bool = True,
                     batch: int = 256) -> torch.Tensor:
    """u8 [N, 7, S, S, 3]: every clip's x0 as it is and frames 1..6 through the VAE (posterior
    mean encoded, decoded, rounded to u8), the best a planner's decoded video can look like, so
    an IDM that reads frames trains on what it will see. `bf16` runs the VAE under CPU bf16
    autocast (about twice as fast here; reconstructions within a few levels of f32's)."""
    from .vae import reconstruct

    def compute():
        model = load_vae(vae_path)
        n, f = ds.frames.shape[:2]
        later = ds.frames[:, 1:].reshape(n * (f - 1), *ds.frames.shape[2:])
        out = torch.from_numpy(ds.frames.copy())
        rec = []
        for i in range(0, len(later), batch):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                rec.append(from_unit_range(reconstruct(model, later[i : i + batch]).float()))
        out[:, 1:] = torch.cat(rec).reshape(n, f - 1, *ds.frames.shape[2:])
        return out

    stamp = f"{_vae_stamp(vae_path)}:{'bf16' if bf16 else 'f32'}"
    return _cached(cache, ds, stamp, "frames", compute)


def active_latents(ds: Dataset, idx: np.ndarray, vae_path: Path) -> torch.Tensor:
    """Latents of o = x0 * M + white * (1 - M) from the pseudo masks of clips `idx`: [len, C, h, w]."""
    from .vae import encode_frames

    model = load_vae(vae_path)
    o = active_images(ds.frames[idx, 0], ds.pseudo_masks[idx])
    return encode_frames(model, o)
