"""Inverse-distance-weighted (IDW) interpolation of values carried by sparse anchors.

This is the interpolation of Lepard's NFMR metric and of its coarse ground-truth flow
(``blend_anchor_motion`` / ``blend_scene_flow``): the k nearest anchors by Euclidean distance,
distances clipped below at ``min_dist``, any neighbour farther than ``radius`` given the distance
``far``, weights (1/d)/Σ(1/d). When all k neighbours are beyond the radius they all get ``far`` and
the weights become equal (1/k each): the radius never leaves a query without a value. That is the
official behaviour, kept on purpose so that the numbers match the published ones.
"""

from __future__ import annotations

from typing import Optional

import torch

from .ops.knn import knn

__all__ = ["idw_interpolate"]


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
