"""One safetensors file per component, architecture config in `__metadata__`.

Metadata schema (all values are strings, as safetensors requires):
  ardup_format  "1"
  component     one of COMPONENTS' keys (e.g. "vae", "planner", "idm")
  arch          "autoencoder_kl" | "taesd_decoder" | "bert" | "t5_encoder" |
                "adm_unet" | "latent_idm"
  config        JSON object of the arch's config dataclass (authoritative)
  dtype         "f32" | "f16" (storage dtype of the float tensors)
  layout        tensor layout of the module's inputs, e.g. "BFCHW"
Tensor names are the module's PyTorch state_dict keys, layouts PyTorch-native
(Conv2d [O, I, kh, kw], Conv1d [O, I, k], Linear [out, in]).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save

from .idm import IDMConfig, LatentIDM
from .text import BertConfig, BertEncoder, T5Config, T5Encoder
from .unet import UNet, UNetConfig
from .vae import AutoencoderKL, TAESDConfig, TAESDDecoder, VAEConfig

ARCHS = {
    "autoencoder_kl": (VAEConfig, AutoencoderKL, "NCHW"),
    "taesd_decoder": (TAESDConfig, TAESDDecoder, "NCHW"),
    "bert": (BertConfig, BertEncoder, "BL"),
    "t5_encoder": (T5Config, T5Encoder, "BL"),
    "adm_unet": (UNetConfig, UNet, "BFCHW"),
    "latent_idm": (IDMConfig, LatentIDM, "BFCHW"),
}

# Default file name per component (models.md section 9.4).
COMPONENTS = {
    "vae": "vae.safetensors",
    "taesd": "taesd.safetensors",
    "text_encoder": "text_encoder.safetensors",
    "active_region": "active_region.safetensors",
    "planner": "planner.safetensors",
    "idm": "idm.safetensors",
}

DTYPES = {"f32": torch.float32, "f16": torch.float16}


def arch_of(model) -> str:
    for name, (_, cls, _) in ARCHS.items():
        if type(model) is cls:
            return name
    raise TypeError(f"no arch for {type(model).__name__}")


def metadata(model, component: str, dtype: str = "f32") -> dict:
    arch = arch_of(model)
    return {
        "ardup_format": "1",
        "component": component,
        "arch": arch,
        "config": json.dumps(model.cfg.to_dict(), sort_keys=True),
        "dtype": dtype,
        "layout": ARCHS[arch][2],
    }


def state_tensors(model, dtype: str = "f32") -> dict:
    """state_dict as contiguous tensors; float tensors cast to the storage dtype."""
    out = {}
    for k, v in model.state_dict().items():
        v = v.detach()
        if v.is_floating_point():
            v = v.to(DTYPES[dtype])
        out[k] = v.contiguous().clone()
    return out


def save_component(path, model, component: str, dtype: str = "f32") -> None:
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = save(state_tensors(model, dtype), metadata=metadata(model, component, dtype))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(canonical_header(blob))
    tmp.replace(path)


def canonical_header(blob: bytes) -> bytes:
    """A safetensors file with its header's keys sorted. safetensors writes `__metadata__` in
    hash order, so two exports of the same weights differed in their bytes, and an eval
    journal (which fingerprints a weight file's bytes) refused the second one."""
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    out = {} if meta is None else {"__metadata__": dict(sorted(meta.items()))}
    out.update(sorted(header.items()))
    text = json.dumps(out, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned, as safetensors writes it
    return len(text).to_bytes(8, "little") + text + blob[8 + n :]


def read_metadata(path) -> dict:
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def load_component(path):
    """-> (model in f32, metadata); strict key check, so a renamed key fails loudly."""
    meta = read_metadata(path)
    cfg_cls, model_cls, _ = ARCHS[meta["arch"]]
    model = model_cls(cfg_cls.from_dict(json.loads(meta["config"])))
    tensors = {}
    with safe_open(str(path), framework="pt") as f:
        for k in f.keys():
            t = f.get_tensor(k)
            tensors[k] = t.float() if t.is_floating_point() else t
    model.load_state_dict(tensors, strict=True)
    return model.eval(), meta
