"""`ardup-gpu vae export-diffusers` writes a folder diffusers opens and decodes with as the
reference does. Needs diffusers and a built binary (ARDUP_BIN, default target/release)."""

import os
import subprocess
from pathlib import Path

import pytest
import torch

from ardup_ref.export import load_component

diffusers = pytest.importorskip("diffusers")

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("ARDUP_BIN", ROOT / "target" / "release" / "ardup-gpu"))


@pytest.mark.skipif(not BIN.exists(), reason="build ardup-gpu first (cargo build --release)")
def test_shipped_vae_opens_in_diffusers_and_decodes_like_the_reference(tmp_path):
    out = tmp_path / "vae"
    subprocess.run([str(BIN), "vae", "export-diffusers", "--out", str(out)], cwd=ROOT, check=True)
    theirs = diffusers.AutoencoderKL.from_pretrained(out).eval()
    ours, _ = load_component(ROOT / "weights" / "vae.safetensors")
    # Scaled latents, as the planner makes them; diffusers decodes unscaled ones.
    z = torch.randn(2, 4, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = ours.decode(z)
        got = theirs.decode(z / theirs.config.scaling_factor).sample
    assert theirs.config.scaling_factor == pytest.approx(ours.cfg.scaling_factor, rel=1e-6)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
