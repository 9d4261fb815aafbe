"""IDW interpolation against a slow loop twin of Lepard's blend_anchor_motion, and closed forms."""

from __future__ import annotations

import math

import pytest
import torch

from nonrigid.flow import idw_interpolate


def idw_loop(query, anchors, values, k=3, radius=0.1, far=1e10, min_dist=1e-10):
    """One query at a time, plain Python arithmetic on each neighbour (float64)."""
    out = []
    for q in query.double().tolist():
        dists = [math.dist(q, a) for a in anchors.double().tolist()]
        order = sorted(range(len(dists)), key=lambda i: dists[i])[: min(k, len(dists))]
        ds = []
        for i in order:
            d = max(dists[i], min_dist)
            if radius is not None and d > radius:
                d = far
            ds.append(d)
        inv = [1.0 / d for d in ds]
        total = sum(inv)
        row = [0.0] * values.shape[1]
        for w, i in zip(inv, order):
            for c in range(values.shape[1]):
                row[c] += w / total * float(values[i, c])
        out.append(row)
    return torch.tensor(out, dtype=torch.float64).reshape(query.shape[0], values.shape[1])


@pytest.mark.parametrize("radius", [0.1, 0.25, None])
@pytest.mark.parametrize("channels", [1, 3, 5])
def test_matches_loop_twin(radius, channels):
    gen = torch.Generator().manual_seed(channels)
    anchors = torch.rand(40, 3, generator=gen, dtype=torch.float64)
    query = torch.rand(60, 3, generator=gen, dtype=torch.float64)
    values = torch.randn(40, channels, generator=gen, dtype=torch.float64)
    got = idw_interpolate(query, anchors, values, radius=radius)
    ref = idw_loop(query, anchors, values, radius=radius)
    assert got.shape == (60, channels)
    diff = (got - ref).abs()
    assert diff.max() < 1e-12, f"largest difference {diff.max():.3g} at {divmod(int(diff.argmax()), channels)}"


def test_query_on_an_anchor_takes_its_value():
    anchors = torch.tensor([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]])
    values = torch.tensor([[1.0, 2, 3], [4.0, 5, 6], [7.0, 8, 9], [10.0, 11, 12]])
    got = idw_interpolate(anchors[:1].clone(), anchors, values)
    # Weights 1e10 vs 20 + 20: the anchor's own value to ~4e-9 relative.
    assert torch.allclose(got, values[:1], rtol=1e-7, atol=0)


def test_closed_form_weights_within_radius():
    # Query at the origin, neighbours at 0.01, 0.02, 0.04 m (all inside 0.1 m): weights ∝ 100, 50, 25.
    anchors = torch.tensor([[0.01, 0, 0], [0, 0.02, 0], [0, 0, 0.04], [1.0, 1, 1]], dtype=torch.float64)
    values = torch.tensor([[7.0], [14.0], [28.0], [1000.0]], dtype=torch.float64)
    got = idw_interpolate(torch.zeros(1, 3, dtype=torch.float64), anchors, values)
    expected = (100 * 7 + 50 * 14 + 25 * 28) / 175  # = 12.0
    assert abs(float(got) - expected) < 1e-12 and abs(expected - 12.0) < 1e-12


def test_all_neighbours_far_give_the_plain_mean():
    anchors = torch.tensor([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [5.0, 5, 5]], dtype=torch.float64)
    values = torch.tensor([[3.0, 0], [6.0, 1], [9.0, 2], [100.0, 100]], dtype=torch.float64)
    got = idw_interpolate(torch.zeros(1, 3, dtype=torch.float64), anchors, values, radius=0.1)
    assert torch.allclose(got, torch.tensor([[6.0, 1.0]], dtype=torch.float64), atol=1e-12)
    # One near neighbour dominates the two far ones completely.
    anchors[0] = torch.tensor([0.05, 0, 0], dtype=torch.float64)
    got = idw_interpolate(torch.zeros(1, 3, dtype=torch.float64), anchors, values, radius=0.1)
    assert torch.allclose(got, values[:1], atol=1e-7)
    # Without the radius rule the far anchors weigh 1/d.
    got = idw_interpolate(torch.zeros(1, 3, dtype=torch.float64), anchors, values, radius=None)
    w = torch.tensor([20.0, 0.5, 1 / 3], dtype=torch.float64)
    assert torch.allclose(got, (w[:, None] * values[:3]).sum(0, keepdim=True) / w.sum(), atol=1e-12)


def test_fewer_anchors_than_k_and_none():
    anchors = torch.tensor([[0.0, 0, 0], [0.04, 0, 0]])
    values = torch.tensor([[1.0], [3.0]])
    got = idw_interpolate(torch.tensor([[0.01, 0, 0]]), anchors, values, k=3)
    assert torch.allclose(got, torch.tensor([[(100 * 1 + 1 / 0.03 * 3) / (100 + 1 / 0.03)]]), atol=1e-6)
    single = idw_interpolate(torch.rand(4, 3), anchors[:1], values[:1])
    assert torch.equal(single, torch.ones(4, 1))
    empty = idw_interpolate(torch.rand(4, 3), torch.zeros(0, 3), torch.zeros(0, 2))
    assert torch.equal(empty, torch.zeros(4, 2))
    assert idw_interpolate(torch.zeros(0, 3), anchors, values).shape == (0, 1)


def test_dtype_and_gradients():
    gen = torch.Generator().manual_seed(9)
    anchors = torch.rand(20, 3, generator=gen)
    values = torch.randn(20, 3, generator=gen, requires_grad=True)
    query = torch.cat([anchors[:2], torch.rand(5, 3, generator=gen)]).requires_grad_(True)
    got = idw_interpolate(query, anchors, values, radius=0.3)
    assert got.dtype == torch.float32
    got.sum().backward()
    assert torch.isfinite(values.grad).all() and torch.isfinite(query.grad).all()
    # Each output row is a convex combination: the gradient w.r.t. values sums to the row count.
    assert abs(float(values.grad.sum()) - 7 * 3) < 1e-4


def test_shape_errors():
    with pytest.raises(ValueError, match=r"K = 4, got \(3, 3\)"):
        idw_interpolate(torch.zeros(2, 3), torch.zeros(4, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        idw_interpolate(torch.zeros(2, 2), torch.zeros(4, 3), torch.zeros(4, 3))


def _shepard_slow(query, anchors, values, k):
    """The modified Shepard formula written out per query point."""
    import numpy as np

    out = []
    for q in query:
        d = np.linalg.norm(anchors - q, axis=1)
        order = np.argsort(d, kind="stable")
        near, radius = order[:k], d[order[k]]
        if d[near[0]] <= 1e-12:
            out.append(values[near[0]])
            continue
        w = np.clip(radius - d[near], 0, None) / (radius * d[near])
        out.append((w[:, None] * values[near]).sum(0) / w.sum())
    return np.array(out)


def test_shepard_interpolate_against_its_formula_exact_on_anchors_and_continuous():
    import numpy as np

    from nonrigid.flow import shepard_interpolate

    rng = np.random.default_rng(0)
    anchors = rng.uniform(-1, 1, size=(60, 3))
    values = rng.normal(size=(60, 2))
    query = rng.uniform(-1, 1, size=(200, 3))
    np.testing.assert_allclose(shepard_interpolate(query, anchors, values, k=8),
                               _shepard_slow(query, anchors, values, 8), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(shepard_interpolate(anchors, anchors, values, k=8), values, atol=1e-12)
    np.testing.assert_allclose(shepard_interpolate(query, anchors, np.full((60, 1), 3.5), k=8), 3.5, atol=1e-12)
    # along a fine line the field changes by O(step) everywhere (the 4-nearest IDW jumps where its set changes)
    line = np.linspace([-0.9, -0.9, -0.9], [0.9, 0.9, 0.9], 20001)
    steps = np.abs(np.diff(shepard_interpolate(line, anchors, values, k=8), axis=0)).max()
    jumps = np.abs(np.diff(idw_interpolate(torch.from_numpy(line), torch.from_numpy(anchors),
                                           torch.from_numpy(values), k=4, radius=None).numpy(), axis=0)).max()
    assert steps < 0.05 < jumps, (steps, jumps)
    assert shepard_interpolate(query, anchors[:1], values[:1]).tolist() == [values[0].tolist()] * len(query)
