"""Default training settings per model (torch_cpu.md section 5: about 1.8 h each on 2 free cores).

A JSON file given with `--config` overrides these per model: {"vae": {"steps": 8000}, ...}.
"""

from __future__ import annotations

import json
from pathlib import Path

from .common import TrainConfig

MODELS = ("vae", "idm", "vae_decoder", "active_region", "planner", "planner_no_ar")

DEFAULTS = {
    # config e, bf16 0.62-0.66 s/step at batch 32: 10k steps ~ 1.8 h, 320k frames seen.
    "vae": dict(steps=10000, batch=32, lr=2e-4, warmup=500, ema_decay=0.999),
    # The VAE's decoder fine-tuned on frames and active-region images (encoder frozen).
    "vae_decoder": dict(steps=1500, batch=16, lr=1e-4, warmup=100, ema_decay=0.999),
    # config f, 0.13 s/step at batch 256: 30k steps ~ 1.1 h.
    "idm": dict(steps=30000, batch=256, lr=3e-4, warmup=500, ema_decay=0.999, checkpoint_every=1000),
    # config d, 0.19 s/step at batch 32: 25k steps ~ 1.3 h.
    "active_region": dict(steps=25000, batch=32, lr=2e-4, warmup=500, ema_decay=0.9995, checkpoint_every=1000),
    # config b, 0.40 s/step at batch 32: 16k steps ~ 1.8 h.
    "planner": dict(steps=16000, batch=32, lr=2e-4, warmup=500, ema_decay=0.9995, checkpoint_every=1000),
    "planner_no_ar": dict(steps=16000, batch=32, lr=2e-4, warmup=500, ema_decay=0.9995, checkpoint_every=1000),
}


def train_config(model: str, overrides_file: Path | None = None, **cli) -> TrainConfig:
    """Defaults, then the JSON file's entry for `model`, then command-line values (not None)."""
    if model not in DEFAULTS:
        raise ValueError(f"unknown model {model!r}; expected one of {', '.join(MODELS)}")
    d = dict(DEFAULTS[model])
    if overrides_file is not None:
        try:
            allc = json.loads(Path(overrides_file).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{overrides_file}: cannot read training config: {e}") from e
        if not isinstance(allc, dict):
            raise ValueError(f"{overrides_file}: expected a JSON object of model -> settings")
        d.update(allc.get(model, {}))
    d.update({k: v for k, v in cli.items() if v is not None})
    known = set(TrainConfig.__dataclass_fields__)
    extra = {k: d.pop(k) for k in list(d) if k not in known}
    cfg = TrainConfig(**d)
    cfg.extra.update(extra)
    return cfg
