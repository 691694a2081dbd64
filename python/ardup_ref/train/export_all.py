"""Finished runs (EMA weights, RUN/MODEL.safetensors in f32) to one weights folder, the file
names `ardup-gpu plan --weights DIR` loads (src/pipeline/models.rs), plus MiniLM beside them.

Each file is written to a temporary name and renamed; unfinished runs are skipped and listed.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from ..export import load_component, save_component

# run name -> (component in the metadata, file name in the weights folder)
FILES = {
    "vae": ("vae", "vae.safetensors"),
    # The same VAE with its decoder fine-tuned on active-region images; it replaces the plain
    # VAE in the weights folder once trained (the encoder, and so every latent, is the same).
    "vae_decoder": ("vae", "vae.safetensors"),
    "idm": ("idm", "idm.safetensors"),
    "active_region": ("active_region", "active_region.safetensors"),
    "planner": ("planner", "planner.safetensors"),
    "planner_no_ar": ("planner", "planner_no_ar.safetensors"),
}
TEXT_DIR = "all-minilm-l6-v2"
REPO_WEIGHTS = Path(__file__).resolve().parents[3] / "weights"


def export_all(runs: Path, out: Path, dtype: str = "f16") -> dict:
    """-> {run name: written path or None (unfinished)}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, (component, fname) in FILES.items():
        src = Path(runs) / name / f"{name}.safetensors"
        if not src.exists():
            written[name] = None
            continue
        model, _ = load_component(src)
        tmp = out / (fname + ".tmp")
        save_component(tmp, model, component, dtype)
        os.chmod(tmp, 0o644)  # safetensors writes 0600
        os.replace(tmp, out / fname)
        written[name] = str(out / fname)
    text_src = REPO_WEIGHTS / TEXT_DIR
    if text_src.is_dir() and not (out / TEXT_DIR).exists():
        tmp = out / (TEXT_DIR + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(text_src, tmp)
        os.replace(tmp, out / TEXT_DIR)
    for name, p in written.items():
        print(f"export: {name}: {p or 'not trained yet, skipped'}", flush=True)
    (out / "export.json.tmp").write_text(json.dumps({"dtype": dtype, "files": written}, indent=2))
    os.replace(out / "export.json.tmp", out / "export.json")
    return written
