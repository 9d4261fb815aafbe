"""Cosine schedule values, q_sample statistics, the DDIM step written out, the sampler's step bookkeeping."""

from __future__ import annotations

import math

import pytest
import torch

from diffpcr.diffusion import (CosineSchedule, ddim_sample, ddim_step, q_sample, sample_timesteps,
                               timestep_pairs)

SCHED = CosineSchedule(1000, 0.008)


def test_schedule_check_values():
    a = SCHED.alphas_cumprod
    assert abs(float(SCHED.betas[0]) - 4.13e-5) < 5e-8
    assert abs(float(a[0]) - 0.999959) < 5e-7
    assert abs(float(a[499]) - 0.494) < 5e-4
    assert abs(float(a[999]) - 2.4e-9) < 5e-11
    assert (SCHED.betas > 0).all() and (SCHED.betas <= 0.999).all() and (a[1:] < a[:-1]).all()


def test_q_sample_mean_and_variance():
    gen = torch.Generator().manual_seed(0)
    n = 4000
    e0 = (torch.rand(1, 6, 5, generator=gen) > 0.7).double().expand(n, 6, 5)
    t = torch.tensor([10, 400, 950] * (n // 3) + [10] * (n - 3 * (n // 3)))
    noise = torch.randn(n, 6, 5, generator=gen, dtype=torch.float64)
    e_t = q_sample(e0, t, noise, SCHED)
    for tv in (10, 400, 950):
        sel = e_t[t == tv]
        k = sel.shape[0]
        a = float(SCHED.alphas_cumprod[tv])
        var = 1 - a
        mean_err = (sel.mean(0) - math.sqrt(a) * e0[0]).abs().max()
        var_err = (sel.var(0) - var).abs().max()
        # 5 standard errors: σ/√k for the mean, σ²·√(2/(k−1)) for the variance (30 entries each)
        assert mean_err < 5 * math.sqrt(var / k)
        assert var_err < 5 * var * math.sqrt(2 / (k - 1))


def test_q_sample_is_the_formula_per_sample():
    e0 = torch.rand(3, 4, 5, dtype=torch.float64)
    noise = torch.randn(3, 4, 5, dtype=torch.float64)
    t = torch.tensor([0, 499, 999])
    out = q_sample(e0, t, noise, SCHED)
    for i in range(3):
        a = float(SCHED.alphas_cumprod[t[i]])
        assert (out[i] - (math.sqrt(a) * e0[i] + math.sqrt(1 - a) * noise[i])).abs().max() < 1e-14
    with pytest.raises(ValueError):
        q_sample(e0, torch.tensor([0, 1]), noise, SCHED)


def test_sample_timesteps_per_sample_or_shared():
    gen = torch.Generator().manual_seed(1)
    t = sample_timesteps(64, SCHED, per_sample=True, generator=gen)
    assert t.shape == (64,) and t.dtype == torch.long and t.min() >= 0 and t.max() <= 999 and len(set(t.tolist())) > 1
    s = sample_timesteps(8, SCHED, per_sample=False, generator=gen)
    assert len(set(s.tolist())) == 1


def test_one_ddim_step_by_hand():
    gen = torch.Generator().manual_seed(2)
    e_t = torch.randn(2, 4, 5, generator=gen, dtype=torch.float64)
    e0 = torch.rand(2, 4, 5, generator=gen, dtype=torch.float64)
    t, n, eta = 949, 899, 0.7
    out = ddim_step(e_t, e0, t, n, eta, SCHED, torch.Generator().manual_seed(9))
    a_t, a_n = float(SCHED.alphas_cumprod[t]), float(SCHED.alphas_cumprod[n])
    eps = (e_t - math.sqrt(a_t) * e0) / math.sqrt(1 - a_t)
    sigma = eta * math.sqrt((1 - a_n) / (1 - a_t)) * math.sqrt(1 - a_t / a_n)
    z = torch.randn(2, 4, 5, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    ref = math.sqrt(a_n) * e0 + math.sqrt(1 - a_n - sigma ** 2) * eps + sigma * z
    assert sigma > 0.1 and (out - ref).abs().max() < 1e-13
    last = ddim_step(e_t, e0, t, n, eta, SCHED, torch.Generator().manual_seed(9), last=True)
    assert (last - (ref - sigma * z)).abs().max() < 1e-13  # z = 0 at the last step


def test_eta_zero_is_deterministic():
    e_t = torch.randn(1, 4, 5, dtype=torch.float64)
    e0 = torch.rand(1, 4, 5, dtype=torch.float64)
    a = ddim_step(e_t, e0, 500, 450, 0.0, SCHED, torch.Generator().manual_seed(1))
    b = ddim_step(e_t, e0, 500, 450, 0.0, SCHED, torch.Generator().manual_seed(2))
    c = ddim_step(e_t, e0, 500, 450, 1.0, SCHED, torch.Generator().manual_seed(1))
    d = ddim_step(e_t, e0, 500, 450, 1.0, SCHED, torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and (c - d).abs().max() > 1e-3
    fn = lambda e, t: torch.sigmoid(e)  # noqa: E731
    x = torch.randn(1, 4, 5, dtype=torch.float64)
    r1 = ddim_sample(fn, x, 20, 0.0, SCHED, torch.Generator().manual_seed(1))
    r2 = ddim_sample(fn, x, 20, 0.0, SCHED, torch.Generator().manual_seed(2))
    assert torch.equal(r1.e0_hat, r2.e0_hat) and torch.equal(r1.state, r2.state)


def test_timestep_pairs():
    pairs = timestep_pairs(20, 1000)
    taus = [p[0] for p in pairs] + [pairs[-1][1]]
    assert taus == [999, 949, 899, 849, 799, 749, 699, 649, 599, 549, 499, 449, 399, 349, 299, 249, 199, 149, 99, 49, 0]
    assert timestep_pairs(1, 1000) == [(999, 0)]
    for s in range(1, 60):  # the official float linspace + int() gives the same subsequence
        ref = list(reversed(torch.linspace(0, 999, s + 1).int().tolist()))
        got = timestep_pairs(s, 1000)
        assert [p[0] for p in got] + [got[-1][1]] == ref
    assert timestep_pairs(2, 1000, start=400) == [(400, 200), (200, 0)]
    with pytest.raises(ValueError):
        timestep_pairs(0, 1000)
    with pytest.raises(ValueError):
        timestep_pairs(1000, 1000)


def test_single_step_calls_the_denoiser_once_from_T_minus_1_to_0():
    calls = []
    target = torch.rand(2, 4, 5, dtype=torch.float64)

    def fn(e, t):
        calls.append(t.clone())
        return target

    x = torch.randn(2, 4, 5, dtype=torch.float64)
    res = ddim_sample(fn, x, 1, 0.0, SCHED)
    assert len(calls) == 1 and calls[0].tolist() == [999, 999] and calls[0].dtype == torch.long
    a_t, a_0 = float(SCHED.alphas_cumprod[999]), float(SCHED.alphas_cumprod[0])
    eps = (x - math.sqrt(a_t) * target) / math.sqrt(1 - a_t)
    assert (res.state - (math.sqrt(a_0) * target + math.sqrt(1 - a_0) * eps)).abs().max() < 1e-12
    assert torch.equal(res.e0_hat, target)


def test_final_state_is_the_last_prediction_and_trajectory():
    # A constant denoiser with η = 0 keeps ε̂ = the initial noise, so E^0 = √ᾱ_0 X + √(1 − ᾱ_0) ε exactly.
    target = torch.rand(1, 6, 7, dtype=torch.float64)
    eps = torch.randn(1, 6, 7, dtype=torch.float64)
    a_T = float(SCHED.alphas_cumprod[999])
    x = math.sqrt(a_T) * target + math.sqrt(1 - a_T) * eps
    res = ddim_sample(lambda e, t: target, x, 20, 0.0, SCHED, return_trajectory=True)
    a_0 = float(SCHED.alphas_cumprod[0])
    assert (res.state - (math.sqrt(a_0) * target + math.sqrt(1 - a_0) * eps)).abs().max() < 1e-10
    assert (res.state - res.e0_hat).abs().max() < 0.01 * (1 + eps.abs().max())  # ≈ last Ê_0, factor √ᾱ_0
    assert len(res.trajectory) == 20
    assert ddim_sample(lambda e, t: target, x, 20, 0.0, SCHED).trajectory is None


def test_noise_at_last_switch():
    fn = lambda e, t: torch.zeros_like(e)  # noqa: E731
    x = torch.randn(1, 3, 3, dtype=torch.float64)
    paper = ddim_sample(fn, x, 1, 1.0, SCHED, torch.Generator().manual_seed(0))
    official = ddim_sample(fn, x, 1, 1.0, SCHED, torch.Generator().manual_seed(0), noise_at_last=True)
    assert (paper.state - official.state).abs().max() > 1e-4
