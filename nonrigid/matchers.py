"""Built-in matchers: ``none``, ``gt`` (oracle from the ground truth) and ``lepard-file``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .config import NoOptions, build_dataclass
from .errors import InputError
from .io import read_lepard_matches
from .ops.knn import knn
from .types import Correspondences, PointCloudPair

__all__ = ["NoMatcher", "GroundTruthMatcher", "LepardFileMatcher", "nearest_indices"]


def nearest_indices(points: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
    """(K,) index of the ``cloud`` (N, 3) point nearest to each of ``points`` (K, 3)."""
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    return knn(points, cloud, k=1).idx[:, 0]


class NoMatcher:
    """No correspondences: the back-end registers on geometry alone (NDP: chamfer loss)."""

    produces_matches = False

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        build_dataclass(NoOptions, options, "matcher")

    def match(self, pair: PointCloudPair) -> Correspondences:
        return Correspondences.empty(pair.src, matcher="none")



@dataclass
class GTMatcherConfig:
    max_matches: int = 2000
    """At most this many oracle landmarks (a random subset, seeded by the pair's name)."""
    visible_only: bool = True
    """Use only source points visible in the target (listed in the pair's ``correspondences``):
    a real matcher cannot match occluded points either."""
    noise: float = 0.0
    """Gaussian noise (metres, per axis) added to the target landmarks, to study robustness."""


class GroundTruthMatcher:
    """Oracle correspondences from the ground truth, for upper bounds.

    Each landmark is a source point ``s_i`` and its true position ``R(s_i + f_i) + t`` in the
    target frame; ``tgt_idx`` is the target point nearest to that position.
    """

    produces_matches = True

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(GTMatcherConfig, options, "matcher")
        self.seed = seed

    def match(self, pair: PointCloudPair) -> Correspondences:
        if not pair.has_gt:
            raise InputError(pair.meta.get("path", pair.name), "matcher 'gt' needs ground-truth flow, this pair has none")
        from .io import pair_seed

        candidates = torch.arange(pair.src.shape[0], device=pair.src.device)
        vis = pair.vis_mask
        if self.cfg.visible_only and vis is not None and bool(vis.any()):
            candidates = candidates[vis]
        gen = torch.Generator().manual_seed(pair_seed(pair.name, self.seed))
        if candidates.numel() > self.cfg.max_matches:
            pick = torch.randperm(candidates.numel(), generator=gen)[: self.cfg.max_matches]
            candidates = candidates[pick.to(candidates.device)].sort().values
        src_points = pair.src[candidates]
        tgt_points = pair.gt_warp(src_points, pair.gt_s2t_flow[candidates])
        if self.cfg.noise > 0:
            noise = torch.randn(tgt_points.shape, generator=gen, dtype=tgt_points.dtype) * self.cfg.noise
            tgt_points = tgt_points + noise.to(tgt_points.device)
        return Correspondences(
            src_idx=candidates, tgt_idx=nearest_indices(tgt_points, pair.tgt), src_points=src_points,
            tgt_points=tgt_points, confidence=torch.ones_like(src_points[:, 0]),
            meta={"matcher": "gt", "visible_only": self.cfg.visible_only, "noise": self.cfg.noise},
        )


@dataclass
class LepardFileConfig:
    path: Optional[str] = None
    """A Lepard match export (.npz with src_pcd, tgt_pcd, match), e.g. moose_match_pred.npz."""
    inliers_only: bool = False
    """Keep only matches flagged in the file's ``ir_mask`` (an oracle filter, for analysis)."""


class LepardFileMatcher:
    """Correspondences computed elsewhere and saved in Lepard's export format.

    The landmark positions are the file's coarse nodes; indices are mapped to the nearest input
    points of the pair.
    """

    produces_matches = True

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(LepardFileConfig, options, "matcher")
        if not self.cfg.path:
            raise InputError("--set matcher.path", "matcher 'lepard-file' needs matcher.path=<matches.npz>")

    def match(self, pair: PointCloudPair) -> Correspondences:
        corr = read_lepard_matches(self.cfg.path, like=pair.src)
        if self.cfg.inliers_only:
            if "ir_mask" not in corr.meta:
                raise InputError(self.cfg.path, "matcher.inliers_only needs an 'ir_mask' key")
            corr = corr.select(torch.as_tensor(corr.meta["ir_mask"], device=pair.src.device))
        meta = {k: v for k, v in corr.meta.items() if k != "ir_mask"}
        meta["matcher"] = "lepard-file"
        return Correspondences(
            src_idx=nearest_indices(corr.src_points, pair.src), tgt_idx=nearest_indices(corr.tgt_points, pair.tgt),
            src_points=corr.src_points, tgt_points=corr.tgt_points, confidence=corr.confidence, meta=meta,
        )
