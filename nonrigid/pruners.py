"""Correspondence pruning: the stage between match and deform.

A pruner takes a matcher's :class:`~nonrigid.types.Correspondences` and returns a subset with updated
confidences; ``meta["prune"]`` says what came in, what survived and why the rest was dropped::

    {"pruner": "consistency", "in": 300, "kept": 61, "dropped": {"inconsistent": 239}, ...}

Built-ins (entry-point group ``nonrigid.pruners``):

- ``none``: passes every match through (its confidences unchanged).
- ``consistency`` (the default): keeps the matches that belong to a group of mutually consistent
  matches under a smooth deformation. Two matches (p_i → q_i), (p_j → q_j) whose source points are
  near each other (‖p_i − p_j‖ < radius) are *compatible* when the deformation roughly preserves their
  distance, | ‖q_i − q_j‖ − ‖p_i − p_j‖ | ≤ tol_abs + tol_rel · ‖p_i − p_j‖: locally, a smooth
  deformation is close to a rigid motion (the rigid spatial-consistency test of SC²-PCR and PointDSC,
  restricted to neighbourhoods so that articulated and bent shapes pass). A wrong match is compatible
  with a neighbour by chance only; a *group* of wrong matches that are all pairwise compatible is very
  unlikely. Following SC²-PCR's second-order compatibility, each compatible pair (i, j) counts its
  common compatible neighbours, and a match's support is the h-index of that row: the largest q such
  that q of its compatible partners share at least q − 1 compatible neighbours with it (a clique of
  q + 1 matches has support q). A match is kept when its support beats chance: it must exceed the
  ``null_quantile`` quantile of the supports the same matches get after their targets are shuffled among
  them (a permutation test: every match wrong, same geometry, same density, same tolerances), and be at
  least ``min_support``. The threshold therefore adapts to the outlier rate, the number of matches and
  the shape without any constant tuned to one of them. A wrong match next to a large consistent group
  gains chance support from it, but much less than the group's members have: with ``relative_support``
  > 0 a kept match also needs that fraction of the largest support among its compatible partners (off by
  default, see the field).

Every distance threshold is a fraction of the source's extent (its bounding-box diagonal), so the
pruner does not depend on units.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch

from .config import NoOptions, build_dataclass
from .errors import InputError
from .types import Correspondences, PointCloudPair

__all__ = [
    "NoPruner",
    "ConsistencyPruner",
    "ConsistencyConfig",
    "CompatibilityGraph",
    "cloud_extent",
    "length_compatibility",
    "clique_support",
    "partner_max",
    "prune_meta",
]


def cloud_extent(points: torch.Tensor) -> float:
    """Bounding-box diagonal of points: (N, 3) -> float (0 for an empty or single-point cloud)."""
    if points.shape[0] == 0:
        return 0.0
    return float((points.amax(0) - points.amin(0)).norm())


def prune_meta(name: str, num_in: int, kept: int, dropped: dict[str, int], **extra) -> dict:
    """The ``meta["prune"]`` record every pruner writes (plain values, JSON-ready)."""
    return {"pruner": name, "in": int(num_in), "kept": int(kept),
            "dropped": {k: int(v) for k, v in dropped.items() if v}, **extra}


def _with_prune_meta(corr: Correspondences, record: dict) -> Correspondences:
    meta = dict(corr.meta)
    meta["prune"] = record
    return Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points, corr.tgt_points, corr.confidence, meta)


class NoPruner:
    """Pruner ``none``: every match goes on to the back-end unchanged."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        build_dataclass(NoOptions, options, "pruner")

    def prune(self, pair: PointCloudPair, corr: Correspondences) -> Correspondences:
        return _with_prune_meta(corr, prune_meta("none", len(corr), len(corr), {}))



@dataclass
class ConsistencyConfig:
    """Settings of the ``consistency`` pruner (distances are fractions of the source's extent).

    The defaults were chosen on the synthetic validation split (docs/PRUNING.md): ground-truth matches
    contaminated with uniform and structured wrong targets, and the shipped Diff-PCR matches.
    """

    radius: float = 0.5
    """Neighbourhood: only matches whose source points are closer than radius · extent are compared."""
    tol_abs: float = 0.01
    """Length tolerance, absolute part (· extent): covers the matcher's position noise."""
    tol_rel: float = 0.1
    """Length tolerance, relative part (· source distance): covers stretch and bending."""
    min_support: int = 3
    """A kept match has at least this support (it sits in a consistent group of min_support + 1 matches)."""
    null_quantile: float = 0.99
    """A kept match's support exceeds this quantile of the shuffled-target (all wrong) supports."""
    null_draws: int = 2000
    """Shuffled supports drawn for the null distribution (ceil(null_draws / K) shuffles, at least 2)."""
    relative_support: float = 0.0
    """If > 0, a kept match's support is at least this fraction of the largest support among its compatible
    partners. Off by default: on strongly bent shapes it drops correct matches whose partners sit in a denser
    part (7 % of the exact cactus matches, EPE 0.5 -> 32 mm); 0.4 removes more outliers on rigid parts."""
    full_support_factor: float = 2.0
    """A kept match keeps its whole confidence from support >= factor x threshold; below, it is scaled linearly."""
    max_matches: int = 4000
    """Above this many matches only the most confident ones are examined (the rest are dropped as 'cap'):
    the test builds K x K matrices."""

    def __post_init__(self) -> None:
        for name in ("radius", "tol_abs", "tol_rel"):
            if not float(getattr(self, name)) >= 0:
                raise InputError("pruner", f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.min_support < 1 or self.max_matches < 1 or self.null_draws < 1:
            raise InputError("pruner", "min_support, max_matches and null_draws must be >= 1")
        if not 0 < self.null_quantile < 1 or not self.full_support_factor >= 1:
            raise InputError("pruner", "need 0 < null_quantile < 1 and full_support_factor >= 1")


class CompatibilityGraph(NamedTuple):
    """neighbours, compatible: (K, K) bool, symmetric, False on the diagonal (compatible ⊆ neighbours)."""

    neighbours: torch.Tensor
    compatible: torch.Tensor


def length_compatibility(src_points: torch.Tensor, tgt_points: torch.Tensor, radius: float, tol_abs: float,
                         tol_rel: float) -> CompatibilityGraph:
    """Pairwise local length consistency of K matches (p_k → q_k).

    Args:
        src_points, tgt_points: (K, 3) float.
        radius: pairs with ‖p_i − p_j‖ >= radius are not neighbours (not compared).
        tol_abs, tol_rel: neighbours are compatible when | ‖q_i − q_j‖ − ‖p_i − p_j‖ | <= tol_abs + tol_rel ‖p_i − p_j‖.
    """
    if src_points.ndim != 2 or src_points.shape[1] != 3 or src_points.shape != tgt_points.shape:
        raise ValueError(f"src_points and tgt_points must both be (K, 3), got {tuple(src_points.shape)} "
                         f"and {tuple(tgt_points.shape)}")
    src_d = torch.cdist(src_points, src_points)  # (K, K)
    tgt_d = torch.cdist(tgt_points, tgt_points)  # (K, K)
    neighbours = src_d < radius
    neighbours.fill_diagonal_(False)
    compatible = neighbours & ((tgt_d - src_d).abs() <= tol_abs + tol_rel * src_d)
    return CompatibilityGraph(neighbours, compatible)


def clique_support(compatible: torch.Tensor) -> torch.Tensor:
    """Support of every match: the h-index of its row of second-order compatibility.

    For a compatible pair (i, j), common(i, j) = #{k : i~k and k~j}; support(i) is the largest q such
    that at least q compatible partners j of i have common(i, j) >= q − 1 (0 without partners). A
    clique of q + 1 matches gives each member a support of at least q.

    Args:
        compatible: (K, K) bool, symmetric, False on the diagonal.

    Returns:
        (K,) int64.
    """
    num = compatible.shape[0]
    if num == 0:
        return torch.zeros(0, dtype=torch.long, device=compatible.device)
    adj = compatible.to(torch.float32)
    common = adj @ adj  # (K, K): exact integers in float32 up to 2^24
    common = torch.where(compatible, common, torch.full_like(common, -1.0))
    ranked = common.sort(dim=1, descending=True).values  # (K, K)
    q_minus_1 = torch.arange(num, device=compatible.device, dtype=ranked.dtype)
    return (ranked >= q_minus_1).sum(1)  # ranked falls and q - 1 rises: the condition holds on a prefix


def partner_max(compatible: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """Largest support among each match's compatible partners: (K, K) bool, (K,) -> (K,) float (0 without)."""
    if support.shape[0] == 0:
        return support.float()
    values = torch.where(compatible, support.float().unsqueeze(0), torch.zeros((), device=support.device))
    return values.amax(dim=1)


class ConsistencyPruner:
    """Pruner ``consistency``: local length consistency with second-order (clique) voting (module docstring)."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(ConsistencyConfig, options, "pruner")
        self.seed = int(seed)

    def support(self, src_points: torch.Tensor, tgt_points: torch.Tensor,
                extent: float) -> tuple[CompatibilityGraph, torch.Tensor]:
        """(compatibility graph, (K,) clique support) of K matches under this pruner's radius and tolerances."""
        cfg = self.cfg
        graph = length_compatibility(src_points, tgt_points, cfg.radius * extent, cfg.tol_abs * extent, cfg.tol_rel)
        return graph, clique_support(graph.compatible)

    def null_threshold(self, src_points: torch.Tensor, tgt_points: torch.Tensor, extent: float,
                       generator: torch.Generator) -> float:
        """The ``null_quantile`` quantile of the supports after shuffling the targets among the matches."""
        cfg = self.cfg
        num = src_points.shape[0]
        draws = []
        for _ in range(max(2, -(-cfg.null_draws // max(num, 1)))):
            perm = torch.randperm(num, generator=generator).to(tgt_points.device)
            draws.append(self.support(src_points, tgt_points[perm], extent)[1].float())
        return float(torch.cat(draws).quantile(cfg.null_quantile))

    def prune(self, pair: PointCloudPair, corr: Correspondences) -> Correspondences:
        cfg = self.cfg
        num_in = len(corr)
        dropped = {"non_finite": 0, "cap": 0, "inconsistent": 0}
        finite = (torch.isfinite(corr.src_points).all(1) & torch.isfinite(corr.tgt_points).all(1)
                  & torch.isfinite(corr.confidence))
        dropped["non_finite"] = int((~finite).sum())
        candidates = torch.nonzero(finite).flatten()
        if candidates.numel() > cfg.max_matches:
            order = corr.confidence[candidates].argsort(descending=True, stable=True)
            candidates = candidates[order[: cfg.max_matches]].sort().values
            dropped["cap"] = int(finite.sum()) - cfg.max_matches
        extent = cloud_extent(pair.src)
        src_points = corr.src_points[candidates].float()
        tgt_points = corr.tgt_points[candidates].float()
        graph, support = self.support(src_points, tgt_points, extent)  # support: (C,)
        threshold = float(cfg.min_support)
        if candidates.numel() > 1:
            from .io import pair_seed

            generator = torch.Generator().manual_seed(pair_seed(pair.name, self.seed))
            null = self.null_threshold(src_points, tgt_points, extent, generator)
            threshold = max(threshold, math.floor(null) + 1.0)  # strictly above the null quantile
        keep_local = (support >= threshold) & (support >= cfg.relative_support * partner_max(graph.compatible, support))
        dropped["inconsistent"] = int((~keep_local).sum())
        kept = candidates[keep_local]
        mask = torch.zeros(num_in, dtype=torch.bool, device=corr.src_idx.device)
        mask[kept] = True
        out = corr.select(mask)
        full = cfg.full_support_factor * threshold
        scale = (support[keep_local].to(corr.confidence.dtype) / full).clamp(max=1.0)
        out = Correspondences(out.src_idx, out.tgt_idx, out.src_points, out.tgt_points,
                              out.confidence * scale.to(out.confidence.device), out.meta)
        record = prune_meta(
            "consistency", num_in, len(out), dropped, extent=extent, support_threshold=threshold, config=asdict(cfg),
            support_median=float(support[keep_local].float().median()) if bool(keep_local.any()) else 0.0,
        )
        return _with_prune_meta(out, record)
