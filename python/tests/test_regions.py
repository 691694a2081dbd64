"""The grounding probe's pairing and scores (scripts/check_grounding.py)."""

from types import SimpleNamespace
from pathlib import Path

import numpy as np
import pytest
import torch

import check_grounding as G
from ardup_ref import data as D


def _masks(n, rng):
    a = np.zeros((n, 8, 8), bool)
    b = np.zeros((n, 8, 8), bool)
    for k in range(n):
        i, j = rng.integers(0, 3, 2)
        a[k, i : i + 2, j : j + 2] = True
        b[k, 5 + i % 2 : 7 + i % 2, 5:7] = True
    return a, b


def test_a_region_that_reads_the_text_follows_it_and_one_that_ignores_it_is_a_coin():
    a, b = _masks(6, np.random.default_rng(0))
    e = torch.nn.functional.normalize(torch.randn(6, 4), dim=1)
    good = G.scores(a, b, a, b, e, e)
    assert good["follows_text"] == 1.0 and good["instructed_iou_ge_0_5"] == 1.0
    assert good["pair_region_iou_mean"] == 0.0 and good["text_cosine_mean"] == pytest.approx(1.0)
    deaf = G.scores(a, a, a, b, e, -e)
    assert deaf["follows_text"] == 0.5 and deaf["pair_region_iou_mean"] == 1.0
    assert deaf["text_cosine_mean"] == pytest.approx(-1.0)
    wrong = G.scores(b, a, a, b, e, e)
    assert wrong["follows_text"] == 0.0 and wrong["instructed_iou_mean"] == 0.0


def _ds(root, names, frames, steps):
    return SimpleNamespace(root=Path(root), files=[Path(root) / n for n in names], frames=frames,
                           meta=[{"step": s} for s in steps])


def test_twins_pair_first_episodes_by_name_and_refuse_another_scene():
    f = np.random.default_rng(1).integers(0, 256, (3, 7, 4, 4, 3), dtype=np.uint8)
    task = _ds("t", ["x-p00.safetensors", "x-p01.safetensors", "y-p00.safetensors"], f, [0, 1, 0])
    alt = _ds("a", ["y-p00.safetensors", "x-p00.safetensors", "z-p00.safetensors"], f[[2, 0, 1]], [0, 0, 0])
    assert G.twins(task, alt) == [(2, 0), (0, 1)]
    moved = _ds("a", ["x-p00.safetensors"], f[[1]], [0])
    with pytest.raises(D.DataError, match="first frame differs"):
        G.twins(task, moved)
    with pytest.raises(D.DataError, match="no first episode"):
        G.twins(task, _ds("a", ["q-p00.safetensors"], f[[0]], [0]))


def test_latent_follows_compares_each_sample_with_both_true_regions():
    za, zb = torch.zeros(3, 4, 2, 2), torch.ones(3, 4, 2, 2)
    near_a, near_b = za + 0.1, zb - 0.1
    assert G.latent_follows(near_a, near_b, za, zb).all()
    assert not G.latent_follows(near_b, near_a, za, zb).any()
    assert G.latent_follows(near_a, near_a, za, zb).mean() == 0.5
