"""KPConv preprocessing without compiled extensions: grid subsampling, radius neighbours, batch pyramid.

Facts reproduced (docs/DIFFPCR.md §R2, "reproduce exactly"):

- **Grid subsampling**, per cloud: origin o = floor(min(p)/dl)·dl per axis, voxel key floor((p − o)/dl), output
  the barycentre of each voxel's members. In ``grid_arithmetic = "float32"`` the origin and the keys are computed
  exactly as the reference C++ does (float coordinates, o = floor(min · (1/dl)) · dl, key = floor((p − o)/dl)),
  which matters on 4DMatch clouds back-projected from millimetre depth: many points lie exactly on voxel faces
  (the real moose pair gives 2040 coarse nodes in float32 arithmetic, as Lepard's export, but 2059 in float64).
  Barycentres are accumulated in float64 (§R2 recommendation; the C++ sums in float32). Voxels come
  out in ascending key order (x, then y, then z) — the reference order is a hash order, i.e. arbitrary.
- **Level l + 1** is the grid subsampling of level l's (stored, input-dtype) barycentres at dl_{l+1} = 2·dl_l,
  as in the reference collate; the lattices nest, so memberships equal a direct grid of the raw points up to
  points on voxel faces, and only the barycentres differ.
- **Radius neighbours**, per batch element: every support with d < r (strict, as nanoflann's radius search),
  sorted by distance, indices global in the stacked support array; empty slots hold the **shadow index** = the
  total number of stacked supports; columns cut to the level limit K_l (nearest kept). A k-d tree query with
  k = K_l and an upper distance bound gives the same sets (missing = n); it runs here in float64 with a bound
  inflated by 1e-6 relative, then the distances are recomputed in the configured arithmetic and cut at
  d² < r² (float32: the reference's float r²). Equal distances (frequent: the barycentre of two points is
  equidistant from both) are ordered by ascending index, where the reference's order is unspecified.
- **Matrix width**: exactly K_l columns when a limit is set (the k-d tree convention above). The reference's C++
  makes the matrix as wide as the largest count in the batch and then cuts it to K_l, which is the same K_l as
  soon as one neighbourhood in the batch reaches K_l — always with calibrated limits (20 % of neighbourhoods
  exceed K_l) — but on small or sparse batches it would make the zero shadow row enter the max-pool of rows that
  are full, i.e. make a cloud's features depend on the other clouds of its batch. Without a limit the width is the
  largest count in the batch.
- Per level l with r_l = conv_radius · dl_l: conv neighbours (level l vs level l, r_l), pools (level l + 1 vs
  level l, r_l), upsamples (level l vs level l + 1, 2 r_l; only the first column is used); r doubles per level.
- **Neighbour-limit calibration** (reference ``calibrate_neighbors``): histogram of conv-neighbourhood sizes per
  level with ceil(4/3·π·(deform_radius + 1)³) = 905 bins (sizes ≥ 905 dropped), samples read one at a time until
  every level has counted > 2000 neighbourhoods, K_l = the smallest size covering keep_ratio = 0.8 of them.
  The result belongs in ``BackboneConfig.neighbour_limits`` (stored, never recomputed at test time).

Everything here is numpy/scipy on the CPU (a data-loader job); ``build_batch`` returns tensors on the device and
in the dtype of its input points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Iterable, NamedTuple, Sequence

import numpy as np
import torch

from .config import BackboneConfig

__all__ = [
    "GridSubsampling",
    "KPBatch",
    "grid_subsample",
    "batch_grid_subsample",
    "radius_neighbours",
    "build_batch",
    "calibrate_neighbour_limits",
    "calibration_histogram_size",
    "cap_indices",
    "grid_cap_indices",
    "grid_cap_size",
    "grid_pick_indices",
    "CAP_RULES",
    "level_grid_sizes",
    "used_upsample_levels",
    "CloudTopology",
    "cloud_topology",
    "assemble_batch",
]

_ARITHMETIC = {"float32": np.float32, "float64": np.float64}
# The k-d tree runs in float64; its bound is widened by this relative margin so that every support the
# configured arithmetic accepts (d² < r² in float32, say) is among the candidates before the exact cut.
_TREE_BOUND_MARGIN = 1e-6
# Candidates fetched beyond the neighbour limit, so that ties at the cut are resolved by index.
_TIE_SPARE = 8


class GridSubsampling(NamedTuple):
    """points: (V, 3) voxel barycentres (input dtype and device); inverse: (N,) int64 voxel of each input point."""

    points: torch.Tensor
    inverse: torch.Tensor


@dataclass
class KPBatch:
    """The stacked multi-level input of the KPConv backbone for B pairs.

    Clouds are stacked src0, tgt0, src1, tgt1, ... at every level (2B clouds). L = ``num_levels``.

    Fields:
        points: L tensors (N_l, 3), the stacked points of level l (level 0 = input or its dl_0 grid).
        neighbours: L tensors (N_l, K) int64 into ``points[l]``; shadow index N_l; rows sorted by distance.
        pools: L − 1 tensors (N_{l+1}, K) int64 into ``points[l]`` (radius r_l); shadow N_l.
        upsamples: L − 1 tensors (N_l, K) int64 into ``points[l+1]`` (radius 2 r_l); shadow N_{l+1}.
        lengths: L tensors (2B,) int64, the per-cloud point counts of each level, in stacking order.
        features: (N_0, 1) input features, constant 1 (§R1).
        src_input / tgt_input: the B source / target input clouds as given to ``build_batch``.
    """

    points: list[torch.Tensor]
    neighbours: list[torch.Tensor]
    pools: list[torch.Tensor]
    upsamples: list[torch.Tensor]
    lengths: list[torch.Tensor]
    features: torch.Tensor
    src_input: list[torch.Tensor]
    tgt_input: list[torch.Tensor]

    @property
    def batch_size(self) -> int:
        return len(self.src_input)

    @property
    def num_levels(self) -> int:
        return len(self.points)

    def to(self, device: torch.device | str) -> "KPBatch":
        """A copy with every tensor on ``device``."""
        def move(value):
            if isinstance(value, torch.Tensor):
                return value.to(device)
            return [v.to(device) for v in value]

        return KPBatch(**{f.name: move(getattr(self, f.name)) for f in fields(self)})


def level_grid_sizes(cfg: BackboneConfig) -> list[float]:
    """dl_l = first_subsampling_dl · 2^l for l = 0 .. num_levels − 1, in metres."""
    return [cfg.first_subsampling_dl * 2.0**level for level in range(cfg.num_levels)]


def calibration_histogram_size(cfg: BackboneConfig) -> int:
    """ceil(4/3 · π · (deform_radius + 1)³): 905 for the reference deform_radius = 5."""
    return int(math.ceil(4.0 / 3.0 * math.pi * (cfg.deform_radius + 1.0) ** 3))


def cap_indices(num_points: int, max_points: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices of a random subset of at most ``max_points`` of ``num_points`` points (reference loader cap).

    Returns (min(num_points, max_points),) int64, ascending; all indices when no cap is needed. Apply the same
    indices to every per-point array (points, s2t_flow, ...).
    """
    if num_points <= max_points:
        return torch.arange(num_points)
    return torch.randperm(num_points, generator=generator)[:max_points].sort().values


CAP_RULES = ("random", "grid")
"""How a cloud above the cap is cut: ``random`` (:func:`cap_indices`, the reference loader's seeded random subset,
what training sees) or ``grid`` (:func:`grid_cap_indices`, an even spread that does not depend on any seed)."""


def _voxel_keys_at_corner(points: np.ndarray, size: float) -> np.ndarray:
    """(N, 3) int64 keys floor((p − min corner) / size), all >= 0."""
    return np.floor((points - points.min(axis=0)) / size).astype(np.int64)


def _linear_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 row-major index of non-negative (N, 3) voxel keys in their bounding box: ascending (x, y, z) order."""
    extent = keys.max(axis=0) + 1
    return (keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2]


def grid_cap_size(points: np.ndarray, max_points: int, tolerance: float = 1.01) -> float:
    """A voxel size whose grid (origin at the minimum corner) has at most ``max_points`` occupied voxels, with a
    size ``tolerance`` x finer that has more: from a surface's guess (extent / sqrt(cap)), a bracket by doubling or
    halving, then bisection in log-size.

    The count is not strictly monotone in the size; the search keeps the bracket count(small) > cap >= count(large)
    and returns ``large``. ``points``: (N, 3) float64 with N > max_points and a non-zero extent."""
    span = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))

    def count(size: float) -> int:  # occupied voxels: one sort, no inverse
        linear = np.sort(_linear_keys(_voxel_keys_at_corner(points, size)))
        return 1 + int(np.count_nonzero(linear[1:] != linear[:-1]))

    large = small = span / math.sqrt(max_points)
    while count(large) > max_points:
        small, large = large, large * 2.0
    if small == large:
        while count(small) <= max_points:
            large, small = small, small / 2.0
    while large / small > tolerance:
        middle = math.sqrt(small * large)
        if count(middle) > max_points:
            small = middle
        else:
            large = middle
    return large


def grid_pick_indices(points: np.ndarray, size: float) -> np.ndarray:
    """From every occupied voxel of the grid of ``size`` (origin at the minimum corner), the member nearest the
    voxel's centre (ties: the lowest x, then y, then z): (V,) int64 ascending. ``points``: (N, 3) float64.

    The centre of the cube, not the members' barycentre: a barycentre is equidistant from two members (the
    frequent two-point voxel), and its rounding depends on the summation order, so the pick would depend on the
    order of the points; the cube's centre does not."""
    keys = _voxel_keys_at_corner(points, size)
    uniq, inverse = np.unique(_linear_keys(keys), return_inverse=True)
    inverse, occupied = inverse.reshape(-1), int(uniq.size)
    d2 = ((points - (points.min(axis=0) + (keys + 0.5) * size)) ** 2).sum(axis=1)
    nearest = _group_min(inverse, d2, occupied)
    candidates = np.flatnonzero(d2 == nearest[inverse])  # one per voxel but for exact ties
    order = np.lexsort((points[candidates, 2], points[candidates, 1], points[candidates, 0], inverse[candidates]))
    voxels = inverse[candidates[order]]
    first = candidates[order][np.r_[True, voxels[1:] != voxels[:-1]]]
    return np.sort(first)


def _group_min(groups: np.ndarray, values: np.ndarray, num_groups: int) -> np.ndarray:
    """(num_groups,) min of ``values`` per group (+inf for an empty one): ``np.minimum.at`` by one sort, 10x faster."""
    out = np.full(num_groups, np.inf)
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    out[sorted_groups[starts]] = np.minimum.reduceat(values[order], starts)
    return out


def grid_cap_indices(points: torch.Tensor | np.ndarray, max_points: int) -> torch.Tensor:
    """Indices of a spatially even subset of at most ``max_points`` points, independent of any seed.

    The points are binned on the finest cubic grid (origin at the cloud's minimum corner) with at most
    ``max_points`` occupied voxels (:func:`grid_cap_size`, to 1 %), and every occupied voxel keeps the member
    nearest its centre (:func:`grid_pick_indices`). Unlike a random subset, two runs with different seeds,
    or the same surface sampled far more densely, give the same coverage, and dense parts of a scan do not take
    the cap's points from sparse ones.

    Args:
        points: (N, 3) float (any device; read on the CPU).
        max_points: the cap (>= 1).

    Returns:
        (min(N, V),) int64 ascending, V <= max_points the occupied voxels; ``arange(N)`` when N <= max_points.
    """
    num = int(points.shape[0])
    if int(max_points) < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    if num <= max_points:
        return torch.arange(num)
    p = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    p = p.astype(np.float64, copy=False)
    if not np.ptp(p, axis=0).any():
        return torch.zeros(1, dtype=torch.long)  # every point at one place
    return torch.from_numpy(grid_pick_indices(p, grid_cap_size(p, int(max_points))))


# ---------------------------------------------------------------------------------------------------------------
# numpy cores


def _check_arithmetic(arithmetic: str) -> type:
    if arithmetic not in _ARITHMETIC:
        raise ValueError(f"grid_arithmetic must be 'float32' or 'float64', got {arithmetic!r}")
    return _ARITHMETIC[arithmetic]


def _voxel_keys(points: np.ndarray, dl: float, arithmetic: str) -> np.ndarray:
    """(N, 3) int64 voxel keys floor((p − o)/dl) with o = floor(min p / dl)·dl, in the given arithmetic."""
    dtype = _check_arithmetic(arithmetic)
    p = points.astype(dtype, copy=False)
    step = dtype(dl)
    if dtype is np.float32:
        # The reference C++ (grid_subsampling.cpp): originCorner = floor(minCorner * (1/sampleDl)) * sampleDl
        # and iX = floor((p.x - originCorner.x) / sampleDl), all in float.
        origin = np.floor(p.min(axis=0) * (dtype(1.0) / step)) * step
    else:
        origin = np.floor(p.min(axis=0) / step) * step
    return np.floor((p - origin) / step).astype(np.int64)


def _grid_core(points: np.ndarray, dl: float, arithmetic: str) -> tuple[np.ndarray, np.ndarray]:
    """Barycentres (V, 3) float64 and inverse (N,) int64 of one cloud; voxels in ascending (x, y, z) key order."""
    keys = _voxel_keys(points, dl, arithmetic)
    keys -= keys.min(axis=0)  # non-negative even if rounding put a point just below the origin
    _, inverse, counts = np.unique(_linear_keys(keys), return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    p64 = points.astype(np.float64, copy=False)
    sums = np.stack([np.bincount(inverse, weights=p64[:, a], minlength=counts.size) for a in range(3)], axis=1)
    return sums / counts[:, None], inverse.astype(np.int64)


_INF32_BITS = np.float32(np.inf).view(np.uint32)


def _sort_by_distance_then_index(sq: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row of ``local`` ordered by (``sq``, ``local``) ascending, and which entries are finite (kept).

    ``sq`` holds non-negative squared distances with +inf for the entries to drop. In float32 one sort of
    uint64 keys (the float's bit pattern, monotone for non-negative floats, above the 32-bit index) gives the
    order of ``np.lexsort((local, sq))`` at a fraction of its cost (and without two gathers); float64 distances
    do not fit beside an index in 64 bits and take the lexsort.
    """
    if sq.dtype == np.float32 and (local.size == 0 or int(local.max()) < 2**32):
        key = (sq.view(np.uint32).astype(np.uint64) << np.uint64(32)) | local.astype(np.uint64)
        key.sort(axis=1)
        keep = (key >> np.uint64(32)).astype(np.uint32) != _INF32_BITS
        return (key & np.uint64(0xFFFFFFFF)).astype(np.int64), keep
    order = np.lexsort((local, sq), axis=1)
    return np.take_along_axis(local, order, axis=1), np.isfinite(np.take_along_axis(sq, order, axis=1))


def _neighbours_core(
    queries: np.ndarray,
    supports: np.ndarray,
    q_lengths: Sequence[int],
    s_lengths: Sequence[int],
    radius: float,
    limit: int | None,
    arithmetic: str,
) -> np.ndarray:
    """(n, W) int64 radius neighbours of stacked queries in stacked supports, per cloud (see module notes)."""
    from scipy.spatial import cKDTree

    dtype = _check_arithmetic(arithmetic)
    total_supports = supports.shape[0]
    r = dtype(radius)
    r2 = r * r
    bound = float(radius) * (1.0 + _TREE_BOUND_MARGIN)
    q_arith = queries.astype(dtype, copy=False)
    s_arith = supports.astype(dtype, copy=False)
    q64 = queries.astype(np.float64, copy=False)
    s64 = supports.astype(np.float64, copy=False)

    blocks: list[np.ndarray] = []  # (n_b, k_b) global indices, shadow = total_supports
    q_start = s_start = 0
    for nq, ns in zip(q_lengths, s_lengths):
        nq, ns = int(nq), int(ns)
        q_rows = slice(q_start, q_start + nq)
        s_rows = slice(s_start, s_start + ns)
        if nq == 0:
            blocks.append(np.zeros((0, 0), dtype=np.int64))
        elif ns == 0:
            blocks.append(np.full((nq, 0), total_supports, dtype=np.int64))
        else:
            tree = cKDTree(s64[s_rows])
            if limit is None:
                k = int(tree.query_ball_point(q64[q_rows], bound, return_length=True).max())
            else:
                # A few spare candidates, so that distance ties at the cut are ordered by index too.
                k = int(limit) + _TIE_SPARE
            k = min(k, ns)
            if k == 0:
                blocks.append(np.full((nq, 0), total_supports, dtype=np.int64))
            else:
                _, local = tree.query(q64[q_rows], k=k, distance_upper_bound=bound)
                local = np.asarray(local, dtype=np.int64).reshape(nq, k)
                found = local < ns
                safe = np.where(found, local, 0)
                # Distances in the configured arithmetic, summed x, y, z as nanoflann's L2 adaptor does.
                diff = s_arith[s_rows][safe] - q_arith[q_rows][:, None, :]
                sq = (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]) + diff[..., 2] * diff[..., 2]
                keep = found & (sq < r2)
                sq = np.where(keep, sq, np.inf)
                # Ascending distance, ties (equal in the configured arithmetic; e.g. the barycentre of two points
                # is equidistant from both) by ascending index: the reference's order of ties is unspecified.
                local, keep = _sort_by_distance_then_index(sq, local)
                block = np.where(keep, local + s_start, total_supports)
                blocks.append(block if limit is None else block[:, :int(limit)])
        q_start += nq
        s_start += ns

    if limit is not None:
        width = int(limit)  # fixed: the matrix (hence max-pooling over it) does not depend on the other clouds
    else:
        width = 0
        for block in blocks:
            if block.size:
                width = max(width, int((block < total_supports).sum(axis=1).max()))
        width = max(width, 1)  # one (shadow) column at least, so every query has a row to gather
    out = np.full((q_start, width), total_supports, dtype=np.int64)
    row = 0
    for block in blocks:
        cols = min(width, block.shape[1])
        out[row:row + block.shape[0], :cols] = block[:, :cols]
        row += block.shape[0]
    return out


# ---------------------------------------------------------------------------------------------------------------
# public functions


def _as_points(points: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(points, torch.Tensor) or points.ndim != 2 or points.shape[1] != 3:
        shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"{name} must be a (N, 3) float tensor, got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {points.dtype}")
    return points


def _numpy(points: torch.Tensor) -> np.ndarray:
    return points.detach().cpu().numpy()


def grid_subsample(points: torch.Tensor, dl: float, arithmetic: str = "float32") -> GridSubsampling:
    """Barycentres of the occupied voxels of one cloud on the grid anchored at floor(min/dl)·dl.

    Args:
        points: (N, 3) float, N ≥ 1.
        dl: voxel size (metres), > 0.
        arithmetic: "float32" (reference C++ keys) or "float64" (exact lattice).

    Returns:
        GridSubsampling(points (V, 3) in the input dtype/device, float64-accumulated barycentres in ascending
        voxel-key order; inverse (N,) int64, the voxel of each input point).
    """
    _as_points(points, "points")
    if points.shape[0] == 0:
        raise ValueError("grid_subsample needs at least one point, got (0, 3)")
    if not dl > 0:
        raise ValueError(f"grid_subsample needs dl > 0, got {dl}")
    bary, inverse = _grid_core(_numpy(points), dl, arithmetic)
    return GridSubsampling(
        torch.from_numpy(bary).to(device=points.device, dtype=points.dtype),
        torch.from_numpy(inverse).to(points.device),
    )


def batch_grid_subsample(
    points: torch.Tensor, lengths: torch.Tensor, dl: float, arithmetic: str = "float32"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid-subsample every cloud of a stacked batch separately (each with its own origin).

    Args:
        points: (N, 3) stacked clouds; lengths: (C,) int64 counts with sum N, each ≥ 1.

    Returns:
        (points (V, 3) stacked barycentres in cloud order, lengths (C,) int64), on the input device/dtype.
    """
    _as_points(points, "points")
    counts = [int(c) for c in lengths.tolist()]
    if sum(counts) != points.shape[0] or min(counts, default=1) < 1:
        raise ValueError(f"lengths {counts} must be positive and sum to the {points.shape[0]} stacked points")
    p = _numpy(points)
    out, out_lengths, start = [], [], 0
    for count in counts:
        bary, _ = _grid_core(p[start:start + count], dl, arithmetic)
        out.append(bary)
        out_lengths.append(bary.shape[0])
        start += count
    return (
        torch.from_numpy(np.concatenate(out)).to(device=points.device, dtype=points.dtype),
        torch.tensor(out_lengths, dtype=torch.long, device=points.device),
    )


def radius_neighbours(
    queries: torch.Tensor,
    supports: torch.Tensor,
    q_lengths: torch.Tensor,
    s_lengths: torch.Tensor,
    radius: float,
    limit: int | None = None,
    arithmetic: str = "float32",
) -> torch.Tensor:
    """Radius neighbours of stacked queries among the supports of the same cloud.

    Args:
        queries: (n, 3) stacked query clouds; supports: (m, 3) stacked support clouds.
        q_lengths, s_lengths: (C,) int64 per-cloud counts (same C), summing to n and m.
        radius: keep supports with distance < radius (metres).
        limit: keep at most this many (the nearest); None = all.
        arithmetic: "float32" (reference) or "float64" for the distance test.

    Returns:
        (n, W) int64 global support indices sorted by distance, padded with the shadow index m; W = limit, or
        without a limit the largest neighbour count (at least 1).
    """
    _as_points(queries, "queries")
    _as_points(supports, "supports")
    ql = [int(c) for c in q_lengths.tolist()]
    sl = [int(c) for c in s_lengths.tolist()]
    if len(ql) != len(sl) or sum(ql) != queries.shape[0] or sum(sl) != supports.shape[0]:
        raise ValueError(
            f"lengths {ql} / {sl} do not describe queries {tuple(queries.shape)} / supports {tuple(supports.shape)}"
        )
    if limit is not None and int(limit) < 1:
        raise ValueError(f"radius_neighbours limit must be >= 1 or None, got {limit}")
    idx = _neighbours_core(_numpy(queries), _numpy(supports), ql, sl, radius, limit, arithmetic)
    return torch.from_numpy(idx).to(queries.device)


def _check_limits(cfg: BackboneConfig) -> list[int | None]:
    if cfg.neighbour_limits is None:
        return [None] * cfg.num_levels
    limits = list(cfg.neighbour_limits)
    if len(limits) < cfg.num_levels or any(int(k) < 1 for k in limits[:cfg.num_levels]):
        raise ValueError(
            f"neighbour_limits must hold {cfg.num_levels} positive integers (one per level), got {limits}"
        )
    return [int(k) for k in limits[:cfg.num_levels]]


def _check_cfg(cfg: BackboneConfig) -> None:
    if cfg.num_levels < 1 or not 0 <= cfg.coarse_level < cfg.num_levels:
        raise ValueError(f"need num_levels >= 1 and 0 <= coarse_level < num_levels, got "
                         f"{cfg.num_levels} and {cfg.coarse_level}")
    if not cfg.first_subsampling_dl > 0 or not cfg.conv_radius > 0:
        raise ValueError(f"first_subsampling_dl and conv_radius must be > 0, got "
                         f"{cfg.first_subsampling_dl} and {cfg.conv_radius}")
    _check_arithmetic(cfg.grid_arithmetic)


def used_upsample_levels(cfg: BackboneConfig) -> tuple[int, ...]:
    """The levels whose ``upsamples`` the backbone reads: its coarse head upsamples from the last level down to
    ``coarse_level`` (levels coarse_level .. num_levels − 2); the finer ones are never used."""
    return tuple(range(cfg.coarse_level, cfg.num_levels - 1))


def _upsample_set(cfg: BackboneConfig, upsample_levels) -> set:
    return set(range(cfg.num_levels - 1)) if upsample_levels is None else {int(level) for level in upsample_levels}


def _build_pyramid(points: torch.Tensor, lengths: torch.Tensor, cfg: BackboneConfig,
                   limits: list[int | None], upsample_levels=None) -> tuple[list, list, list, list, list]:
    """Per-level points, neighbours, pools, upsamples and lengths of a stacked level-0 cloud set (upsamples only
    at ``upsample_levels``, None = all; the others (n_l, 0))."""
    arith = cfg.grid_arithmetic
    dls = level_grid_sizes(cfg)
    wanted = _upsample_set(cfg, upsample_levels)
    pts, nbrs, pools, ups, lens = [], [], [], [], []
    for level in range(cfg.num_levels):
        radius = cfg.conv_radius * dls[level]
        pts.append(points)
        lens.append(lengths)
        nbrs.append(radius_neighbours(points, points, lengths, lengths, radius, limits[level], arith))
        if level + 1 < cfg.num_levels:
            pooled, pooled_lengths = batch_grid_subsample(points, lengths, dls[level + 1], arith)
            pools.append(radius_neighbours(pooled, points, pooled_lengths, lengths, radius, limits[level], arith))
            if level in wanted:
                ups.append(radius_neighbours(points, pooled, lengths, pooled_lengths, 2.0 * radius, limits[level],
                                             arith))
            else:
                ups.append(torch.zeros(points.shape[0], 0, dtype=torch.long, device=points.device))
            points, lengths = pooled, pooled_lengths
    return pts, nbrs, pools, ups, lens


def build_batch(src_list: list[torch.Tensor], tgt_list: list[torch.Tensor], cfg: BackboneConfig,
                upsample_levels=None) -> KPBatch:
    """Stack B pairs (src0, tgt0, src1, tgt1, ...) and build the KPConv pyramid of ``cfg``.

    Args:
        src_list: B source clouds (N_i, 3) float, N_i ≥ 1; tgt_list: B target clouds (M_i, 3). All on one device;
            the first cloud's dtype is used for every level (float32 as in the reference).
        cfg: backbone config (grid sizes, radii, ``neighbour_limits`` K_l, ``grid_arithmetic``,
            ``subsample_input``). Inputs are not capped here: apply ``cap_indices`` beforehand.
        upsample_levels: the levels whose upsample neighbours are searched (None = every level); the others get
            an empty (N_l, 0) matrix. ``used_upsample_levels(cfg)`` are those the backbone reads: the finer
            levels' upsample search (the largest after level 0's convolution neighbours) is then skipped.

    Returns:
        KPBatch (see its fields); tensors on the input device.
    """
    if not isinstance(src_list, (list, tuple)) or not isinstance(tgt_list, (list, tuple)):
        raise ValueError("build_batch expects lists of (N, 3) tensors for src_list and tgt_list")
    if len(src_list) != len(tgt_list) or len(src_list) == 0:
        raise ValueError(f"build_batch needs B >= 1 sources and as many targets, got {len(src_list)} and "
                         f"{len(tgt_list)}")
    _check_cfg(cfg)
    limits = _check_limits(cfg)
    first = _as_points(src_list[0], "src_list[0]")
    dtype, device = first.dtype, first.device
    clouds = []
    for i, (src, tgt) in enumerate(zip(src_list, tgt_list)):
        for name, cloud in ((f"src_list[{i}]", src), (f"tgt_list[{i}]", tgt)):
            _as_points(cloud, name)
            if cloud.shape[0] == 0:
                raise ValueError(f"{name} is empty, got {tuple(cloud.shape)}")
            clouds.append(cloud.to(device=device, dtype=dtype))
    lengths = torch.tensor([c.shape[0] for c in clouds], dtype=torch.long, device=device)
    points = torch.cat(clouds)
    if cfg.subsample_input:
        points, lengths = batch_grid_subsample(points, lengths, cfg.first_subsampling_dl, cfg.grid_arithmetic)
    pts, nbrs, pools, ups, lens = _build_pyramid(points, lengths, cfg, limits, upsample_levels)
    return KPBatch(
        points=pts,
        neighbours=nbrs,
        pools=pools,
        upsamples=ups,
        lengths=lens,
        features=torch.ones(pts[0].shape[0], 1, dtype=dtype, device=device),
        src_input=list(src_list),
        tgt_input=list(tgt_list),
    )


# ---------------------------------------------------------------------------------------------------------------
# the pyramid of one cloud, kept apart from its coordinates (training's preprocessing cache)


@dataclass
class CloudTopology:
    """What ``build_batch`` computes for one cloud besides coordinates: its grid memberships and neighbour
    indices at every level, in the cloud's own indices (shadow = the level's number of supports).

    With fixed ``neighbour_limits`` every level of ``build_batch`` is computed cloud by cloud, so a batch is
    the stack of its clouds' topologies (:func:`assemble_batch`). Fields:
        lengths: points per level; num_input: points of the input cloud.
        memberships: the voxel of every point in the next grid, as ``grid_subsample(...).inverse``: input →
            level 0 first when ``subsample_input``, then level l → l + 1 for l = 0 .. L − 2.
        neighbours: L arrays (n_l, K_l) into level l; pools: L − 1 arrays (n_{l+1}, K_l) into level l;
            upsamples: L − 1 arrays (n_l, K_l) into level l + 1, or (n_l, 0) where not searched.
    Indices are stored as uint16 where the level they point into has at most 65 535 points, else int32.
    """

    lengths: tuple
    num_input: int
    memberships: list
    neighbours: list
    pools: list
    upsamples: list

    @property
    def nbytes(self) -> int:
        """Bytes of the stored arrays."""
        return sum(int(a.nbytes) for group in (self.memberships, self.neighbours, self.pools, self.upsamples)
                   for a in group)


def _compact(block: np.ndarray, num_supports: int) -> np.ndarray:
    return block.astype(np.uint16 if num_supports <= np.iinfo(np.uint16).max else np.int32)


def _as_input_dtype(bary: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """float64 barycentres rounded to the points' dtype exactly as ``batch_grid_subsample`` stores them."""
    return torch.from_numpy(bary).to(dtype).numpy()


def cloud_topology(points: torch.Tensor, cfg: BackboneConfig, upsample_levels=None) -> CloudTopology:
    """The :class:`CloudTopology` of one cloud (the same grids and neighbour searches as ``build_batch``).

    Args:
        points: (N, 3) float, N ≥ 1 (on the CPU or not; computed in numpy).
        cfg: backbone config with ``neighbour_limits`` set (without limits a matrix's width is the largest count
            in the batch, which no single cloud knows).
        upsample_levels: as ``build_batch``.
    """
    _as_points(points, "points")
    if points.shape[0] == 0:
        raise ValueError("cloud_topology needs at least one point, got (0, 3)")
    _check_cfg(cfg)
    limits = _check_limits(cfg)
    if any(k is None for k in limits):
        raise ValueError("cloud_topology needs backbone.neighbour_limits (calibrate them first)")
    arith, dtype = cfg.grid_arithmetic, points.dtype
    dls = level_grid_sizes(cfg)
    wanted = _upsample_set(cfg, upsample_levels)
    p = _numpy(points)
    num_input = int(p.shape[0])
    memberships: list = []
    if cfg.subsample_input:
        bary, inverse = _grid_core(p, cfg.first_subsampling_dl, arith)
        memberships.append(inverse)
        p = _as_input_dtype(bary, dtype)
    lengths, nbrs, pools, ups = [], [], [], []
    for level in range(cfg.num_levels):
        radius = cfg.conv_radius * dls[level]
        n = int(p.shape[0])
        lengths.append(n)
        nbrs.append(_compact(_neighbours_core(p, p, [n], [n], radius, limits[level], arith), n))
        if level + 1 < cfg.num_levels:
            bary, inverse = _grid_core(p, dls[level + 1], arith)
            memberships.append(inverse)
            nxt = _as_input_dtype(bary, dtype)
            m = int(nxt.shape[0])
            pools.append(_compact(_neighbours_core(nxt, p, [m], [n], radius, limits[level], arith), n))
            if level in wanted:
                ups.append(_compact(_neighbours_core(p, nxt, [n], [m], 2.0 * radius, limits[level], arith), m))
            else:
                ups.append(np.zeros((n, 0), dtype=np.uint16))
            p = nxt
    memberships = [_compact(inv, int(inv.max()) + 1) for inv in memberships]
    return CloudTopology(tuple(lengths), num_input, memberships, nbrs, pools, ups)


def _barycentres(points: np.ndarray, memberships: list, voxels: list) -> np.ndarray:
    """float64 barycentres of stacked clouds over per-cloud memberships, as ``_grid_core`` accumulates them."""
    offsets = np.cumsum([0, *voxels[:-1]])
    inverse = np.concatenate([m.astype(np.int64) + o for m, o in zip(memberships, offsets)])
    total = int(sum(voxels))
    counts = np.bincount(inverse, minlength=total)
    p64 = points.astype(np.float64, copy=False)
    sums = np.stack([np.bincount(inverse, weights=p64[:, a], minlength=total) for a in range(3)], axis=1)
    return sums / counts[:, None]


def _stack_indices(blocks: list, supports: list) -> np.ndarray:
    """Per-cloud local index matrices as one global matrix (shadow = the total number of supports)."""
    total = int(sum(supports))
    width = blocks[0].shape[1]
    out = np.empty((sum(b.shape[0] for b in blocks), width), dtype=np.int64)
    row = s_start = 0
    for block, ns in zip(blocks, supports):
        b = block.astype(np.int64)
        out[row:row + b.shape[0]] = np.where(b < ns, b + s_start, total)
        row += b.shape[0]
        s_start += int(ns)
    return out


def assemble_batch(src_list: list[torch.Tensor], tgt_list: list[torch.Tensor], topologies: list,
                   cfg: BackboneConfig) -> KPBatch:
    """The ``KPBatch`` of B pairs from their clouds and their clouds' topologies, without any grid or
    neighbour search.

    Args:
        src_list, tgt_list: as ``build_batch``.
        topologies: 2B :class:`CloudTopology` in stacking order (src0, tgt0, src1, tgt1, ...).
        cfg: the backbone config the topologies were computed with.

    The coarser levels' points are the barycentres of the given points over the stored memberships. For
    topologies computed from these very clouds the batch equals ``build_batch(src_list, tgt_list, cfg,
    upsample_levels)`` tensor for tensor; for clouds moved since (training's augmentation, docs/DIFFPCR.md) it is
    the batch whose grids and neighbourhoods are those of the clouds the topologies came from.
    """
    if len(src_list) != len(tgt_list) or len(src_list) == 0:
        raise ValueError(f"assemble_batch needs B >= 1 sources and as many targets, got {len(src_list)} and "
                         f"{len(tgt_list)}")
    clouds = [c for pair in zip(src_list, tgt_list) for c in pair]
    if len(topologies) != len(clouds):
        raise ValueError(f"assemble_batch needs one topology per cloud ({len(clouds)}), got {len(topologies)}")
    first = _as_points(clouds[0], "src_list[0]")
    dtype, device = first.dtype, first.device
    for i, (cloud, top) in enumerate(zip(clouds, topologies)):
        _as_points(cloud, f"cloud {i}")
        if cloud.shape[0] != top.num_input or len(top.lengths) != cfg.num_levels:
            raise ValueError(f"cloud {i} has {cloud.shape[0]} points and the config {cfg.num_levels} levels; its "
                             f"topology was made for {top.num_input} points and {len(top.lengths)} levels")
    stacked = torch.cat([c.to(device=device, dtype=dtype) for c in clouds])
    p = _numpy(stacked)
    shift = 0
    if cfg.subsample_input:
        p = _as_input_dtype(_barycentres(p, [t.memberships[0] for t in topologies],
                                         [t.lengths[0] for t in topologies]), dtype)
        shift = 1
    level_points = [p]
    for level in range(cfg.num_levels - 1):
        bary = _barycentres(level_points[-1], [t.memberships[level + shift] for t in topologies],
                            [t.lengths[level + 1] for t in topologies])
        level_points.append(_as_input_dtype(bary, dtype))
    sizes = [[t.lengths[level] for t in topologies] for level in range(cfg.num_levels)]

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x).to(device)

    points = [stacked if level == 0 and not cfg.subsample_input else tensor(np.ascontiguousarray(x))
              for level, x in enumerate(level_points)]
    neighbours = [tensor(_stack_indices([t.neighbours[level] for t in topologies], sizes[level]))
                  for level in range(cfg.num_levels)]
    pools = [tensor(_stack_indices([t.pools[level] for t in topologies], sizes[level]))
             for level in range(cfg.num_levels - 1)]
    upsamples = [tensor(_stack_indices([t.upsamples[level] for t in topologies], sizes[level + 1]))
                 for level in range(cfg.num_levels - 1)]
    return KPBatch(
        points=points,
        neighbours=neighbours,
        pools=pools,
        upsamples=upsamples,
        lengths=[torch.tensor(s, dtype=torch.long, device=device) for s in sizes],
        features=torch.ones(points[0].shape[0], 1, dtype=dtype, device=device),
        src_input=list(src_list),
        tgt_input=list(tgt_list),
    )


def calibrate_neighbour_limits(samples: Iterable, cfg: BackboneConfig) -> list[int]:
    """Per-level neighbour limits K_l from the conv-neighbourhood sizes of training samples (reference rule).

    Args:
        samples: an iterable of samples, each a (N, 3) cloud or a (src (N, 3), tgt (M, 3)) pair; read one at a
            time until every level has counted more than ``cfg.calibration_min_samples`` neighbourhoods.
        cfg: backbone config; its own ``neighbour_limits`` are ignored (the histogram size, 905, caps them).

    Returns:
        num_levels ints: K_l = the smallest size s with (#neighbourhoods of size ≤ s) ≥ keep_ratio · total,
        sizes ≥ the histogram length not counted. Store them in ``cfg.neighbour_limits``.
    """
    _check_cfg(cfg)
    hist_n = calibration_histogram_size(cfg)
    hists = np.zeros((cfg.num_levels, hist_n), dtype=np.int64)
    seen = 0
    for sample in samples:
        if isinstance(sample, torch.Tensor):
            clouds = [_as_points(sample, "sample")]
        else:
            clouds = [_as_points(c, "sample cloud") for c in sample]
        dtype, device = clouds[0].dtype, clouds[0].device
        clouds = [c.to(device=device, dtype=dtype) for c in clouds]
        lengths = torch.tensor([c.shape[0] for c in clouds], dtype=torch.long, device=device)
        points = torch.cat(clouds)
        if cfg.subsample_input:
            points, lengths = batch_grid_subsample(points, lengths, cfg.first_subsampling_dl, cfg.grid_arithmetic)
        # Uncapped neighbours; sizes >= hist_n fall out of the histogram exactly as the reference's cap at hist_n
        # followed by bincount(...)[:hist_n] drops them.
        _, nbrs, _, _, _ = _build_pyramid(points, lengths, cfg, [None] * cfg.num_levels, upsample_levels=())
        for level, nbr in enumerate(nbrs):
            counts = (nbr < nbr.shape[0]).sum(dim=1).cpu().numpy()
            hists[level] += np.bincount(counts, minlength=hist_n)[:hist_n]
        seen += 1
        if hists.sum(axis=1).min() > cfg.calibration_min_samples:
            break
    if seen == 0:
        raise ValueError("calibrate_neighbour_limits needs at least one sample, got an empty iterable")
    cumsum = np.cumsum(hists, axis=1)
    limits = (cumsum < cfg.calibration_keep_ratio * cumsum[:, -1:]).sum(axis=1)
    return [max(1, int(k)) for k in limits]
