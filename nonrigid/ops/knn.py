"""Exact k-nearest neighbours, chunked so that large clouds never build a dense distance matrix."""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["KNNResult", "knn"]


class KNNResult(NamedTuple):
    """sq_dists: (P, k) squared distances, ascending; idx: (P, k) int64 indices into ``points``."""

    sq_dists: torch.Tensor
    idx: torch.Tensor


def knn(query: torch.Tensor, points: torch.Tensor, k: int = 1, chunk: int = 4096) -> KNNResult:
    """k nearest ``points`` (N, 3) of each ``query`` (P, 3) point; k is clipped to N."""
    if query.ndim != 2 or points.ndim != 2 or query.shape[1] != points.shape[1]:
        raise ValueError(f"knn expects (P, D) and (N, D), got {tuple(query.shape)} and {tuple(points.shape)}")
    k = min(int(k), points.shape[0])
    out_d, out_i = [], []
    for start in range(0, query.shape[0], chunk):
        q = query[start:start + chunk]
        sq = torch.cdist(q, points).square_()  # (c, N)
        d, i = torch.topk(sq, k, dim=1, largest=False)
        out_d.append(d)
        out_i.append(i)
    if not out_d:
        return KNNResult(query.new_zeros(0, k), torch.zeros(0, k, dtype=torch.long, device=query.device))
    return KNNResult(torch.cat(out_d), torch.cat(out_i))
