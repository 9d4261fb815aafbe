"""KPConv against a loop twin, the shadow slot, kernel dispositions, pooling and upsampling, norms, blocks."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from diffpcr.config import BackboneConfig
from diffpcr.kpconv import (
    KPConv,
    Norm,
    ResnetBottleneckBlock,
    Segments,
    SimpleBlock,
    kernel_disposition,
    kernel_influence,
    kpconv,
    max_pool,
    nearest_upsample,
    row_groups,
)
from diffpcr.preprocess import radius_neighbours


def slow_kpconv(q, s, nbr, x, kp, w, extent, normalisation):
    """Loops over queries, neighbour slots and kernel points (float64), shadow slots skipped."""
    n, K = nbr.shape
    m = s.shape[0]
    out = torch.zeros(n, w.shape[2], dtype=torch.float64)
    for i in range(n):
        acc = torch.zeros(w.shape[2], dtype=torch.float64)
        valid = positive = 0
        for slot in range(K):
            j = int(nbr[i, slot])
            if j == m:
                continue
            valid += 1
            positive += int(float(x[j].sum()) > 0)
            for k in range(kp.shape[0]):
                d = math.sqrt(sum((float(s[j, a]) - float(q[i, a]) - float(kp[k, a])) ** 2 for a in range(3)))
                influence = max(0.0, 1.0 - d / extent)
                if influence > 0:
                    acc += influence * (x[j] @ w[k])
        if normalisation == "positive_count":
            acc /= max(positive, 1)
        elif normalisation == "valid_count":
            acc /= max(valid, 1)
        out[i] = acc
    return out


def geometry(seed=0, n_s=60, n_q=25, dl=0.05, k=10):
    gen = torch.Generator().manual_seed(seed)
    s = torch.rand(n_s, 3, generator=gen, dtype=torch.float64) * 0.3
    q = s[:n_q] + 0.01 * torch.randn(n_q, 3, generator=gen, dtype=torch.float64)
    nbr = radius_neighbours(q, s, torch.tensor([n_q]), torch.tensor([n_s]), 2.5 * dl, k, "float64")
    return q, s, nbr, gen


@pytest.mark.parametrize("normalisation", ["positive_count", "valid_count", "none"])
def test_kpconv_matches_loop_twin(normalisation):
    q, s, nbr, gen = geometry()
    assert (nbr == s.shape[0]).any() and (nbr < s.shape[0]).any()  # both real and shadow slots occur
    x = torch.randn(s.shape[0], 4, generator=gen, dtype=torch.float64)
    kp = kernel_disposition(15, 0.125, seed=0)
    w = torch.randn(15, 4, 3, generator=gen, dtype=torch.float64)
    fast = kpconv(q, s, nbr, x, kp, w, 0.1, normalisation=normalisation)
    slow = slow_kpconv(q, s, nbr, x, kp, w, 0.1, normalisation)
    err = (fast - slow).abs().max().item()
    assert err < 1e-12, f"max |fast − loop| = {err}"
    # chunking (a tiny memory bound) does not change the result
    chunked = kpconv(q, s, nbr, x, kp, w, 0.1, normalisation=normalisation, max_gather_elements=50)
    assert (chunked - fast).abs().max().item() < 1e-12


def test_shadow_slots_contribute_exactly_zero():
    q, s, nbr, gen = geometry(seed=1)
    m = s.shape[0]
    x = torch.randn(m, 5, generator=gen, dtype=torch.float64)
    kp = kernel_disposition(15, 0.125)
    w = torch.randn(15, 5, 2, generator=gen, dtype=torch.float64)
    base = kpconv(q, s, nbr, x, kp, w, 0.1, normalisation="none")
    # extra shadow columns: bit-identical output
    padded = torch.cat([nbr, torch.full((nbr.shape[0], 7), m)], dim=1)
    assert torch.equal(kpconv(q, s, padded, x, kp, w, 0.1, normalisation="none"), base)
    for norm in ("positive_count", "valid_count"):
        assert torch.equal(kpconv(q, s, padded, x, kp, w, 0.1, normalisation=norm),
                           kpconv(q, s, nbr, x, kp, w, 0.1, normalisation=norm))
    # a shadow slot reads neither a support point nor a feature: its influence row is exactly 0
    infl = kernel_influence(q, s, padded, kp, 0.1)
    assert torch.all(infl[padded == m] == 0)
    # turning a real neighbour into a shadow equals dropping that neighbour
    dropped = nbr.clone()
    dropped[0, 0] = m
    ref = slow_kpconv(q[:1], s, dropped[:1], x, kp, w, 0.1, "none")
    assert (kpconv(q, s, dropped, x, kp, w, 0.1, normalisation="none")[:1] - ref).abs().max() < 1e-12


def test_kpconv_gradcheck_features_and_weights():
    q, s, nbr, gen = geometry(seed=2, n_s=20, n_q=6, k=6)
    x = torch.randn(20, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    w = torch.randn(15, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    kp = kernel_disposition(15, 0.125)
    assert torch.autograd.gradcheck(lambda x, w: kpconv(q, s, nbr, x, kp, w, 0.1, normalisation="valid_count"),
                                    (x, w))


def test_kpconv_rejects_bad_shapes():
    q, s, nbr, gen = geometry()
    x = torch.randn(s.shape[0], 4, dtype=torch.float64)
    kp = kernel_disposition(15, 0.125)
    w = torch.randn(15, 4, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"features must be \(m, C\)"):
        kpconv(q, s, nbr, x[:-1], kp, w, 0.1)
    with pytest.raises(ValueError, match="one row per query"):
        kpconv(q[:-1], s, nbr, x, kp, w, 0.1)
    with pytest.raises(ValueError, match="int64"):
        kpconv(q, s, nbr.int(), x, kp, w, 0.1)
    with pytest.raises(ValueError, match="normalisation"):
        kpconv(q, s, nbr, x, kp, w, 0.1, normalisation="mean")


def test_kernel_disposition_is_deterministic_and_centred():
    a = kernel_disposition(15, 0.025, ratio=0.66, seed=0)
    b = kernel_disposition(15, 0.025, ratio=0.66, seed=0)
    assert a.shape == (15, 3) and torch.equal(a, b)
    assert torch.equal(a[0], torch.zeros(3, dtype=torch.float64))
    radii = a[1:].norm(dim=1)
    assert abs(radii.mean().item() - 0.66 * 0.025) < 1e-12
    # repulsion spreads the 14 points evenly on a shell: nearly equal radii, no two points close together
    assert (radii.max() - radii.min()).item() < 0.05 * 0.025
    gaps = torch.cdist(a, a) + torch.eye(15, dtype=torch.float64)
    assert gaps.min().item() > 0.5 * 0.025
    with pytest.raises(ValueError, match="at least 2"):
        kernel_disposition(1, 1.0)


def test_max_pool_and_nearest_upsample_against_loops():
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(6, 3, generator=gen) - 2.0  # all negative: the zero shadow row wins where a slot is shadow
    idx = torch.tensor([[0, 1, 6], [2, 3, 4], [5, 6, 6]])
    pooled = max_pool(x, idx)
    for i in range(3):
        rows = [x[j] if j < 6 else torch.zeros(3) for j in idx[i].tolist()]
        assert torch.equal(pooled[i], torch.stack(rows).amax(0))
    up = nearest_upsample(x, torch.tensor([[4, 0], [6, 1], [0, 6]]))
    assert torch.equal(up, torch.stack([x[4], torch.zeros(3), x[0]]))


def _cfg(**kw):
    return BackboneConfig(first_subsampling_dl=0.05, **kw)


def test_norms_against_torch_twins():
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(30, 8, generator=gen, dtype=torch.float64)
    segs = Segments((12, 18))
    stack = Norm(8, _cfg(norm="instance_stack")).double()
    ref = F.instance_norm(x.T.unsqueeze(0), eps=1e-5).squeeze(0).T
    assert (stack(x) - ref).abs().max() < 1e-12
    cloud = Norm(8, _cfg(norm="instance_cloud")).double()
    ref = torch.cat([F.instance_norm(x[:12].T.unsqueeze(0), eps=1e-5), F.instance_norm(x[12:].T.unsqueeze(0), eps=1e-5)],
                    dim=2).squeeze(0).T
    assert (cloud(x, segs) - ref).abs().max() < 1e-12
    with pytest.raises(ValueError, match="segments"):
        cloud(x)
    with pytest.raises(ValueError, match="segments"):
        cloud(x, Segments((12, 17)))
    group = Norm(8, _cfg(norm="group", norm_groups=4)).double()
    assert (group(x) - F.group_norm(x, 4, eps=1e-5)).abs().max() < 1e-12
    assert isinstance(Norm(8, _cfg(norm="batch")).inner, torch.nn.BatchNorm1d)
    bias = Norm(8, _cfg(norm="none"))
    assert torch.equal(bias(x.float()), x.float())  # zero-initialised bias
    with pytest.raises(ValueError, match="norm must be one of"):
        Norm(8, _cfg(norm="layer"))


def test_resnet_block_structure_follows_reference():
    cfg = _cfg()
    same = ResnetBottleneckBlock(16, 64, 0, cfg)  # in = out/4: no first unary; in ≠ out: a shortcut unary
    assert same.unary1 is None and same.shortcut is not None
    wide = ResnetBottleneckBlock(64, 64, 0, cfg, strided=True)
    assert wide.unary1 is not None and wide.shortcut is None
    assert abs(wide.conv.radius - 2.5 * 0.05) < 1e-15 and abs(wide.conv.extent - 2.0 * 0.05) < 1e-15
    deeper = SimpleBlock(1, 8, 2, cfg)
    assert abs(deeper.conv.radius - 2.5 * 0.2) < 1e-15  # dl_2 = 4·dl_0
    with pytest.raises(ValueError, match="divisible by 4"):
        ResnetBottleneckBlock(8, 10, 0, cfg)


def test_kpconv_module_cache_gives_identical_output():
    q, s, nbr, gen = geometry(seed=5)
    cfg = _cfg(neighbour_normalisation="positive_count")
    conv_a = KPConv(4, 6, 0.125, 0.1, cfg).double()
    conv_b = KPConv(4, 6, 0.125, 0.1, cfg).double()
    x = torch.randn(s.shape[0], 4, generator=gen, dtype=torch.float64)
    cache: dict = {}
    ya, yb = conv_a(q, s, nbr, x, cache), conv_b(q, s, nbr, x, cache)

    def influences():
        return [key for key in cache if key[0] != "row_groups"]

    assert len(influences()) == 1  # one influence tensor shared by both layers (same geometry, same kernel values)
    assert torch.equal(ya, conv_a(q, s, nbr, x)) and torch.equal(yb, conv_b(q, s, nbr, x))
    # a layer whose kernel points differ (e.g. loaded from a checkpoint) gets its own entry
    with torch.no_grad():
        conv_b.kernel_points.mul_(0.9)
    conv_b(q, s, nbr, x, cache)
    assert len(influences()) == 2


def _ragged(seed=0, n_s=400, n_q=300, dl=0.05, k=40):
    """A geometry whose rows have very different neighbour counts (a dense cluster and a sparse spread)."""
    gen = torch.Generator().manual_seed(seed)
    dense = torch.rand(n_s // 2, 3, generator=gen, dtype=torch.float64) * 0.15
    sparse = torch.rand(n_s - n_s // 2, 3, generator=gen, dtype=torch.float64) * 1.0
    s = torch.cat([dense, sparse])
    q = s[torch.randperm(n_s, generator=gen)[:n_q]]
    nbr = radius_neighbours(q, s, torch.tensor([n_q]), torch.tensor([n_s]), 2.5 * dl, k, "float64")
    return q, s, nbr, gen


def test_row_groups_cut_only_shadow_columns_and_invert_their_order():
    m = 9
    nbr = torch.tensor([[0, 1, 2, 3], [4, m, m, m], [5, 6, m, m], [m, m, m, m], [7, m, 8, m], [1, 2, 3, m]])
    groups = row_groups(nbr, m, max_groups=3, min_rows=2, min_saving=0.0)
    assert groups is not None and len(groups.rows) == 3
    # the slow twin: each row's columns up to its last non-shadow slot, widest rows first (stable)
    last = [max([c + 1 for c in range(4) if int(nbr[i, c]) < m], default=0) for i in range(6)]
    order = sorted(range(6), key=lambda i: -last[i])
    assert torch.cat(groups.rows).tolist() == order
    for rows, cut in zip(groups.rows, groups.neighbours):
        width = max(last[i] for i in rows.tolist())
        assert cut.shape == (rows.numel(), width)
        assert torch.equal(cut, nbr[rows, :width])
        assert bool((nbr[rows, width:] == m).all())  # what is cut is shadows only (row 4 keeps its inner shadow)
    assert torch.equal(torch.cat(groups.rows)[groups.inverse], torch.arange(6))
    # not worth it: full rows, too few rows for two groups, or less saved than asked
    full = torch.arange(8).view(4, 2)
    assert row_groups(full, m, min_rows=1) is None
    assert row_groups(nbr, m, min_rows=4) is None
    assert row_groups(nbr, m, max_groups=3, min_rows=2, min_saving=0.9) is None


@pytest.mark.parametrize("normalisation", ["positive_count", "valid_count", "none"])
def test_kpconv_over_row_groups_equals_the_whole_matrix(normalisation):
    q, s, nbr, gen = _ragged()
    groups = row_groups(nbr, s.shape[0], max_groups=4, min_rows=50)
    assert groups is not None and len(groups.rows) == 4
    kp = kernel_disposition(15, 0.125)
    x = torch.randn(s.shape[0], 5, generator=gen, dtype=torch.float64, requires_grad=True)
    w = torch.randn(15, 5, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    whole = kpconv(q, s, nbr, x, kp, w, 0.1, normalisation=normalisation)
    grouped = kpconv(q, s, nbr, x, kp, w, 0.1, normalisation=normalisation, groups=groups,
                     max_gather_elements=2000)  # several chunks per group
    assert (whole - grouped).abs().max() < 1e-12
    probe = torch.randn(whole.shape, generator=gen, dtype=torch.float64)
    g_whole = torch.autograd.grad((whole * probe).sum(), (x, w))
    g_grouped = torch.autograd.grad((grouped * probe).sum(), (x, w))
    for a, b in zip(g_whole, g_grouped):
        assert (a - b).abs().max() < 1e-12
    # the grouped influences are the whole matrix's, row by row and column by column
    infl = kernel_influence(q, s, nbr, kp, 0.1)
    for rows, cut, part in zip(groups.rows, groups.neighbours, kernel_influence(q, s, nbr, kp, 0.1, groups=groups)):
        assert torch.equal(part, infl[rows, :cut.shape[1]])
    with pytest.raises(ValueError, match="influence must be"):
        kpconv(q, s, nbr, x, kp, w, 0.1, groups=groups, influence=infl)


def test_kpconv_of_unit_features_matches_loop_twin():
    q, s, nbr, gen = geometry(seed=3)
    kp = kernel_disposition(15, 0.125).double()
    w = torch.randn(15, 1, 4, generator=gen, dtype=torch.float64)
    ones = torch.ones(s.shape[0], 1, dtype=torch.float64)
    for normalisation in ("positive_count", "valid_count", "none"):
        got = kpconv(q, s, nbr, ones, kp, w, 0.1, normalisation=normalisation)
        assert (got - slow_kpconv(q, s, nbr, ones, kp, w, 0.1, normalisation)).abs().max() < 1e-12
    # the weights still get their gradient
    w.requires_grad_(True)
    (kpconv(q, s, nbr, ones, kp, w, 0.1) ** 2).sum().backward()
    assert w.grad is not None and w.grad.abs().sum() > 0


def test_kpconv_module_cache_groups_rows_with_the_same_output():
    gen = torch.Generator().manual_seed(2)
    s = torch.rand(3000, 3, generator=gen, dtype=torch.float64) ** 3  # dense near the origin, sparse far out
    q = s
    nbr = radius_neighbours(q, s, torch.tensor([3000]), torch.tensor([3000]), 0.125, 40, "float64")
    conv = KPConv(4, 6, 0.125, 0.1, _cfg()).double()
    x = torch.randn(s.shape[0], 4, generator=gen, dtype=torch.float64)
    cache: dict = {}
    got = conv(q, s, nbr, x, cache)
    groups = cache[("row_groups", id(nbr), s.shape[0])]
    assert groups is not None and len(groups.rows) >= 2  # 3000 rows, 78 % full
    assert (got - conv(q, s, nbr, x)).abs().max() < 1e-12
