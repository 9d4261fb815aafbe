"""Exact k-nearest neighbours, chunked so that large clouds never build a dense distance matrix.

Two exact back-ends give the same answer (up to the order of exact ties):

- ``"torch"``: chunks of queries against all points; the working matrix is at most
  ``chunk × N`` floats, with ``chunk`` lowered so that ``chunk × N ≤ 2**25`` (128 MiB in float32).
- ``"kdtree"``: scipy's ``cKDTree`` on the CPU (float64 internally, all cores).

Both return squared distances recomputed from the gathered points in the input dtype, so the values
are exact differences (no ‖a‖² − 2ab + ‖b‖² cancellation) and carry gradients to ``query`` and
``points`` whichever back-end found the indices.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["KNNResult", "knn", "nn_sq_dists", "kdtree", "worker_threads"]

# Largest chunk × N working matrix of the torch path, in elements.
_MAX_BLOCK = 2**25

# "auto" picks the k-d tree on the CPU once P·N reaches this. Measured on the 2-core CPU dev box
# (torch 2.13, float32, D = 3, uniform clouds, P = N, k = 1 / k = 16): 500² torch 1.0 / 2.9 ms vs
# tree 2.1 / 7.6 ms; 1000² 2.8 / 9.4 vs 2.6 / 4.0 ms; 2000² 11 / 19 vs 6 / 12 ms; 5000² 84 / 105
# vs 8 / 21 ms; 20 000² 1.75 / 1.76 s vs 0.03 / 0.08 s; 100 000² tree 0.15 s (torch ≈ 40 s).
# The crossover is near 1e6 pairs, below which the tree's build and the numpy round trip dominate.
# On the same box under load from other processes, torch's parallel kernels slow down far more
# (500²: 80 ms vs tree 6 ms), which only moves the crossover towards the tree.
_KDTREE_MIN_PAIRS = 1_000_000
# Above this dimension a k-d tree degrades towards brute force; keep torch there.
_KDTREE_MAX_DIM = 8


class KNNResult(NamedTuple):
    """sq_dists: (P, k) squared distances, ascending; idx: (P, k) int64 indices into ``points``."""

    sq_dists: torch.Tensor
    idx: torch.Tensor


def knn(
    query: torch.Tensor,
    points: torch.Tensor,
    k: int = 1,
    chunk: int = 4096,
    backend: str = "auto",
) -> KNNResult:
    """Exact k nearest ``points`` of every ``query`` point.

    Args:
        query: (P, D) float.
        points: (N, D) float, same dtype and device as ``query``.
        k: neighbours per query; clipped to N (so N = 0 gives (P, 0) results).
        chunk: most queries per block of the torch path (lowered further so that a block holds at
            most 2**25 distances).
        backend: ``"auto"`` (torch on CUDA and for small CPU problems, the k-d tree for large CPU
            problems), ``"torch"`` or ``"kdtree"`` (CPU numpy round trip; also accepted for CUDA
            tensors, results come back on their device).

    Returns:
        KNNResult(sq_dists (P, k) in the input dtype, ascending per row; idx (P, k) int64), both on
        the input device. Exact ties may come in either order.
    """
    if query.ndim != 2 or points.ndim != 2 or query.shape[1] != points.shape[1]:
        raise ValueError(f"knn expects (P, D) and (N, D), got {tuple(query.shape)} and {tuple(points.shape)}")
    if backend not in ("auto", "torch", "kdtree"):
        raise ValueError(f"knn backend must be 'auto', 'torch' or 'kdtree', got {backend!r}")
    if int(k) < 0 or int(chunk) < 1:
        raise ValueError(f"knn needs k >= 0 and chunk >= 1, got k={k}, chunk={chunk}")
    if points.dtype != query.dtype or points.device != query.device:
        raise ValueError(
            f"knn expects query and points of one dtype/device, got {query.dtype}/{query.device} "
            f"and {points.dtype}/{points.device}"
        )
    num_query, num_points = query.shape[0], points.shape[0]
    k = min(int(k), num_points)
    if num_query == 0 or k == 0:
        empty_idx = torch.zeros(num_query, k, dtype=torch.long, device=query.device)
        return KNNResult(query.new_zeros(num_query, k), empty_idx)

    if backend == "auto":
        use_tree = (
            query.device.type == "cpu"
            and query.shape[1] <= _KDTREE_MAX_DIM
            and num_query * num_points >= _KDTREE_MIN_PAIRS
        )
        backend = "kdtree" if use_tree else "torch"
    idx = _knn_idx_kdtree(query, points, k) if backend == "kdtree" else _knn_idx_torch(query, points, k, chunk)

    # Exact values from differences, in the input dtype and differentiable; then restore the
    # ascending order that rounding in the search may have swapped between near-ties.
    # index_select, not points[idx]: advanced indexing goes through a parallel kernel whose start-up
    # cost (~20 ms on a busy 2-core CPU) dwarfs the gather itself.
    neighbours = points.index_select(0, idx.reshape(-1)).view(num_query, k, points.shape[1])  # (P, k, D)
    diff = query[:, None, :] - neighbours
    sq_dists = (diff * diff).sum(-1)  # (P, k)
    sq_dists, order = sq_dists.sort(dim=1)
    return KNNResult(sq_dists, idx.gather(1, order))


def nn_sq_dists(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Squared distance from each query (P, D) to its nearest point in ``points`` (N, D): (P,).

    N must be at least 1.
    """
    if points.ndim == 2 and points.shape[0] == 0:
        raise ValueError(f"nn_sq_dists needs at least one point, got points {tuple(points.shape)}")
    return knn(query, points, k=1).sq_dists[:, 0]


def _knn_idx_torch(query: torch.Tensor, points: torch.Tensor, k: int, chunk: int) -> torch.Tensor:
    """(P, k) int64 indices by blocked brute force; the block is at most 2**25 distances."""
    chunk = max(1, min(int(chunk), _MAX_BLOCK // max(1, points.shape[0])))
    # Centring on the points' mean keeps the matrix-product form of cdist accurate far from the
    # origin (its error grows with ‖x‖², not with the distances being ranked).
    with torch.no_grad():
        centre = points.mean(0, keepdim=True)
        pts = points - centre
        out = []
        for start in range(0, query.shape[0], chunk):
            q = query[start:start + chunk] - centre
            sq = torch.cdist(q, pts)  # (c, N); monotone in the squared distance
            out.append(torch.topk(sq, k, dim=1, largest=False, sorted=False).indices)
    return torch.cat(out)


def worker_threads() -> int:
    """Threads for GIL-free numpy and scipy work (tree queries' ``workers``, the chunks of
    :func:`nonrigid.meshops.closest_rotations`): torch's intra-op setting (``OMP_NUM_THREADS``,
    ``torch.set_num_threads``), so a user's limit holds."""
    return max(1, int(torch.get_num_threads()))


def kdtree(points: np.ndarray):
    """scipy's ``cKDTree`` over ``points`` (N, D), unbalanced and non-compact: faster to build, and its queries were
    up to 8x faster on a midpoint-subdivided 1.35 M-vertex mesh. The tree of the k-NN, the surface distance and the
    refinement's target and proxy passes (a few small trees elsewhere, over clouds of thousands of points, are
    still scipy's default)."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _knn_idx_kdtree(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """(P, k) int64 indices from scipy's cKDTree (built on ``points``, float64)."""
    pts = points.detach().cpu().to(torch.float64).numpy()
    qry = query.detach().cpu().to(torch.float64).numpy()
    _, idx = kdtree(pts).query(qry, k=k, workers=worker_threads())
    idx = np.asarray(idx, dtype=np.int64).reshape(qry.shape[0], k)
    return torch.from_numpy(idx).to(query.device)
