"""kNN against a brute-force twin, on both back-ends, with the edge cases."""

from __future__ import annotations

import importlib

import pytest
import torch

from nonrigid.ops import knn, nn_sq_dists

# The package re-exports the function ``knn`` under the submodule's name, so fetch the module itself.
knn_impl = importlib.import_module("nonrigid.ops.knn")


def brute_force(query: torch.Tensor, points: torch.Tensor, k: int):
    """Every pairwise squared distance in float64, fully sorted."""
    sq = ((query[:, None, :].double() - points[None, :, :].double()) ** 2).sum(-1)  # (P, N)
    d, i = sq.sort(dim=1)
    return d[:, :k], i[:, :k], sq


def assert_matches_brute(res, query, points, k, atol):
    ref_d, _, sq = brute_force(query, points, k)
    assert res.sq_dists.shape == (query.shape[0], k) and res.idx.shape == (query.shape[0], k)
    assert res.idx.dtype == torch.long
    diff = (res.sq_dists.double() - ref_d).abs()
    assert diff.max() <= atol, f"largest sq_dist difference {diff.max():.3g} at {divmod(int(diff.argmax()), k)}"
    # Indices may differ only between exact ties: their true distances must equal the reference.
    true_d = sq.gather(1, res.idx)
    gap = (true_d - ref_d).abs()
    assert gap.max() <= atol, f"index points at a farther neighbour: {gap.max():.3g}"
    assert (res.sq_dists[:, 1:] >= res.sq_dists[:, :-1]).all(), "rows must be ascending"


@pytest.mark.parametrize("backend", ["torch", "kdtree", "auto"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_brute_force(backend, dtype):
    gen = torch.Generator().manual_seed(1)
    query = torch.rand(300, 3, generator=gen, dtype=torch.float64).to(dtype)
    points = torch.rand(700, 3, generator=gen, dtype=torch.float64).to(dtype)
    res = knn(query, points, k=8, backend=backend)
    assert res.sq_dists.dtype == dtype
    assert_matches_brute(res, query, points, 8, atol=1e-6 if dtype == torch.float32 else 1e-12)


def test_auto_on_a_large_cpu_problem_matches_brute_force():
    # 1000 × 1100 pairs is above the k-d tree crossover of "auto".
    gen = torch.Generator().manual_seed(5)
    query, points = torch.rand(1000, 3, generator=gen), torch.rand(1100, 3, generator=gen)
    assert query.shape[0] * points.shape[0] >= knn_impl._KDTREE_MIN_PAIRS
    assert_matches_brute(knn(query, points, k=5), query, points, 5, atol=1e-6)


def test_far_from_origin_values_are_exact_differences():
    # Coordinates ~1e3 with neighbours 1e-3 apart: the ‖a‖² − 2ab + ‖b‖² form loses everything here
    # in float32, the recomputed differences do not.
    gen = torch.Generator().manual_seed(2)
    base = torch.rand(200, 3, generator=gen) * 0.1 + 1000.0
    query = base + 1e-3 * torch.randn(200, 3, generator=gen)
    res = knn(query, base, k=1, backend="torch")
    direct = ((query - base) ** 2).sum(-1)
    assert (res.sq_dists[:, 0] <= direct + 1e-9).all()
    assert_matches_brute(res, query, base, 1, atol=1e-6)


def test_chunking_bounds_the_block_and_keeps_results(monkeypatch):
    # Force a tiny block: 7 points per query row allows 2 queries per chunk.
    monkeypatch.setattr(knn_impl, "_MAX_BLOCK", 14)
    seen = []
    real_cdist = torch.cdist

    def spy(a, b, *args, **kw):
        seen.append(a.shape[0] * b.shape[0])
        return real_cdist(a, b, *args, **kw)

    monkeypatch.setattr(torch, "cdist", spy)
    gen = torch.Generator().manual_seed(3)
    query, points = torch.rand(11, 3, generator=gen), torch.rand(7, 3, generator=gen)
    res = knn(query, points, k=3, chunk=4096, backend="torch")
    assert max(seen) <= 14 and len(seen) == 6
    assert_matches_brute(res, query, points, 3, atol=1e-6)


def test_k_larger_than_n_is_clipped():
    query, points = torch.rand(5, 3), torch.rand(4, 3)
    for backend in ("torch", "kdtree"):
        res = knn(query, points, k=10, backend=backend)
        assert res.idx.shape == (5, 4)
        assert torch.equal(res.idx.sort(dim=1).values, torch.arange(4).expand(5, 4))


def test_empty_inputs():
    res = knn(torch.zeros(0, 3), torch.rand(9, 3), k=2)
    assert res.sq_dists.shape == (0, 2) and res.idx.shape == (0, 2) and res.idx.dtype == torch.long
    res = knn(torch.rand(4, 3), torch.zeros(0, 3), k=2)
    assert res.sq_dists.shape == (4, 0)


def test_ties_and_self_query():
    # The 8 corners of a cube queried at its centre: all equidistant (exact ties).
    corners = torch.tensor([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    for backend in ("torch", "kdtree"):
        res = knn(torch.full((1, 3), 0.5), corners, k=8, backend=backend)
        assert torch.allclose(res.sq_dists, torch.full((1, 8), 0.75))
        assert sorted(res.idx[0].tolist()) == list(range(8))
        self_res = knn(corners, corners, k=1, backend=backend)
        assert torch.equal(self_res.idx[:, 0], torch.arange(8)) and (self_res.sq_dists == 0).all()


def test_higher_dimension_and_gradients():
    gen = torch.Generator().manual_seed(4)
    query = torch.rand(20, 16, generator=gen, dtype=torch.float64, requires_grad=True)
    points = torch.rand(50, 16, generator=gen, dtype=torch.float64, requires_grad=True)
    res = knn(query, points, k=4)
    assert_matches_brute(res, query.detach(), points.detach(), 4, atol=1e-12)
    res.sq_dists.sum().backward()
    # d/dq Σ_k ‖q − p_k‖² = 2 Σ_k (q − p_k)
    expected = 2 * (query.detach()[:, None, :] - points.detach()[res.idx]).sum(1)
    assert torch.allclose(query.grad, expected, atol=1e-12)
    assert torch.isfinite(points.grad).all()


def test_nn_sq_dists_and_errors():
    query, points = torch.rand(6, 3), torch.rand(9, 3)
    assert torch.allclose(nn_sq_dists(query, points), knn(query, points).sq_dists[:, 0])
    with pytest.raises(ValueError, match=r"\(6, 3\) and \(9, 2\)"):
        knn(query, points[:, :2])
    with pytest.raises(ValueError, match="backend"):
        knn(query, points, backend="faiss")
    with pytest.raises(ValueError, match="at least one point"):
        nn_sq_dists(query, points[:0])
