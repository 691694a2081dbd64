"""The committed fixtures must equal a fresh regeneration, and be documented."""

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

import make_fixtures
from conftest import ROOT, have_minilm

FIX = ROOT / "tests" / "fixtures"


def read(p: Path):
    with safe_open(str(p), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("fixtures")
    make_fixtures.generate(out, skip_minilm=not have_minilm())
    return out


def test_fixtures_match_regeneration(regenerated):
    files = sorted(p.relative_to(regenerated) for p in regenerated.rglob("*.safetensors"))
    assert files, "generator wrote nothing"
    for rel in files:
        new, new_meta = read(regenerated / rel)
        old, old_meta = read(FIX / rel)
        assert set(new) == set(old), rel
        assert new_meta == old_meta, rel
        for k in new:
            assert new[k].dtype == old[k].dtype and new[k].shape == old[k].shape, (rel, k)
            if new[k].is_floating_point():
                # Same machine: bitwise. Another CPU (AVX2 against the AVX-512 machine that
                # wrote them) differs in the last ulps, and a sampling loop compounds them: the
                # 4-step DDIM fixture's first x0 (guidance 1.5) came out 2.4e-4 off at a peak of
                # 3.3 on an EPYC, from model outputs 1.3e-6 apart. A change of logic moves
                # values by far more than 1e-4 of the peak.
                peak = float(old[k].double().abs().max()) if old[k].numel() else 0.0
                atol = 1e-4 * max(1.0, peak)
                assert torch.allclose(new[k].double(), old[k].double(), rtol=1e-4, atol=atol), (rel, k)
            else:
                assert torch.equal(new[k], old[k]), (rel, k)


def test_committed_set_is_complete_and_small():
    files = sorted(FIX.rglob("*.safetensors"))
    names = {str(p.relative_to(FIX)) for p in files}
    for m in ["vae/weights.safetensors", "vae_encoder/io.safetensors", "vae_decoder/io.safetensors",
              "idm/weights.safetensors", "idm/weights_f16.safetensors", "unet_ar/io.safetensors",
              "unet_video/io.safetensors", "ddim_step/io.safetensors", "ddim_loop/io.safetensors",
              "text_minilm/io.safetensors", "text_t5/io.safetensors", "taesd_decoder/io.safetensors"]:
        assert m in names, m
    assert sum(p.stat().st_size for p in files) < 10_000_000
    readme = (FIX / "README.md").read_text()
    for n in names:
        assert n in readme, f"{n} not described in tests/fixtures/README.md"


def test_weights_fixtures_have_metadata():
    for p in FIX.rglob("weights*.safetensors"):
        _, meta = read(p)
        assert meta["ardup_format"] == "1" and meta["arch"] and json.loads(meta["config"])


def test_minilm_fixture_tokens():
    t, meta = read(FIX / "text_minilm/io.safetensors")
    assert json.loads(meta["sentences"])[0] == "put the red block in the green bowl"
    # ids agree with the Rust tokenizers crate run (shared/research/torch_cpu.md section 7)
    assert t["input.ids"][0, :10].tolist() == [101, 2404, 1996, 2417, 3796, 1999, 1996, 2665, 4605, 102]
    assert torch.allclose(t["output.embedding"].norm(dim=-1), torch.ones(2), atol=1e-5)
