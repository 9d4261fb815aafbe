"""Inverse-distance-weighted (IDW) interpolation of values carried by sparse anchors.

:func:`idw_interpolate` is the interpolation of Lepard's NFMR metric and of its coarse ground-truth flow
(``blend_anchor_motion`` / ``blend_scene_flow``): the k nearest anchors by Euclidean distance,
distances clipped below at ``min_dist``, any neighbour farther than ``radius`` given the distance
``far``, weights (1/d)/Σ(1/d). When all k neighbours are beyond the radius they all get ``far`` and
the weights become equal (1/k each): the radius never leaves a query without a value. That is the
official behaviour, kept on purpose so that the numbers match the published ones. Its field jumps wherever
the set of k nearest anchors changes, which is harmless for a metric and not for a mesh: the refine stage
blends a proxy's offsets onto a dense mesh with :func:`shepard_interpolate`, which is continuous.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .ops.knn import knn

__all__ = ["idw_interpolate", "shepard_interpolate"]


def idw_interpolate(
    query: torch.Tensor,
    anchors: torch.Tensor,
    values: torch.Tensor,
    k: int = 3,
    radius: Optional[float] = 0.1,
    far: float = 1e10,
    min_dist: float = 1e-10,
) -> torch.Tensor:
    """Values at ``query`` blended from the k nearest ``anchors``.

    Args:
        query: (P, 3) float points to interpolate at.
        anchors: (K, 3) float anchor positions (same dtype and device).
        values: (K, C) float values per anchor (motions, flows, features; any C ≥ 1).
        k: neighbours used; min(k, K) when fewer anchors exist.
        radius: neighbours strictly farther than this (metres) get distance ``far``; None disables
            the rule (coarse ground-truth flow uses no radius).
        far: the distance given to neighbours beyond ``radius``.
        min_dist: distances are clipped below at this, so a query on an anchor takes (almost
            exactly) that anchor's value instead of dividing by zero.

    Returns:
        (P, C) in the dtype of ``values``; all zeros when K = 0.
    """
    if query.ndim != 2 or query.shape[-1] != 3 or anchors.ndim != 2 or anchors.shape[-1] != 3:
        raise ValueError(
            f"idw_interpolate expects query (P, 3) and anchors (K, 3), got {tuple(query.shape)} and "
            f"{tuple(anchors.shape)}"
        )
    if values.ndim != 2 or values.shape[0] != anchors.shape[0]:
        raise ValueError(
            f"idw_interpolate expects values (K, C) with K = {anchors.shape[0]}, got {tuple(values.shape)}"
        )
    if int(k) < 1:
        raise ValueError(f"idw_interpolate needs k >= 1, got {k}")
    num_query, num_anchor = query.shape[0], anchors.shape[0]
    if num_anchor == 0 or num_query == 0:
        return values.new_zeros(num_query, values.shape[1])

    nn = knn(query, anchors, k=min(int(k), num_anchor))
    # Weights in float64: with far = 1e10 next to min_dist = 1e-10 the ratios span 20 decades.
    # Clipping the squared distance first is the same clip and keeps sqrt's gradient finite at 0.
    dist = nn.sq_dists.to(torch.float64).clamp_min(float(min_dist) ** 2).sqrt()  # (P, k)
    if radius is not None:
        dist = torch.where(dist > radius, torch.full_like(dist, far), dist)
    inv = 1.0 / dist
    weights = (inv / inv.sum(-1, keepdim=True)).to(values.dtype)  # (P, k)
    picked = values.index_select(0, nn.idx.reshape(-1)).view(*nn.idx.shape, values.shape[1])  # (P, k, C)
    return (weights[..., None] * picked).sum(-2)  # (P, C)


def shepard_interpolate(query: np.ndarray, anchors: np.ndarray, values: np.ndarray, k: int = 8,
                        min_dist: float = 1e-12) -> np.ndarray:
    """Values at ``query`` by the modified Shepard method (Franke & Nielson 1980) over the ``k`` nearest anchors.

    Weights w_j = (R − d_j)₊ / (R · d_j), normalised, with R the distance to the (k + 1)-th nearest anchor: an
    anchor's weight falls to zero as it leaves the k nearest, so the interpolated field is continuous (the plain
    k-nearest IDW of :func:`idw_interpolate` jumps where the neighbour set changes), and a query within
    ``min_dist`` of an anchor takes that anchor's value. Constants are reproduced exactly. Where the k + 1
    nearest are all equally far (R − d = 0 for every one) the weights are 1/d.

    Args:
        query: (P, 3) float; anchors: (K, 3) float; values: (K, C) float.
        k: neighbours blended, min(k, K − 1) (one anchor: its value everywhere).

    Returns:
        (P, C) float64.
    """
    from .ops.knn import kdtree, worker_threads

    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    anchors = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)
    values = np.asarray(values, dtype=np.float64)
    values = values.reshape(len(anchors), -1)
    if len(anchors) == 0:
        raise ValueError("shepard_interpolate needs at least one anchor")
    if len(anchors) == 1 or len(query) == 0:
        return np.repeat(values[:1], len(query), axis=0)
    k = max(1, min(int(k), len(anchors) - 1))
    dist, idx = kdtree(anchors).query(query, k=k + 1, workers=worker_threads())
    radius, dist, idx = dist[:, k:], dist[:, :k], idx[:, :k]
    near = np.maximum(dist, min_dist)
    weights = np.clip(radius - dist, 0.0, None) / (radius * near)
    flat = weights.sum(axis=1) <= 0
    weights[flat] = 1.0 / near[flat]
    on_anchor = dist[:, 0] <= min_dist
    weights[on_anchor] = 0.0
    weights[on_anchor, 0] = 1.0
    weights /= weights.sum(axis=1, keepdims=True)
    return np.einsum("pk,pkc->pc", weights, values[idx])
