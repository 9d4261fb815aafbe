"""Label-free choice between the matched fit and the chamfer-only fit (``select_against_chamfer``).

Correspondences can make a fit worse than ignoring them: where two scans cover the same surface, chamfer
alone is near-exact and centimetre-off learned matches only pull it away (full cactus meshes of the validation
poses: 5-16 mm chamfer-only against 20-44 mm with the matches); where they do not, chamfer alone squeezes one
scan into the other and the matches are what keeps the shape. Two signals of a fit tell the cases apart, both
measured on the warped source and the target, no ground truth:

- **data**: the two-way chamfer distance, the mean over both directions of the nearest-neighbour distance
  between the warped source and the target (``samples`` seeded points of each);
- **distortion**: the mean relative change of the lengths of the source's k-nearest-neighbour edges,
  mean |‖w_i − w_j‖ − ‖p_i − p_j‖| / ‖p_i − p_j‖ (0 for any rigid motion, |s − 1| for a scaling by s).

The chamfer-only fit replaces the matched one when it explains the data clearly better *and* is no more
distorted: ``chamfer_c ≤ chamfer_ratio · chamfer_m`` and ``distortion_c ≤ distortion_ratio · distortion_m``.
A chamfer fit that squeezes a partial view into another is usually more distorted than the matched fit; one of two
complete scans is not. The ratios (0.5 and 1.0) were chosen on validation pairs only (docs/PRUNING.md).
"""

from __future__ import annotations

from typing import Callable

import torch

from nonrigid.metrics import chamfer_l1
from nonrigid.ops.knn import knn

__all__ = ["fit_signals", "prefer_chamfer", "knn_indices"]


def knn_indices(points: torch.Tensor, k: int, chunk: int = 4096) -> torch.Tensor:
    """(N, k) indices of each point's k nearest other points (:func:`nonrigid.ops.knn.knn` of the cloud with
    itself, k + 1 neighbours, the point's own index dropped)."""
    n = points.shape[0]
    k = min(int(k), n - 1)
    if k < 1:
        return points.new_zeros((n, 0), dtype=torch.long)
    idx = knn(points, points, k=k + 1, chunk=chunk).idx
    keep = idx != torch.arange(n, device=idx.device)[:, None]
    # a point among more than k + 1 exact duplicates may miss its own index: drop the farthest instead
    keep[:, -1] &= ~keep.all(dim=1)
    return idx[keep].view(n, k)


def _subset(count: int, samples: int, gen: torch.Generator) -> torch.Tensor:
    if count <= samples:
        return torch.arange(count)
    return torch.randperm(count, generator=gen)[:samples].sort().values


@torch.no_grad()
def fit_signals(src: torch.Tensor, tgt: torch.Tensor, warp: Callable[[torch.Tensor], torch.Tensor], *,
                samples: int = 3000, k: int = 8, seed: int = 0) -> dict:
    """``{"chamfer", "distortion"}`` of the deformation ``warp`` (module docstring), on seeded subsets.

    src: (N, 3) source points; tgt: (M, 3) target points; warp: maps (P, 3) source points to (P, 3).
    The same seed gives the same subsets, so two fits of one pair are measured on the same points.
    """
    gen = torch.Generator().manual_seed(int(seed))
    p = src[_subset(src.shape[0], samples, gen).to(src.device)]
    t = tgt[_subset(tgt.shape[0], samples, gen).to(tgt.device)].to(p.dtype)
    w = warp(p).to(p.dtype)
    chamfer = 0.5 * chamfer_l1(w, t)  # the mean of the two directions' means
    nbr = knn_indices(p, k)
    if nbr.shape[1] == 0:
        distortion = torch.zeros((), dtype=p.dtype)
    else:
        before = (p[nbr] - p[:, None]).norm(dim=2)
        after = (w[nbr] - w[:, None]).norm(dim=2)
        distortion = ((after - before).abs() / before.clamp_min(1e-12)).mean()
    return {"chamfer": float(chamfer), "distortion": float(distortion), "points": int(p.shape[0])}


def prefer_chamfer(matched: dict, chamfer: dict, chamfer_ratio: float, distortion_ratio: float) -> bool:
    """True when the chamfer-only fit's signals beat the matched fit's by the rule of the module docstring."""
    return (chamfer["chamfer"] <= chamfer_ratio * matched["chamfer"]
            and chamfer["distortion"] <= distortion_ratio * matched["distortion"])
