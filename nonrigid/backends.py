"""Built-in back-ends for comparison: ``identity``, ``rigid`` and ``idw``. (NDP lives in ``ndp/``.)"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional

import torch

from .config import NoOptions, build_dataclass
from .deformations import IdentityDeformation, IDWDeformation, RigidDeformation
from .errors import InputError
from .ops.knn import knn
from .ops.procrustes import weighted_procrustes
from .ops.ransac import ransac_rigid
from .types import Correspondences, PointCloudPair

__all__ = ["IdentityBackend", "RigidBackend", "RigidConfig", "IDWBackend", "IDWConfig", "icp"]



class IdentityBackend:
    """No motion at all: the floor every method must beat."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        build_dataclass(NoOptions, options, "backend")

    def fit(self, pair: PointCloudPair, correspondences: Optional[Correspondences]) -> IdentityDeformation:
        return IdentityDeformation()


@dataclass
class RigidConfig:
    ransac: bool = True
    """Reject outlier correspondences with RANSAC before the weighted Procrustes refit."""
    inlier_thresh: float = 0.05
    """RANSAC inlier distance in metres."""
    ransac_iters: int = 10000
    """RANSAC iterations at most."""
    use_confidence: bool = True
    """Weight the Procrustes fit by the correspondence confidences."""
    icp_iters: int = 50
    """Point-to-point ICP iterations when there are no correspondences."""
    icp_max_dist: Optional[float] = None
    """ICP trims pairs farther than this (metres); None keeps all."""


def icp(src: torch.Tensor, tgt: torch.Tensor, iters: int = 50, max_dist: float | None = None,
        tol: float = 1e-7) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Point-to-point ICP from the centroid alignment. src (N, 3), tgt (M, 3) -> (R, t, iterations)."""
    rot = torch.eye(3, dtype=src.dtype, device=src.device)
    trans = tgt.mean(0) - src.mean(0)
    prev = float("inf")
    it = 0
    for it in range(1, iters + 1):
        moved = src @ rot.T + trans
        nn = knn(moved, tgt, k=1)
        sq, idx = nn.sq_dists[:, 0], nn.idx[:, 0]
        weights = torch.ones_like(sq)
        if max_dist is not None:
            weights = (sq <= max_dist * max_dist).to(src.dtype)
        fit = weighted_procrustes(src, tgt[idx], weights)
        rot, trans = fit.rot.to(src.dtype), fit.trans.to(src.dtype)
        err = float((sq * weights).sum() / weights.sum().clamp_min(1))
        if abs(prev - err) < tol:
            break
        prev = err
    return rot, trans, it


class RigidBackend:
    """One rigid motion: weighted Procrustes on the correspondences (RANSAC optional), or ICP."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(RigidConfig, options, "backend")
        self.seed = seed

    def fit(self, pair: PointCloudPair, correspondences: Optional[Correspondences]) -> RigidDeformation:
        cfg = self.cfg
        if correspondences is None or len(correspondences) < 3:
            if correspondences is not None:
                warnings.warn(f"rigid back-end: {len(correspondences)} correspondences; falling back to ICP")
            rot, trans, iters = icp(pair.src, pair.tgt, cfg.icp_iters, cfg.icp_max_dist)
            out = RigidDeformation(rot, trans)
            out.diagnostics = {"method": "icp", "iterations": iters}
            return out
        src_pts, tgt_pts = correspondences.src_points, correspondences.tgt_points
        weights = correspondences.confidence if cfg.use_confidence else torch.ones_like(src_pts[:, 0])
        diagnostics = {"method": "procrustes", "num_correspondences": len(correspondences)}
        if cfg.ransac:
            found = ransac_rigid(src_pts, tgt_pts, inlier_thresh=cfg.inlier_thresh, max_iters=cfg.ransac_iters,
                                 seed=self.seed)
            mask = found.inlier_mask.to(src_pts.device)
            diagnostics.update(method="ransac+procrustes", num_inliers=int(mask.sum()))
            if int(mask.sum()) >= 3:
                weights = weights * mask.to(weights.dtype)
        fit = weighted_procrustes(src_pts, tgt_pts, weights)
        out = RigidDeformation(fit.rot.to(pair.src.dtype), fit.trans.to(pair.src.dtype))
        diagnostics["degenerate"] = bool(torch.as_tensor(fit.degenerate).any())
        out.diagnostics = diagnostics
        return out


@dataclass
class IDWConfig:
    k: int = 3
    """Nearest anchors per query (Lepard NFMR: 3)."""
    radius: Optional[float] = 0.1
    """Anchors farther than this (metres) count as distance 1e10 (Lepard NFMR: 0.1); None: no rule."""
    min_confidence: float = 0.0
    """Ignore correspondences below this confidence."""


class IDWBackend:
    """Dense flow interpolated from the sparse correspondences alone (no optimisation)."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(IDWConfig, options, "backend")

    def fit(self, pair: PointCloudPair, correspondences: Optional[Correspondences]) -> IDWDeformation:
        if correspondences is None:
            raise InputError("--backend idw", "back-end 'idw' interpolates correspondences; choose a matcher other than 'none'")
        keep = correspondences.confidence >= self.cfg.min_confidence
        corr = correspondences.select(keep)
        out = IDWDeformation.from_anchors(corr.src_points, corr.tgt_points - corr.src_points, self.cfg.k, self.cfg.radius)
        out.diagnostics = {"num_anchors": len(corr)}
        if len(corr) == 0:
            warnings.warn("idw back-end: no correspondences left; the flow is zero")
        return out
