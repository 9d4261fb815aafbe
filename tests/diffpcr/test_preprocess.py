"""Preprocessing against brute-force twins: grid barycentres and membership, radius neighbours with the shadow
index and truncation, pools, upsamples, the batch pyramid, neighbour-limit calibration, and the real moose pair."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from diffpcr.config import BackboneConfig
from diffpcr.preprocess import (
    KPBatch,
    batch_grid_subsample,
    build_batch,
    calibrate_neighbour_limits,
    calibration_histogram_size,
    cap_indices,
    grid_cap_indices,
    grid_cap_size,
    grid_pick_indices,
    grid_subsample,
    radius_neighbours,
)

# ------------------------------------------------------------------------------------------------------------
# slow twins


def slow_grid(points: np.ndarray, dl: float, arithmetic: str):
    """Per-point loop: voxel key of each point, barycentre per voxel (float64 sums); voxels in sorted key order."""
    n = points.shape[0]
    if arithmetic == "float32":
        f = np.float32
        step, inv = f(dl), f(1.0) / f(dl)
        origin = [np.floor(f(min(f(points[i, a]) for i in range(n))) * inv) * step for a in range(3)]
        keys = [tuple(int(np.floor((f(points[i, a]) - origin[a]) / step)) for a in range(3)) for i in range(n)]
    else:
        origin = [math.floor(min(float(points[i, a]) for i in range(n)) / dl) * dl for a in range(3)]
        keys = [tuple(math.floor((float(points[i, a]) - origin[a]) / dl) for a in range(3)) for i in range(n)]
    voxels = sorted(set(keys))
    slot = {key: v for v, key in enumerate(voxels)}
    sums = np.zeros((len(voxels), 3))
    counts = np.zeros(len(voxels))
    inverse = np.empty(n, dtype=np.int64)
    for i, key in enumerate(keys):
        inverse[i] = slot[key]
        sums[slot[key]] += points[i].astype(np.float64)
        counts[slot[key]] += 1
    return sums / counts[:, None], inverse, keys, origin


def slow_neighbours(queries, supports, q_lengths, s_lengths, radius, limit, arithmetic):
    """Dense distances per cloud, a Python sort per row, global indices, shadow = total supports, cut at limit."""
    f = np.float32 if arithmetic == "float32" else np.float64
    total = supports.shape[0]
    rows, qs, ss = [], 0, 0
    for nq, ns in zip(q_lengths, s_lengths):
        q = queries[qs:qs + nq].astype(f)
        s = supports[ss:ss + ns].astype(f)
        r2 = f(radius) * f(radius)
        for i in range(nq):
            found = []
            for j in range(ns):
                dx, dy, dz = s[j, 0] - q[i, 0], s[j, 1] - q[i, 1], s[j, 2] - q[i, 2]
                d2 = (dx * dx + dy * dy) + dz * dz
                if d2 < r2:
                    found.append((float(d2), j + ss))
            found.sort()  # by distance, ties by index
            rows.append([j for _, j in found])
        qs += nq
        ss += ns
    width = max(1, max(len(r) for r in rows)) if limit is None else limit
    out = np.full((len(rows), width), total, dtype=np.int64)
    for i, row in enumerate(rows):
        row = row[:width]
        out[i, :len(row)] = row
    return out


def random_clouds(seed: int, sizes, scale=0.3):
    gen = torch.Generator().manual_seed(seed)
    clouds = []
    for n in sizes:
        # points near a bumpy sphere: surface-like density, like the 4DMatch objects
        d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
        d = d / d.norm(dim=1, keepdim=True)
        r = scale * (1 + 0.2 * torch.rand(n, 1, generator=gen, dtype=torch.float64))
        clouds.append((d * r + 0.1 * torch.randn(1, 3, generator=gen, dtype=torch.float64)).float())
    return clouds


def small_cfg(**kw) -> BackboneConfig:
    base = dict(first_subsampling_dl=0.03, num_levels=4, coarse_level=2)
    base.update(kw)
    return BackboneConfig(**base)


# ------------------------------------------------------------------------------------------------------------
# grid subsampling


@pytest.mark.parametrize("arithmetic", ["float64", "float32"])
def test_grid_matches_slow_twin(arithmetic):
    (cloud,) = random_clouds(0, [300])
    fast = grid_subsample(cloud, 0.05, arithmetic)
    bary, inverse, keys, origin = slow_grid(cloud.numpy(), 0.05, arithmetic)
    assert fast.points.shape == (bary.shape[0], 3) and fast.points.dtype == cloud.dtype
    assert torch.equal(fast.inverse, torch.from_numpy(inverse))
    err = (fast.points.double() - torch.from_numpy(bary).float().double()).abs().max().item()
    assert err == 0.0, f"barycentres differ by {err}"
    # membership: every point lies in its voxel [o + k·dl, o + (k+1)·dl) (float64 lattice)
    if arithmetic == "float64":
        p = cloud.numpy().astype(np.float64)
        k = np.array(keys, dtype=np.float64)
        lo = np.array(origin) + k * 0.05
        assert np.all(p >= lo - 1e-12) and np.all(p < lo + 0.05 + 1e-12)


def test_grid_float32_keys_follow_reference_on_quantised_faces():
    # Millimetre-quantised coordinates (as back-projected depth): many points sit exactly on voxel faces, where
    # float32 and float64 keys disagree; the float32 path must follow float32 arithmetic point by point.
    gen = torch.Generator().manual_seed(3)
    cloud = (torch.randint(0, 400, (400, 3), generator=gen).double() * 0.001 + 2.716).float()
    fast32 = grid_subsample(cloud, 0.04, "float32")
    _, inverse32, keys32, _ = slow_grid(cloud.numpy(), 0.04, "float32")
    assert torch.equal(fast32.inverse, torch.from_numpy(inverse32))
    _, _, keys64, _ = slow_grid(cloud.numpy(), 0.04, "float64")
    assert keys32 != keys64, "test data no longer exercises the float32/float64 difference"


def test_grid_output_dtype_device_and_errors():
    cloud = torch.rand(50, 3, dtype=torch.float64)
    out = grid_subsample(cloud, 0.2)
    assert out.points.dtype == torch.float64 and out.inverse.dtype == torch.long
    assert torch.allclose(out.points[out.inverse].sub(cloud).abs().max(), torch.zeros((), dtype=torch.float64),
                          atol=0.2 * math.sqrt(3))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        grid_subsample(torch.rand(5, 2), 0.1)
    with pytest.raises(ValueError, match="at least one point"):
        grid_subsample(torch.rand(0, 3), 0.1)
    with pytest.raises(ValueError, match="dl > 0"):
        grid_subsample(torch.rand(4, 3), 0.0)
    with pytest.raises(ValueError, match="grid_arithmetic"):
        grid_subsample(torch.rand(4, 3), 0.1, "float16")


def test_lattices_nest_only_barycentres_differ():
    # Level-2 membership of the hierarchical grid equals a direct 4·dl grid (float64, generic points).
    (cloud,) = random_clouds(4, [400])
    level1 = grid_subsample(cloud.double(), 0.02, "float64")
    level2 = grid_subsample(level1.points, 0.04, "float64")
    direct = grid_subsample(cloud.double(), 0.04, "float64")
    assert level2.points.shape == direct.points.shape
    assert torch.equal(level2.inverse[level1.inverse], direct.inverse)
    assert (level2.points - direct.points).abs().max() > 1e-6  # means of means are not means


def test_batch_grid_subsample_is_per_cloud():
    clouds = random_clouds(5, [120, 80, 60])
    stacked = torch.cat(clouds)
    lengths = torch.tensor([120, 80, 60])
    pts, lens = batch_grid_subsample(stacked, lengths, 0.06)
    expected = [grid_subsample(c, 0.06).points for c in clouds]
    assert lens.tolist() == [e.shape[0] for e in expected]
    assert torch.equal(pts, torch.cat(expected))
    with pytest.raises(ValueError, match="sum to"):
        batch_grid_subsample(stacked, torch.tensor([100, 80, 60]), 0.06)


# ------------------------------------------------------------------------------------------------------------
# radius neighbours


@pytest.mark.parametrize("arithmetic", ["float64", "float32"])
@pytest.mark.parametrize("limit", [None, 4])
def test_radius_neighbours_match_slow_twin(arithmetic, limit):
    qs = random_clouds(6, [70, 50])
    ss = random_clouds(7, [90, 40])
    queries, supports = torch.cat(qs), torch.cat(ss)
    ql, sl = [70, 50], [90, 40]
    fast = radius_neighbours(queries, supports, torch.tensor(ql), torch.tensor(sl), 0.12, limit, arithmetic)
    slow = slow_neighbours(queries.numpy(), supports.numpy(), ql, sl, 0.12, limit, arithmetic)
    assert fast.dtype == torch.long
    assert fast.shape == slow.shape, (fast.shape, slow.shape)
    assert torch.equal(fast, torch.from_numpy(slow))
    if limit is not None:
        full = slow_neighbours(queries.numpy(), supports.numpy(), ql, sl, 0.12, None, arithmetic)
        assert full.shape[1] > limit  # truncation really happens: the nearest `limit` are kept
    # indices stay inside their own cloud (or are the shadow)
    real = fast < supports.shape[0]
    assert torch.all(fast[:70][real[:70]] < 90) and torch.all(fast[70:][real[70:]] >= 90)


def test_kdtree_with_upper_bound_reproduces_neighbours():
    (cloud,) = random_clouds(8, [200])
    k = 6
    fast = radius_neighbours(cloud, cloud, torch.tensor([200]), torch.tensor([200]), 0.1, k, "float64")
    _, idx = cKDTree(cloud.double().numpy()).query(cloud.double().numpy(), k=k, distance_upper_bound=0.1)
    assert fast.shape[1] == k
    assert torch.equal(fast, torch.from_numpy(idx.astype(np.int64)))  # missing = n = the shadow index


def test_radius_neighbours_width_and_errors():
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [5.0, 0.0, 0.0]])
    nbr = radius_neighbours(pts, pts, torch.tensor([3]), torch.tensor([3]), 0.1)
    assert nbr.tolist() == [[0, 1], [1, 0], [2, 3]]  # no limit: width = largest count; shadow index 3
    nbr = radius_neighbours(pts, pts, torch.tensor([3]), torch.tensor([3]), 0.1, 4)
    assert nbr.tolist() == [[0, 1, 3, 3], [1, 0, 3, 3], [2, 3, 3, 3]]  # a limit fixes the width
    with pytest.raises(ValueError, match="lengths"):
        radius_neighbours(pts, pts, torch.tensor([2]), torch.tensor([3]), 0.1)
    with pytest.raises(ValueError, match="limit"):
        radius_neighbours(pts, pts, torch.tensor([3]), torch.tensor([3]), 0.1, 0)


# ------------------------------------------------------------------------------------------------------------
# the batch pyramid


def test_build_batch_pyramid_matches_slow_twins():
    srcs = random_clouds(10, [150, 110])
    tgts = random_clouds(11, [130, 90])
    cfg = small_cfg(neighbour_limits=[12, 10, 9, 8])
    batch = build_batch(srcs, tgts, cfg)
    assert isinstance(batch, KPBatch) and batch.batch_size == 2 and batch.num_levels == 4
    assert len(batch.pools) == len(batch.upsamples) == 3
    # stacking order src0, tgt0, src1, tgt1
    assert torch.equal(batch.points[0], torch.cat([srcs[0], tgts[0], srcs[1], tgts[1]]))
    assert batch.lengths[0].tolist() == [150, 130, 110, 90]
    assert torch.equal(batch.features, torch.ones(480, 1))
    arith = cfg.grid_arithmetic
    for level in range(4):
        dl = cfg.first_subsampling_dl * 2**level
        r = cfg.conv_radius * dl
        k = cfg.neighbour_limits[level]
        pts, lens = batch.points[level].numpy(), batch.lengths[level].tolist()
        assert sum(lens) == pts.shape[0]
        nbr = slow_neighbours(pts, pts, lens, lens, r, k, arith)
        assert torch.equal(batch.neighbours[level], torch.from_numpy(nbr)), f"conv neighbours, level {level}"
        if level == 3:
            continue
        nxt, nxt_lens = batch.points[level + 1].numpy(), batch.lengths[level + 1].tolist()
        # level l+1 = per-cloud grid of level l at 2·dl
        start = 0
        expected = []
        for count in lens:
            expected.append(slow_grid(pts[start:start + count], 2 * dl, arith)[0])
            start += count
        assert nxt_lens == [e.shape[0] for e in expected]
        assert np.array_equal(nxt, np.concatenate(expected).astype(np.float32)), f"pooled points, level {level}"
        pool = slow_neighbours(nxt, pts, nxt_lens, lens, r, k, arith)
        up = slow_neighbours(pts, nxt, lens, nxt_lens, 2 * r, k, arith)
        assert torch.equal(batch.pools[level], torch.from_numpy(pool)), f"pools, level {level}"
        assert torch.equal(batch.upsamples[level], torch.from_numpy(up)), f"upsamples, level {level}"
        # shadow conventions: pools point into level l (shadow N_l), upsamples into level l+1 (shadow N_{l+1})
        assert batch.pools[level].max() <= pts.shape[0] and batch.upsamples[level].max() <= nxt.shape[0]


def test_build_batch_subsample_input_and_dtype():
    srcs = random_clouds(12, [200])
    tgts = random_clouds(13, [180])
    cfg = small_cfg(subsample_input=True)
    batch = build_batch([s.double() for s in srcs], [t.double() for t in tgts], cfg)
    assert batch.points[0].dtype == torch.float64 and batch.features.dtype == torch.float64
    assert torch.equal(batch.points[0][:batch.lengths[0][0]], grid_subsample(srcs[0].double(), 0.03).points)
    moved = batch.to("cpu")
    assert torch.equal(moved.points[2], batch.points[2])


def test_build_batch_rejects_bad_input():
    cfg = small_cfg()
    good = torch.rand(20, 3)
    with pytest.raises(ValueError, match="B >= 1"):
        build_batch([good], [], cfg)
    with pytest.raises(ValueError, match=r"tgt_list\[0\].*\(N, 3\)"):
        build_batch([good], [torch.rand(20, 4)], cfg)
    with pytest.raises(ValueError, match="empty"):
        build_batch([good], [torch.rand(0, 3)], cfg)
    with pytest.raises(ValueError, match="neighbour_limits"):
        build_batch([good], [good], small_cfg(neighbour_limits=[5, 5]))


# ------------------------------------------------------------------------------------------------------------
# calibration


def test_calibration_matches_slow_histogram_and_stops_early():
    cfg = small_cfg(calibration_min_samples=300)
    samples = [tuple(random_clouds(20 + i, [160, 140])) for i in range(6)]
    consumed = []

    def stream():
        for i, s in enumerate(samples):
            consumed.append(i)
            yield s

    limits = calibrate_neighbour_limits(stream(), cfg)
    hist_n = calibration_histogram_size(cfg)
    assert hist_n == 905
    # slow twin: conv-neighbourhood sizes per level, sample by sample, same stopping rule
    hists = np.zeros((4, hist_n))
    for sample in samples:
        batch = build_batch([sample[0]], [sample[1]], cfg)
        for level in range(4):
            pts, lens = batch.points[level].numpy(), batch.lengths[level].tolist()
            r = cfg.conv_radius * cfg.first_subsampling_dl * 2**level
            nbr = slow_neighbours(pts, pts, lens, lens, r, None, cfg.grid_arithmetic)
            for size in (nbr < pts.shape[0]).sum(axis=1):
                if size < hist_n:
                    hists[level, size] += 1
        if hists.sum(axis=1).min() > cfg.calibration_min_samples:
            break
    expected = []
    for level in range(4):
        total = hists[level].sum()
        s = next(s for s in range(hist_n) if hists[level, :s + 1].sum() >= 0.8 * total)
        expected.append(s)
    assert limits == expected
    assert len(consumed) < len(samples)  # stopped once every level had > 300 neighbourhoods
    with pytest.raises(ValueError, match="at least one sample"):
        calibrate_neighbour_limits([], cfg)


def test_cap_indices():
    gen = torch.Generator().manual_seed(0)
    idx = cap_indices(100, 30, gen)
    assert idx.shape == (30,) and idx.unique().numel() == 30 and torch.all(idx[1:] > idx[:-1])
    assert torch.equal(cap_indices(20, 30), torch.arange(20))


def slow_grid_pick(points: np.ndarray, size: float) -> list:
    """Per-point loop: voxel floor((p - min corner) / size) of each point; from every voxel the member nearest the
    voxel's centre (ties: the lowest x, then y, then z); ascending indices."""
    corner = points.min(axis=0)
    members: dict = {}
    for i, p in enumerate(points):
        members.setdefault(tuple(int(math.floor(c)) for c in (p - corner) / size), []).append(i)
    picked = []
    for key, idx in members.items():
        centre = corner + (np.array(key) + 0.5) * size
        picked.append(min(idx, key=lambda i: (float(((points[i] - centre) ** 2).sum()), *points[i])))
    return sorted(picked)


def test_grid_cap_indices_against_a_slow_twin():
    rng = np.random.default_rng(3)
    # a bumpy sheet, denser on one side: what a depth scan looks like
    uv = rng.random((3000, 2)) ** np.array([1.0, 2.0])
    points = np.c_[uv, 0.1 * np.sin(6 * uv[:, 0])].astype(np.float32)
    cap = 400
    idx = grid_cap_indices(torch.from_numpy(points), cap)
    assert idx.dtype == torch.long and torch.all(idx[1:] > idx[:-1]) and 0.8 * cap <= len(idx) <= cap
    p64 = points.astype(np.float64)
    size = grid_cap_size(p64, cap)
    assert idx.tolist() == slow_grid_pick(p64, size)
    count = lambda s: len({tuple(k) for k in np.floor((p64 - p64.min(0)) / s).astype(int)})  # noqa: E731
    # within the cap, and not much coarser than needed (the count is not monotone in the size: voxels shift with it)
    assert count(size) <= cap < count(size / 1.2)
    for s in (0.03, 0.1):
        assert grid_pick_indices(p64, s).tolist() == slow_grid_pick(p64, s)
    # the order of the points does not matter
    again = grid_cap_indices(np.ascontiguousarray(points[::-1]), cap)
    assert sorted((len(points) - 1 - again).tolist()) == idx.tolist()
    assert torch.equal(grid_cap_indices(points, 5000), torch.arange(3000))
    # exact ties (two members mirrored about their voxel's centre) go to the lower x, whatever the order
    tied = np.array([[0.25, 0.5, 0.5], [0.75, 0.5, 0.5], [1.5, 0.5, 0.5], [0.0, 0.0, 0.0], [2.0, 1.0, 1.0]])
    assert grid_pick_indices(tied, 1.0).tolist() == [0, 2, 4] == slow_grid_pick(tied, 1.0)
    assert grid_pick_indices(tied[[1, 0, 2, 3, 4]], 1.0).tolist() == [1, 2, 4]
    assert torch.equal(grid_cap_indices(np.ones((10, 3)), 4), torch.zeros(1, dtype=torch.long))
    with pytest.raises(ValueError, match="max_points"):
        grid_cap_indices(points, 0)


def test_grid_cap_spreads_evenly_where_a_random_cap_follows_the_density():
    rng = np.random.default_rng(4)
    dense = rng.random((9000, 3)) * np.array([0.5, 1.0, 0.0])  # left half: 9x the density of the right half
    sparse = rng.random((1000, 3)) * np.array([0.5, 1.0, 0.0]) + np.array([0.5, 0.0, 0.0])
    points = torch.from_numpy(np.r_[dense, sparse])
    grid = points[grid_cap_indices(points, 500)]
    rand = points[cap_indices(len(points), 500, torch.Generator().manual_seed(0))]
    right = lambda p: float((p[:, 0] >= 0.5).float().mean())  # noqa: E731
    assert 0.4 < right(grid) < 0.6 and right(rand) < 0.2


# ------------------------------------------------------------------------------------------------------------
# real data: Lepard's own coarse nodes of the moose 4DMatch pair


def test_moose_coarse_nodes_equal_lepard_export(testdata):
    data = np.load(testdata / "moose_4dmatch_depth" / "landmark" / "moose_match_pred.npz")
    src, tgt = torch.from_numpy(data["s_pcd_raw"]), torch.from_numpy(data["t_pcd_raw"])
    lengths = torch.tensor([src.shape[0], tgt.shape[0]])
    counts = {}
    for arithmetic in ("float32", "float64"):
        pts, lens = torch.cat([src, tgt]), lengths
        for level in (1, 2):  # 0.02 m then 0.04 m, hierarchically, as the reference collate
            pts, lens = batch_grid_subsample(pts, lens, 0.01 * 2**level, arithmetic)
        counts[arithmetic] = lens.tolist()
        if arithmetic == "float32":
            for ref, ours in zip((data["src_pcd"][0], data["tgt_pcd"][0]), pts.split(lens.tolist())):
                dist, idx = cKDTree(ours.numpy()).query(ref)
                assert np.unique(idx).size == ref.shape[0]  # a bijection between the node sets
                assert dist.max() < 1e-5, f"coarse nodes differ from Lepard's by up to {dist.max()} m"
    assert counts["float32"] == [2040, 2022]  # = Lepard's src_pcd (1, 2040, 3) and tgt_pcd (1, 2022, 3)
    assert counts["float64"] != counts["float32"]  # points on voxel faces: why float32 keys are the default
