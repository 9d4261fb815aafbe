"""Label-free choice between the matched fit and the chamfer-only fit (``select_against_chamfer``).

Correspondences can make a fit worse than ignoring them: where two scans cover the same surface, chamfer
alone is near-exact and centimetre-off learned matches only pull it away (full cactus meshes of the validation
poses: 5-16 mm chamfer-only against 20-44 mm with the matches); where they do not, chamfer alone squeezes one
scan into the other and the matches are what keeps the shape. Two signals of a fit tell the cases apart, both
measured on the warped source and the target, no ground truth:

- **data**: the two-way chamfer distance, the mean over both directions of the nearest-neighbour distance
  between the warped source and the target (``samples`` seeded points of each);
- **distortion**: the mean relative change of the lengths of the source's k-nearest-neighbour edges,
  mean |‖w_i − w_j‖ − ‖p_i − p_j‖| / ‖p_i − p_j‖ (0 for any rigid motion, |s − 1| for a scaling by s);
- **agreement** (when the fit was given correspondences): the fraction of them the fit carries to within
  ``radius`` of their targets, ‖w(x_i) − y_i‖ < radius, with the matched fit's trust radius for both fits. A
  chamfer-only fit that squeezes one partial view into another also carries the correct matches away; one that
  is right keeps the matched fit's inliers.

The chamfer-only fit replaces the matched one when it explains the data clearly better, ``chamfer_c ≤
chamfer_ratio · chamfer_m``, *and* either is no more distorted, ``distortion_c ≤ distortion_ratio ·
distortion_m``, or keeps the matched fit's inliers, ``agreement_c ≥ agreement_ratio · agreement_m``. A chamfer
fit that squeezes a partial view into another is usually more distorted than the matched fit and carries the
correct matches away; one of two complete scans is neither, and where the matches are consistently wrong (a
region matched to another part) the chamfer fit disagrees with them but is the less distorted one. The ratios were
chosen on validation pairs only (docs/PRUNING.md).
"""

from __future__ import annotations

from typing import Callable

import torch

from nonrigid.metrics import chamfer_l1
from nonrigid.ops.knn import knn

__all__ = ["fit_signals", "prefer_chamfer", "rule_tests", "holdout_is_void", "void_prefers_chamfer", "used_landmarks",
           "agreeing", "knn_indices"]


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
                samples: int = 3000, k: int = 8, seed: int = 0, landmarks: tuple | None = None,
                radius: float | None = None) -> dict:
    """``{"chamfer", "distortion", "points", "agreement", "landmarks"}`` of the deformation ``warp`` (module
    docstring), on seeded subsets.

    src: (N, 3) source points; tgt: (M, 3) target points; warp: maps (P, 3) source points to (P, 3).
    landmarks: (src_l, tgt_l) (K, 3) correspondences and radius (same units) for ``agreement``; without them (or
    with K = 0) ``agreement`` is None.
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
    agreement, count = None, 0
    if landmarks is not None and radius is not None and landmarks[0].shape[0] > 0:
        src_l, tgt_l = landmarks
        count = int(src_l.shape[0])
        agreement = float(agreeing(warp, src_l.to(p.dtype), tgt_l.to(p.dtype), radius).to(p.dtype).mean())
    return {"chamfer": float(chamfer), "distortion": float(distortion), "points": int(p.shape[0]),
            "agreement": agreement, "landmarks": count}


@torch.no_grad()
def agreeing(warp: Callable[[torch.Tensor], torch.Tensor], src_l: torch.Tensor, tgt_l: torch.Tensor,
             radius: float) -> torch.Tensor:
    """(K,) bool: the correspondences ``warp`` carries to within ``radius`` of their targets, ‖w(x_i) − y_i‖ <
    radius. src_l, tgt_l: (K, 3)."""
    residual = (warp(src_l).to(src_l.dtype) - tgt_l.to(src_l.dtype)).norm(dim=1)
    return residual < float(radius)


def used_landmarks(src_l: torch.Tensor, tgt_l: torch.Tensor, weights: torch.Tensor, use_confidence: bool) -> tuple:
    """The correspondences a fit was fitted to, for ``agreement``, and their weights: those of positive weight when
    the fit weights them by confidence, all of them otherwise. (src_l, tgt_l) (K, 3), weights (K,) ->
    ((K', 3), (K', 3), (K',))."""
    keep = weights > 0 if use_confidence else torch.ones_like(weights, dtype=torch.bool)
    return src_l[keep], tgt_l[keep], weights[keep]


def rule_tests(matched: dict, chamfer: dict, chamfer_ratio: float, distortion_ratio: float | None,
               agreement_ratio: float | None = None) -> dict:
    """The tests of the rule (module docstring), each True / False, or None where it is dropped: a ratio of None
    drops its test; the agreement test is also dropped when either fit's agreement is None (no correspondences)."""
    tests = {"chamfer": chamfer["chamfer"] <= chamfer_ratio * matched["chamfer"], "distortion": None,
             "agreement": None}
    if distortion_ratio is not None:
        tests["distortion"] = chamfer["distortion"] <= distortion_ratio * matched["distortion"]
    if agreement_ratio is not None and matched.get("agreement") is not None and chamfer.get("agreement") is not None:
        tests["agreement"] = chamfer["agreement"] >= agreement_ratio * matched["agreement"]
    return tests


def prefer_chamfer(matched: dict, chamfer: dict, chamfer_ratio: float, distortion_ratio: float | None,
                   agreement_ratio: float | None = None) -> bool:
    """True when the chamfer-only fit's signals beat the matched fit's by the rule of the module docstring:
    clearly better data, and either no more distortion or the matched fit's inliers kept (:func:`rule_tests`;
    with both of the latter dropped, the data test alone decides)."""
    tests = rule_tests(matched, chamfer, chamfer_ratio, distortion_ratio, agreement_ratio)
    either = [tests[name] for name in ("distortion", "agreement") if tests[name] is not None]
    return tests["chamfer"] and (any(either) if either else True)


def holdout_is_void(holdout: dict | None, min_trusted: int) -> bool:
    """True when the held-out test (``selection.holdout`` of the back-end's diagnostics) ran but is no evidence
    either way: neither the fit to half the correspondences nor chamfer-only carries ``min_trusted`` of the held-out
    ones to their targets."""
    return (holdout is not None and bool(holdout.get("held_out"))
            and holdout.get("half_carries", 0) < int(min_trusted)
            and holdout.get("chamfer_carries", 0) < int(min_trusted))


def void_prefers_chamfer(holdout: dict | None, matched: dict, chamfer: dict, min_trusted: int,
                         void_ratio: float | None) -> bool:
    """The void rule (``select_void_distortion_ratio``, docs/PRUNING.md): where the held-out test is no evidence
    (:func:`holdout_is_void`), chamfer-only is kept when it is at most ``void_ratio`` times as distorted as the
    matched fit, ``distortion_c ≤ void_ratio · distortion_m``. False when ``void_ratio`` is None (the rule off)."""
    return (void_ratio is not None and holdout_is_void(holdout, min_trusted)
            and chamfer["distortion"] <= float(void_ratio) * matched["distortion"])
