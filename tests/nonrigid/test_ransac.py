"""RANSAC: pose recovery under heavy outliers, determinism, the small-input fallback."""

from __future__ import annotations

import warnings

import pytest
import torch

from nonrigid.ops import ransac_rigid, uniform_rotation, weighted_procrustes


def outlier_problem(num=200, outlier_frac=0.6, noise=0.001, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    rot = uniform_rotation(gen, dtype=torch.float64)
    trans = torch.randn(3, generator=gen, dtype=torch.float64)
    src = torch.rand(num, 3, generator=gen, dtype=torch.float64) * 2 - 1  # a 2 m cube
    tgt = src @ rot.T + trans + noise * torch.randn(num, 3, generator=gen, dtype=torch.float64)
    num_out = int(round(outlier_frac * num))
    out_idx = torch.randperm(num, generator=gen)[:num_out]
    tgt[out_idx] = torch.rand(num_out, 3, generator=gen, dtype=torch.float64) * 4 - 2 + trans
    is_outlier = torch.zeros(num, dtype=torch.bool)
    is_outlier[out_idx] = True
    return src.to(dtype), tgt.to(dtype), rot, trans, is_outlier


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_pose_with_60_percent_outliers(dtype):
    src, tgt, rot, trans, is_outlier = outlier_problem(dtype=dtype)
    res = ransac_rigid(src, tgt, inlier_thresh=0.03, seed=0)
    assert res.rot.dtype == dtype
    rot_err = (res.rot.double() - rot).abs().max()
    trans_err = (res.trans.double() - trans).abs().max()
    assert rot_err < 1e-3 and trans_err < 1e-3, f"rotation error {rot_err:.2e}, translation error {trans_err:.2e}"
    # As good as an oracle that knows the true inliers (noise, not RANSAC, limits the error).
    oracle = weighted_procrustes(src.double()[~is_outlier], tgt.double()[~is_outlier])
    gap = max(float((res.rot.double() - oracle.rot).abs().max()),
              float((res.trans.double() - oracle.trans).abs().max()))
    assert gap < 1e-4, f"RANSAC vs oracle fit: {gap:.2e}"
    # Inliers found are true inliers (an outlier may land inside the threshold by chance, rarely).
    true_in = ~is_outlier
    assert (res.inlier_mask & true_in).sum() >= 0.97 * true_in.sum()
    assert (res.inlier_mask & is_outlier).sum() <= 2
    assert res.num_inliers == int(res.inlier_mask.sum())
    assert abs(float(torch.det(res.rot.double())) - 1) < 1e-6


def test_noise_free_recovery_is_exact_and_seeded():
    src, tgt, rot, trans, _ = outlier_problem(num=100, outlier_frac=0.5, noise=0.0, seed=1)
    res = ransac_rigid(src, tgt, inlier_thresh=0.01, seed=3)
    assert (res.rot - rot).abs().max() < 1e-10 and (res.trans - trans).abs().max() < 1e-10
    again = ransac_rigid(src, tgt, inlier_thresh=0.01, seed=3)
    assert torch.equal(res.rot, again.rot) and torch.equal(res.inlier_mask, again.inlier_mask)
    assert res.num_iters == again.num_iters


def test_adaptive_stop_uses_fewer_iterations_on_clean_data():
    src, tgt, _, _, _ = outlier_problem(num=100, outlier_frac=0.0, noise=0.0, seed=2)
    res = ransac_rigid(src, tgt, inlier_thresh=0.01, max_iters=10000)
    assert res.num_inliers == 100
    assert res.num_iters <= 512  # one batch suffices: the first all-inlier sample ends the search
    capped = ransac_rigid(*outlier_problem(num=100, outlier_frac=0.9, seed=2)[:2], max_iters=50, edge_ratio=0)
    assert capped.num_iters == 50


def test_edge_prefilter_keeps_the_answer():
    src, tgt, rot, trans, _ = outlier_problem(num=150, outlier_frac=0.7, seed=4)
    fast = ransac_rigid(src, tgt, inlier_thresh=0.01, seed=1)
    plain = ransac_rigid(src, tgt, inlier_thresh=0.01, seed=1, edge_ratio=0)
    assert torch.equal(fast.inlier_mask, plain.inlier_mask)
    assert torch.allclose(fast.rot, plain.rot, atol=1e-12) and (fast.rot - rot).abs().max() < 1e-3


def test_fewer_than_three_matches_gives_identity_with_warning():
    src = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    tgt = torch.tensor([[0.0, 0, 0.01], [5.0, 0, 0]])
    with pytest.warns(UserWarning, match="< 3"):
        res = ransac_rigid(src, tgt, inlier_thresh=0.05)
    assert torch.equal(res.rot, torch.eye(3)) and torch.equal(res.trans, torch.zeros(3))
    assert res.inlier_mask.tolist() == [True, False] and res.num_inliers == 1
    with pytest.warns(UserWarning):
        empty = ransac_rigid(torch.zeros(0, 3), torch.zeros(0, 3))
    assert empty.inlier_mask.shape == (0,)


def test_all_collinear_samples_fall_back():
    line = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = ransac_rigid(line, line + 0.5, max_iters=100)
    assert any("degenerate" in str(w.message) for w in caught)
    assert torch.equal(res.rot, torch.eye(3, dtype=torch.float64))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(5, 3\) and \(5, 2\)"):
        ransac_rigid(torch.zeros(5, 3), torch.zeros(5, 2))
