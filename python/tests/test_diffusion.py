import math

import pytest
import torch

from ardup_ref import diffusion as D


@pytest.mark.parametrize("kind,T", [("linear", 1000), ("cosine", 100)])
def test_schedule_basics(kind, T):
    s = D.make_schedule(kind, T)
    ac = s["alphas_cumprod"]
    assert ac.dtype == torch.float64 and ac.shape == (T,)
    assert (ac[1:] < ac[:-1]).all() and 0 < ac[-1] < ac[0] < 1
    if kind == "linear":
        assert math.isclose(s["betas"][0].item(), 1e-4) and math.isclose(s["betas"][-1].item(), 0.02)
    else:
        assert s["betas"].max() <= 0.999


def test_ddim_timesteps_avdc_spacing():
    assert D.ddim_timesteps(100, 4) == [(99, 74), (74, 49), (49, 24), (24, -1)]
    assert D.ddim_timesteps(100, 100)[-1] == (0, -1)
    with pytest.raises(ValueError):
        D.ddim_timesteps(100, 0)
    with pytest.raises(ValueError):
        D.ddim_timesteps(100, 101)


@pytest.mark.parametrize("objective", ["eps", "v", "x0"])
def test_ddim_eta0_with_true_prediction_recovers_x0(objective):
    s = D.make_schedule("cosine", 100)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 6, 4, 8, 8, generator=g, dtype=torch.float64)
    eps = torch.randn(x0.shape, generator=g, dtype=torch.float64)

    def oracle(x, t):
        # The exact model output for the known (x0, eps) pair at level t.
        ti = int(t[0])
        return {"eps": eps, "v": D.v_target(s, x0, ti, eps), "x0": x0}[objective]

    # Start exactly on the forward process: every DDIM(eta=0) step stays on
    # it, so the last step (t_prev = -1) returns x0 itself.
    x_T = D.q_sample(s, x0, 99, eps)
    out = D.ddim_sample(oracle, s, objective, x_T, steps=5, eta=0.0)
    assert torch.allclose(out, x0, atol=1e-9)

    xp, px0, peps = D.ddim_step(s, objective, oracle(x_T, torch.tensor([60])), D.q_sample(s, x0, 60, eps), 60, 40)
    assert torch.allclose(px0, x0, atol=1e-9) and torch.allclose(peps, eps, atol=1e-9)
    assert torch.allclose(xp, D.q_sample(s, x0, 40, eps), atol=1e-9)


def test_ddim_eta1_single_step_matches_ddpm_posterior_std():
    s = D.make_schedule("linear", 1000)
    t = 500
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    x_t = torch.ones(1, 1, dtype=torch.float64)
    _, _, eps = D.ddim_step(s, "x0", x0, x_t, t, t - 1, eta=1.0, noise=torch.zeros_like(x_t))
    ab, abp = s["alphas_cumprod"][t], s["alphas_cumprod"][t - 1]
    sigma = math.sqrt((1 - abp) / (1 - ab)) * math.sqrt(1 - ab / abp)
    assert math.isclose(sigma**2, s["posterior_variance"][t].item(), rel_tol=1e-9)
    # and the DDPM mean with the true x0 equals the DDIM(eta=1) mean
    mean_ddpm, _ = D.ddpm_step(s, "x0", x0, x_t, t, torch.zeros_like(x_t), clip_x0=False)
    mean_ddim, _, _ = D.ddim_step(s, "x0", x0, x_t, t, t - 1, eta=1.0, noise=torch.zeros_like(x_t))
    assert torch.allclose(mean_ddpm, mean_ddim, atol=1e-9)


def test_cfg_identities():
    s = D.make_schedule("cosine", 100)
    g = torch.Generator().manual_seed(1)
    x, c, u = (torch.randn(3, 4, generator=g) for _ in range(3))
    a = D.ddim_step(s, "v", c, x, 50, 30)[0]
    assert torch.allclose(D.ddim_step(s, "v", c, x, 50, 30, model_out_uncond=u, guidance=0.0)[0], a, atol=1e-6)
    # uncond == cond: guidance has no effect whatever the weight
    assert torch.allclose(D.ddim_step(s, "v", c, x, 50, 30, model_out_uncond=c, guidance=3.0)[0], a, atol=1e-5)
    assert torch.allclose(D.cfg_eps(c, u, 2.0), u + 3.0 * (c - u), atol=1e-6)


def test_v_and_eps_conversions_consistent():
    s = D.make_schedule("cosine", 100)
    g = torch.Generator().manual_seed(2)
    x0, eps = torch.randn(5, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)
    x_t = D.q_sample(s, x0, 30, eps)
    ab = torch.tensor(float(s["alphas_cumprod"][30]), dtype=torch.float64)
    px0, peps = D.to_x0_eps("v", D.v_target(s, x0, 30, eps), x_t, ab)
    assert torch.allclose(px0, x0) and torch.allclose(peps, eps)


def test_ddpm_clamps_x0_and_no_noise_at_t0():
    s = D.make_schedule("cosine", 100)
    x_t = torch.full((4,), 3.0)
    _, x0 = D.ddpm_step(s, "x0", torch.full((4,), 5.0), x_t, 10, torch.randn(4))
    assert torch.equal(x0, torch.ones(4))
    a, _ = D.ddpm_step(s, "eps", torch.zeros(4), x_t, 0, torch.randn(4), clip_x0=False)
    b, _ = D.ddpm_step(s, "eps", torch.zeros(4), x_t, 0, torch.randn(4), clip_x0=False)
    assert torch.equal(a, b)
