"""Soft Procrustes: recovery from a permuted one-to-one matrix, top-K against a full-sort twin, the gate."""

from __future__ import annotations

import warnings

import torch

from nonrigid.ops import uniform_rotation, weighted_procrustes
from diffpcr.soft_procrustes import soft_procrustes, warp_points


def make_pair(n=30, m=36, seed=0, noise=0.0, background=0.02):
    gen = torch.Generator().manual_seed(seed)
    rot = uniform_rotation(gen, dtype=torch.float64)
    trans = torch.randn(3, generator=gen, dtype=torch.float64)
    src = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    tgt = torch.randn(m, 3, generator=gen, dtype=torch.float64) * 2
    perm = torch.randperm(m, generator=gen)[:n]  # source i ↔ target perm[i]
    tgt[perm] = src @ rot.T + trans + noise * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    matrix = background * torch.rand(n, m, generator=gen, dtype=torch.float64)
    matrix[torch.arange(n), perm] = 0.6 + 0.3 * torch.rand(n, generator=gen, dtype=torch.float64)
    return src, tgt, matrix, rot, trans


def test_recovers_known_motion_from_permuted_matrix():
    # N = M: the K = max(N, M) largest entries are exactly the true pairs, so the fit is exact
    src, tgt, matrix, rot, trans = make_pair(n=30, m=30)
    res = soft_procrustes(matrix[None], src[None], tgt[None], max_condition_num=1e9)
    assert (res.rot[0] - rot).abs().max() < 1e-10 and (res.trans[0] - trans).abs().max() < 1e-10
    assert not bool(res.degenerate[0])
    # noisy points (σ = 1e-3) and M > N (6 background entries of weight ≤ 0.02 among the K = 36)
    src, tgt, matrix, rot, trans = make_pair(seed=1, noise=1e-3)
    res = soft_procrustes(matrix[None], src[None], tgt[None], max_condition_num=1e9)
    assert (res.rot[0] - rot).abs().max() < 2e-2 and (res.trans[0] - trans).abs().max() < 2e-2
    exact = soft_procrustes(make_pair(seed=1, background=0.0)[2][None], src[None], tgt[None], max_condition_num=1e9)
    assert (exact.rot[0] - rot).abs().max() < 5e-3


def test_batched_with_padding_equals_each_element_alone():
    a = make_pair(n=20, m=25, seed=2, background=0.0)
    b = make_pair(n=30, m=36, seed=3, background=0.0)
    n, m = 30, 36
    src = torch.zeros(2, n, 3, dtype=torch.float64)
    tgt = torch.zeros(2, m, 3, dtype=torch.float64)
    mat = torch.full((2, n, m), 5.0, dtype=torch.float64)  # large garbage at padded entries must be ignored
    sm = torch.zeros(2, n, dtype=torch.bool)
    tm = torch.zeros(2, m, dtype=torch.bool)
    for i, (s, t, x, _, _) in enumerate((a, b)):
        src[i, : len(s)], tgt[i, : len(t)], mat[i, : len(s), : len(t)] = s, t, x
        sm[i, : len(s)], tm[i, : len(t)] = True, True
    res = soft_procrustes(mat, src, tgt, sm, tm, max_condition_num=1e9)
    for i, (s, t, x, rot, trans) in enumerate((a, b)):
        alone = soft_procrustes(x[None], s[None], t[None], max_condition_num=1e9)
        assert (res.rot[i] - alone.rot[0]).abs().max() < 1e-12
        assert (res.rot[i] - rot).abs().max() < 1e-10 and (res.trans[i] - trans).abs().max() < 1e-10


def test_topk_equals_full_sort_twin():
    gen = torch.Generator().manual_seed(4)
    n, m = 15, 22
    src = torch.randn(1, n, 3, generator=gen, dtype=torch.float64)
    tgt = torch.randn(1, m, 3, generator=gen, dtype=torch.float64)
    mat = torch.rand(1, n, m, generator=gen, dtype=torch.float64)
    res = soft_procrustes(mat, src, tgt, max_condition_num=1e12, sample_rate=0.5)
    k = int(max(n, m) * 0.5)
    vals, idx = mat.flatten().sort(descending=True)  # the official full sort
    w = vals[:k] / (vals[:k].abs().sum() + 1e-4)
    twin = weighted_procrustes(src[0][idx[:k] // m], tgt[0][idx[:k] % m], w, warn=False)
    assert (res.raw_rot[0] - twin.rot).abs().max() < 1e-12
    assert (res.raw_trans[0] - twin.trans).abs().max() < 1e-12


def test_degenerate_input_gives_identity_and_flag_without_warning():
    src, tgt, matrix, _, _ = make_pair(seed=5)
    zero = torch.zeros_like(matrix)
    line = src.clone()
    line[:, 1:] = 0.0  # collinear source nodes
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = soft_procrustes(torch.stack([zero, matrix]), torch.stack([src, line]), torch.stack([tgt, tgt]))
    eye = torch.eye(3, dtype=torch.float64)
    assert res.degenerate.tolist() == [True, True]
    assert (res.rot - eye).abs().max() == 0 and (res.trans == 0).all()
    assert torch.isfinite(res.raw_rot).all()


def test_condition_gate():
    src, tgt, matrix, rot, _ = make_pair(n=30, m=30, seed=6)
    ok = soft_procrustes(matrix[None], src[None], tgt[None], max_condition_num=1e9)
    cond = float(ok.condition_number[0])
    assert 1 <= cond < 1e9
    gated = soft_procrustes(matrix[None], src[None], tgt[None], max_condition_num=cond * 0.999)
    assert bool(gated.degenerate[0]) and torch.equal(gated.rot[0], torch.eye(3, dtype=torch.float64))
    assert (gated.raw_rot[0] - rot).abs().max() < 1e-10  # the ungated fit is still there
    never = soft_procrustes(matrix[None], src[None], tgt[None], max_condition_num=0.0)
    assert bool(never.degenerate[0])


def test_gradient_reaches_the_matrix_and_dtype_kept():
    src, tgt, matrix, _, _ = make_pair(seed=7, noise=0.05)
    mat = matrix[None].float().requires_grad_(True)
    res = soft_procrustes(mat, src[None].float(), tgt[None].float(), max_condition_num=1e9)
    assert res.rot.dtype == torch.float32
    warp_points(src[None].float(), res.rot, res.trans).sum().backward()
    assert mat.grad is not None and torch.isfinite(mat.grad).all() and mat.grad.abs().sum() > 0
