"""Computed once, kept in RAM: MiniLM sentence embeddings of the instructions, VAE latents of
every frame, and latents of the pseudo-labelled active-region images o.

Caches are torch files written atomically; each records what it was computed from (per clip
its file name and a CRC of its frames, and the VAE file's size and mtime): clips it holds are
reused, others computed and added, so a grown dataset or an interrupted run costs only the rest.
"""

from __future__ import annotations

import os
import zlib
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


@torch.no_grad()
def text_tokens(instructions, cache: Path | None = None, batch: int = 64):
    """MiniLM's last hidden states of each distinct instruction, for the UNets' key/value prefix:
    (states [U, S, 384] f32, key mask [U, S] int64 right-padded to the longest, index [N] int64 of
    each instruction's row). The same states the engine's text encoder gives `plan`."""
    from ..text import load_minilm, tokenize

    uniq = sorted(set(instructions))
    table = None
    if cache is not None and Path(cache).exists():
        c = torch.load(cache, weights_only=False)
        if c.get("texts") == uniq:
            table = (c["states"], c["mask"])
    if table is None:
        model, tok = load_minilm()
        _, full = tokenize(tok, uniq)
        width = full.shape[1]
        states = torch.zeros(len(uniq), width, model.cfg.hidden_size)
        mask = torch.zeros(len(uniq), width, dtype=torch.long)
        for i in range(0, len(uniq), batch):
            ids, m = tokenize(tok, uniq[i : i + batch])
            states[i : i + batch, : ids.shape[1]] = model(ids, m)["hidden"].float() * m[..., None]
            mask[i : i + batch, : ids.shape[1]] = m
        table = (states, mask)
        if cache is not None:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            atomic_torch_save({"texts": uniq, "states": states, "mask": mask}, Path(cache))
    pos = {t: i for i, t in enumerate(uniq)}
    return table[0], table[1], torch.tensor([pos[t] for t in instructions], dtype=torch.long)


def load_vae(vae_path: Path):
    from ..export import load_component

    model, meta = load_component(vae_path)
    if meta.get("arch") != "autoencoder_kl":
        raise ValueError(f"{vae_path}: arch is {meta.get('arch')!r}, expected autoencoder_kl")
    return model


def _clip_keys(ds: Dataset, extra: np.ndarray | None = None) -> list:
    """One key per clip: its file name and a CRC of its frames (and of its row of `extra`, such
    as its mask), so that a cached row is reused only for the very clip it was computed from,
    whatever folder or order it comes in."""
    def crc(a) -> str:
        return f"{zlib.crc32(np.ascontiguousarray(a).data):08x}"

    return [f"{Path(f).name}:{crc(ds.frames[i])}" + ("" if extra is None else f":{crc(extra[i])}")
            for i, f in enumerate(ds.files)]


def _cached(cache: Path | None, ds: Dataset, stamp: str, key: str, compute, chunk: int = 4096,
            extra: np.ndarray | None = None) -> torch.Tensor:
    """Row i of the result is `compute(idx)`'s row for clip i, where `compute` maps an index array
    of clips to their rows. Clips the cache already holds (same key, same stamp) are not
    recomputed, so a grown dataset costs only its new clips; the rest are computed `chunk` clips
    at a time and the cache is rewritten after each chunk, so an interrupted run resumes there."""
    keys = _clip_keys(ds, extra)
    known, rows = {}, None
    if cache is not None and Path(cache).exists():
        c = torch.load(cache, weights_only=False)
        if c.get("stamp") == stamp and "keys" in c:
            known, rows = {k: i for i, k in enumerate(c["keys"])}, c[key]
    missing = np.array([i for i, k in enumerate(keys) if k not in known], dtype=np.int64)
    if rows is not None and len(missing) == 0 and c["keys"] == keys:
        return rows
    out, done = None, np.zeros(len(keys), dtype=bool)
    if rows is not None:
        have = np.array([i for i, k in enumerate(keys) if k in known], dtype=np.int64)
        if len(have):
            out = torch.empty((len(keys), *rows.shape[1:]), dtype=rows.dtype)
            out[torch.from_numpy(have)] = rows[torch.tensor([known[keys[i]] for i in have])]
            done[have] = True
        del rows
    for start in range(0, len(missing), chunk):
        idx = missing[start : start + chunk]
        fresh = compute(idx)
        if out is None:
            out = torch.empty((len(keys), *fresh.shape[1:]), dtype=fresh.dtype)
        out[torch.from_numpy(idx)] = fresh
        done[idx] = True
        if cache is not None:
            print(f"{Path(cache).name}: {int(done.sum())} / {len(keys)} clips", flush=True)
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            mask = torch.from_numpy(done)
            atomic_torch_save({"stamp": stamp, "keys": [k for k, d in zip(keys, done) if d], key: out[mask]},
                              Path(cache))
    return out


def frame_latents(ds: Dataset, vae_path: Path, cache: Path | None = None, first_only: bool = False) -> torch.Tensor:
    """Scaled posterior-mean latents of every frame: [N, 7, C, h, w]; `first_only`: of x0 alone,
    [N, 1, C, h, w] (all psi reads, a seventh of the encoding)."""
    from .vae import encode_frames

    model = None

    def compute(idx):
        nonlocal model
        model = model or load_vae(vae_path)
        clips = ds.frames[idx][:, :1] if first_only else ds.frames[idx]
        n, f = clips.shape[:2]
        z = encode_frames(model, clips.reshape(n * f, *clips.shape[2:]))
        return z.reshape(n, f, *z.shape[1:])

    return _cached(cache, ds, _vae_stamp(vae_path) + (":x0" if first_only else ""), "z", compute)


@torch.no_grad()
def roundtrip_frames(ds: Dataset, vae_path: Path, cache: Path | None = None, bf16: bool = True,
                     batch: int = 256) -> torch.Tensor:
    """u8 [N, 7, S, S, 3]: every clip's x0 as it is and frames 1..6 through the VAE (posterior
    mean encoded, decoded, rounded to u8), the best a planner's decoded video can look like, so
    an IDM that reads frames trains on what it will see. `bf16` runs the VAE under CPU bf16
    autocast (about twice as fast here; reconstructions within a few levels of f32's)."""
    from .vae import reconstruct

    model = None

    def compute(idx):
        nonlocal model
        model = model or load_vae(vae_path)
        clips = ds.frames[idx]
        n, f = clips.shape[:2]
        later = clips[:, 1:].reshape(n * (f - 1), *clips.shape[2:])
        out = torch.from_numpy(np.ascontiguousarray(clips))
        rec = []
        for i in range(0, len(later), batch):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                rec.append(from_unit_range(reconstruct(model, later[i : i + batch]).float()))
        out[:, 1:] = torch.cat(rec).reshape(n, f - 1, *clips.shape[2:])
        return out

    stamp = f"{_vae_stamp(vae_path)}:{'bf16' if bf16 else 'f32'}"
    return _cached(cache, ds, stamp, "frames", compute)


def active_latents(ds: Dataset, idx: np.ndarray, vae_path: Path, masks: str = "pseudo",
                   cache: Path | None = None) -> torch.Tensor:
    """Latents of o = x0 * M + white * (1 - M) of clips `idx`: [len, C, h, w]. M: the pseudo
    masks (`ardup-gpu label`), or with masks="simulator" the ground truth (the paper's
    supervised active regions). Cached per clip and mask, like the frame latents."""
    from types import SimpleNamespace

    from .vae import encode_frames

    if masks not in ("pseudo", "simulator"):
        raise ValueError(f"masks {masks!r}: expected 'pseudo' or 'simulator'")
    m = (ds.pseudo_masks if masks == "pseudo" else ds.gt_masks)[idx]
    sub = SimpleNamespace(frames=ds.frames[idx, :1], files=[ds.files[i] for i in idx])
    model = None

    def compute(rows):
        nonlocal model
        model = model or load_vae(vae_path)
        return encode_frames(model, active_images(sub.frames[rows, 0], m[rows]))

    return _cached(cache, sub, _vae_stamp(vae_path), "o", compute, extra=m)
