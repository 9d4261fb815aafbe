"""Weighted Procrustes: exact recovery, noise, reflections, weights, degenerate input, gradients."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from nonrigid.ops import axis_angle_to_matrix, uniform_rotation, weighted_procrustes


def make_problem(n=50, seed=0, dtype=torch.float64, batch=()):
    gen = torch.Generator().manual_seed(seed)
    rot = uniform_rotation(gen, dtype=torch.float64, shape=batch)
    trans = torch.randn(*batch, 3, generator=gen, dtype=torch.float64)
    src = torch.randn(*batch, n, 3, generator=gen, dtype=torch.float64)
    tgt = src @ rot.transpose(-1, -2) + trans[..., None, :]
    return src.to(dtype), tgt.to(dtype), rot.to(dtype), trans.to(dtype)


def brute_rotation_cost(src, tgt, w, rot, trans):
    return float((w[:, None] * (src @ rot.T + trans - tgt) ** 2).sum())


def test_recovers_known_motion_exactly_float64():
    src, tgt, rot, trans = make_problem()
    res = weighted_procrustes(src, tgt)
    assert (res.rot - rot).abs().max() < 1e-10 and (res.trans - trans).abs().max() < 1e-10
    assert not bool(res.degenerate)
    assert math.isfinite(float(res.condition_number)) and float(res.condition_number) >= 1


def test_float32_in_float32_out():
    src, tgt, rot, trans = make_problem(dtype=torch.float32)
    res = weighted_procrustes(src, tgt)
    assert res.rot.dtype == torch.float32 and res.trans.dtype == torch.float32
    assert (res.rot - rot).abs().max() < 1e-5 and (res.trans - trans).abs().max() < 1e-5


def test_noise_gives_the_least_squares_optimum():
    src, tgt, rot, trans = make_problem(n=200, seed=1)
    gen = torch.Generator().manual_seed(11)
    noisy = tgt + 0.01 * torch.randn(tgt.shape, generator=gen, dtype=torch.float64)
    w = torch.rand(200, generator=gen, dtype=torch.float64)
    res = weighted_procrustes(src, noisy, w)
    assert (res.rot - rot).abs().max() < 5e-3
    best = brute_rotation_cost(src, noisy, w, res.rot, res.trans)
    # No small perturbation of the answer does better (it is a minimum, not just close to the truth).
    for k in range(30):
        dv = 1e-3 * torch.randn(3, generator=gen, dtype=torch.float64)
        dt = 1e-3 * torch.randn(3, generator=gen, dtype=torch.float64)
        other = brute_rotation_cost(src, noisy, w, axis_angle_to_matrix(dv) @ res.rot, res.trans + dt)
        assert other >= best - 1e-12, f"perturbation {k} improves the cost: {other} < {best}"


def test_reflection_is_never_returned():
    # A mirrored target: the unconstrained optimum has det −1; Kabsch must return det +1.
    src, _, _, _ = make_problem(n=30, seed=2)
    mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    res = weighted_procrustes(src, mirrored)
    assert abs(float(torch.det(res.rot)) - 1) < 1e-10
    assert torch.allclose(res.rot @ res.rot.T, torch.eye(3, dtype=torch.float64), atol=1e-10)
    # Planar source (z = 0) mirrored in z: a rotation reproduces it exactly, since the plane maps to itself.
    flat = src.clone()
    flat[:, 2] = 0
    res = weighted_procrustes(flat, flat * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert abs(float(torch.det(res.rot)) - 1) < 1e-10
    assert torch.allclose(flat @ res.rot.T + res.trans, flat, atol=1e-10)
    assert math.isinf(float(res.condition_number))  # σ_min = 0 for planar input


def test_zero_weights_remove_outliers():
    src, tgt, rot, trans = make_problem(n=40, seed=3)
    gen = torch.Generator().manual_seed(12)
    corrupted = tgt.clone()
    corrupted[:15] = torch.randn(15, 3, generator=gen, dtype=torch.float64) * 5
    w = torch.ones(40, dtype=torch.float64)
    w[:15] = 0
    res = weighted_procrustes(src, corrupted, w)
    assert (res.rot - rot).abs().max() < 1e-10 and (res.trans - trans).abs().max() < 1e-10
    unweighted = weighted_procrustes(src, corrupted)
    assert (unweighted.rot - rot).abs().max() > 1e-2  # the weights are what made it work
    # Weights need not sum to one: scaling them changes nothing.
    scaled = weighted_procrustes(src, corrupted, 7.5 * w)
    assert torch.allclose(scaled.rot, res.rot, atol=1e-12) and torch.allclose(scaled.trans, res.trans, atol=1e-12)


def _degenerate_cases():
    src, tgt, _, _ = make_problem(n=10, seed=4)
    line = torch.linspace(0, 1, 10, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    nan_src = src.clone()
    nan_src[3, 1] = float("nan")
    two_w = torch.zeros(10, dtype=torch.float64)
    two_w[:2] = 1
    return {
        "all_zero_weights": (src, tgt, torch.zeros(10, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)),
        "collinear": (line, line + 1.0, None, torch.ones(3, dtype=torch.float64)),
        "collinear_float32": (line.float(), line.float() + 1.0, None, torch.ones(3, dtype=torch.float64)),
        "two_points": (src[:2], tgt[:2], None, tgt[:2].mean(0) - src[:2].mean(0)),
        "two_weighted_points": (src, tgt, two_w, tgt[:2].mean(0) - src[:2].mean(0)),
        "single_point": (src[:1], tgt[:1], None, tgt[0] - src[0]),
        "empty": (src[:0], tgt[:0], None, torch.zeros(3, dtype=torch.float64)),
        "nan": (nan_src, tgt, None, torch.zeros(3, dtype=torch.float64)),
        "target_collapsed": (src, torch.zeros_like(tgt), None, -src.mean(0)),
    }


@pytest.mark.parametrize("case", list(_degenerate_cases()))
def test_degenerate_input_warns_and_falls_back(case):
    src, tgt, w, expected_trans = _degenerate_cases()[case]
    with pytest.warns(UserWarning, match="degenerate"):
        res = weighted_procrustes(src, tgt, w)
    assert bool(res.degenerate)
    assert torch.equal(res.rot, torch.eye(3, dtype=src.dtype))
    assert torch.isfinite(res.trans).all()
    assert torch.allclose(res.trans.double(), expected_trans, atol=1e-6)
    assert math.isinf(float(res.condition_number))


def test_one_warning_per_call_for_a_batch():
    src, tgt, _, _ = make_problem(n=10, seed=5, batch=(4,))
    w = torch.ones(4, 10, dtype=torch.float64)
    w[1] = 0
    w[3] = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = weighted_procrustes(src, tgt, w)
    assert len(caught) == 1 and "2 of 4" in str(caught[0].message)
    assert res.degenerate.tolist() == [False, True, False, True]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        weighted_procrustes(src, tgt, w, warn=False)


def test_batched_equals_loop():
    src, tgt, rot, trans = make_problem(n=25, seed=6, batch=(3, 2))
    gen = torch.Generator().manual_seed(13)
    tgt = tgt + 0.05 * torch.randn(tgt.shape, generator=gen, dtype=torch.float64)
    w = torch.rand(3, 2, 25, generator=gen, dtype=torch.float64)
    res = weighted_procrustes(src, tgt, w)
    assert res.rot.shape == (3, 2, 3, 3) and res.trans.shape == (3, 2, 3) and res.degenerate.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            one = weighted_procrustes(src[i, j], tgt[i, j], w[i, j])
            assert torch.allclose(res.rot[i, j], one.rot, atol=1e-12)
            assert torch.allclose(res.trans[i, j], one.trans, atol=1e-12)
            assert torch.allclose(res.condition_number[i, j], one.condition_number, rtol=1e-10)


def test_grad_and_no_grad_paths_agree():
    src, tgt, _, _ = make_problem(n=20, seed=8, batch=(3,))
    w = torch.rand(3, 20, dtype=torch.float64)
    w[2] = 0  # one degenerate element
    with torch.no_grad():
        plain = weighted_procrustes(src, tgt, w, warn=False)
    tracked = weighted_procrustes(src.clone().requires_grad_(True), tgt, w, warn=False)
    assert torch.equal(plain.rot, tracked.rot.detach()) and torch.equal(plain.trans, tracked.trans.detach())
    assert torch.equal(plain.degenerate, tracked.degenerate)
    # svd and svdvals may differ in the last bits of σ.
    assert torch.allclose(plain.condition_number, tracked.condition_number, rtol=1e-12)


def test_gradients_are_finite_and_correct():
    src, tgt, _, _ = make_problem(n=12, seed=7)
    gen = torch.Generator().manual_seed(14)
    tgt = tgt + 0.1 * torch.randn(tgt.shape, generator=gen, dtype=torch.float64)
    w = torch.rand(12, generator=gen, dtype=torch.float64) + 0.1

    def fn(s, t, ww):
        out = weighted_procrustes(s, t, ww)
        return out.rot, out.trans

    inputs = (src.requires_grad_(True), tgt.requires_grad_(True), w.requires_grad_(True))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)
    # Degenerate elements in a batch give zero, finite gradients (no NaN leaking from the SVD).
    s2 = torch.stack([src.detach(), src.detach()]).requires_grad_(True)
    t2 = torch.stack([tgt.detach(), tgt.detach()]).requires_grad_(True)
    w2 = torch.stack([w.detach(), torch.zeros(12, dtype=torch.float64)]).requires_grad_(True)
    res = weighted_procrustes(s2, t2, w2, warn=False)
    (res.rot.sum() + res.trans.sum()).backward()
    for g in (s2.grad, t2.grad, w2.grad):
        assert torch.isfinite(g).all()
    assert s2.grad[0].abs().sum() > 0


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(5, 3\) and \(4, 3\)"):
        weighted_procrustes(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"weights \(5,\)"):
        weighted_procrustes(torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(4))
