"""Rotary encoding Θ(p): relative-position property, channel layout against a slow twin, constraints."""

from __future__ import annotations

import math

import pytest
import torch

from diffpcr.rotary import apply_rotary, check_rotary_dim, rotary_encoding, rotate


def slow_rotary(x, pos, voxel, base=10000.0):
    """Channel-by-channel twin of docs/DIFFPCR.md §R4 for one point: x (d,), pos (3,)."""
    d = x.shape[0]
    block = d // 3
    out = x.clone()
    for a in range(3):
        for k in range(block // 2):
            theta = float(pos[a]) / voxel * base ** (-2.0 * k / block)
            i, j = a * block + 2 * k, a * block + 2 * k + 1
            out[i] = x[i] * math.cos(theta) - x[j] * math.sin(theta)
            out[j] = x[j] * math.cos(theta) + x[i] * math.sin(theta)
    return out


def test_matches_slow_twin_float64():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 5, 24, generator=gen, dtype=torch.float64)
    pos = torch.randn(2, 5, 3, generator=gen, dtype=torch.float64)
    fast = apply_rotary(x, pos, voxel=0.04)
    for b in range(2):
        for i in range(5):
            ref = slow_rotary(x[b, i], pos[b, i], 0.04)
            assert (fast[b, i] - ref).abs().max() < 1e-12


def test_score_depends_only_on_relative_position():
    gen = torch.Generator().manual_seed(2)
    d = 24
    a = torch.randn(1, 7, d, generator=gen, dtype=torch.float64)
    b = torch.randn(1, 7, d, generator=gen, dtype=torch.float64)
    p = torch.randn(1, 7, 3, generator=gen, dtype=torch.float64)
    q = torch.randn(1, 7, 3, generator=gen, dtype=torch.float64)
    shift = torch.tensor([0.7, -1.3, 2.1], dtype=torch.float64)
    score = (apply_rotary(a, p, 0.04) * apply_rotary(b, q, 0.04)).sum(-1)
    moved = (apply_rotary(a, p + shift, 0.04) * apply_rotary(b, q + shift, 0.04)).sum(-1)
    assert (score - moved).abs().max() < 1e-9
    # ⟨Θ(p)a, Θ(q)b⟩ = ⟨a, Θ(q − p)b⟩
    rel = (a * apply_rotary(b, q - p, 0.04)).sum(-1)
    assert (score - rel).abs().max() < 1e-9
    # and it does depend on q − p
    other = (apply_rotary(a, p, 0.04) * apply_rotary(b, q + 0.05, 0.04)).sum(-1)
    assert (score - other).abs().max() > 1e-3


def test_norm_preserved_and_no_gradient_to_positions():
    x = torch.randn(1, 4, 12, dtype=torch.float64, requires_grad=True)
    pos = torch.randn(1, 4, 3, dtype=torch.float64, requires_grad=True)
    enc = rotary_encoding(pos, 12, 0.04)
    assert not enc.cos.requires_grad and not enc.sin.requires_grad
    y = rotate(x, enc)
    assert (y.norm(dim=-1) - x.norm(dim=-1)).abs().max() < 1e-12
    y.sum().backward()
    assert x.grad is not None and pos.grad is None


def test_frequencies_of_the_paper_width():
    enc = rotary_encoding(torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64), 528, voxel=1.0)
    theta = torch.atan2(enc.sin[0, 0, :176], enc.cos[0, 0, :176])  # x block; angle = ω_k at v = 1 voxel
    assert abs(float(theta[0]) - 1.0) < 1e-12 and abs(float(theta[1]) - theta[0]) < 1e-12  # pair shares θ
    assert abs(float(theta[-1]) - 10000 ** (-2 * 87 / 176)) < 1e-15  # ≈ 1.1e-4 rad/voxel, 88 frequencies
    assert (enc.sin[0, 0, 176:] == 0).all()  # y and z blocks see v = 0


@pytest.mark.parametrize("d", [8, 9, 10, 15, 0])
def test_bad_width_raises(d):
    with pytest.raises(ValueError, match="d = "):
        check_rotary_dim(d)


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        apply_rotary(torch.zeros(1, 4, 12), torch.zeros(1, 5, 3), 0.04)
    with pytest.raises(ValueError):
        rotary_encoding(torch.zeros(1, 4, 2), 12, 0.04)
    with pytest.raises(ValueError):
        rotary_encoding(torch.zeros(1, 4, 3), 12, 0.0)
