"""Simple deformations: identity, rigid, and inverse-distance-weighted flow from sparse anchors."""

from __future__ import annotations

import torch

from .flow import idw_interpolate
from .types import Deformation

__all__ = ["IdentityDeformation", "RigidDeformation", "IDWDeformation"]


def _check_points(points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {tuple(points.shape)}")


class IdentityDeformation(Deformation):
    """x' = x: the 'do nothing' baseline (EPE = mean ground-truth flow)."""

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        _check_points(points)
        return points.clone()


class RigidDeformation(Deformation):
    """x' = R x + t with rot: (3, 3), trans: (3,)."""

    def __init__(self, rot: torch.Tensor | None = None, trans: torch.Tensor | None = None) -> None:
        super().__init__()
        self.register_buffer("rot", torch.eye(3) if rot is None else rot.detach().clone().reshape(3, 3))
        self.register_buffer("trans", torch.zeros(3) if trans is None else trans.detach().clone().reshape(3))

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        _check_points(points)
        rot, trans = self.rot.to(points), self.trans.to(points)
        return points @ rot.T + trans


class IDWDeformation(Deformation):
    """Dense flow interpolated from sparse anchors (Lepard's NFMR interpolation, docs/NDP.md §N6).

    anchors: (K, 3) source landmark positions; motions: (K, 3) their displacements. A query point
    moves by the inverse-distance-weighted mean of its ``k`` nearest anchors' motions; neighbours
    beyond ``radius`` count as distance 1e10 (``radius=None``: no radius rule).
    """

    def __init__(self, num_anchors: int = 0, k: int = 3, radius: float | None = 0.1) -> None:
        super().__init__()
        self.k = int(k)
        self.radius = radius
        self.register_buffer("anchors", torch.zeros(int(num_anchors), 3))
        self.register_buffer("motions", torch.zeros(int(num_anchors), 3))

    @classmethod
    def from_anchors(cls, anchors: torch.Tensor, motions: torch.Tensor, k: int = 3,
                     radius: float | None = 0.1) -> "IDWDeformation":
        if anchors.shape != motions.shape or anchors.ndim != 2 or anchors.shape[1] != 3:
            raise ValueError(f"anchors and motions must both be (K, 3), got {tuple(anchors.shape)}, {tuple(motions.shape)}")
        out = cls(anchors.shape[0], k, radius)
        out.anchors = anchors.detach().clone()
        out.motions = motions.detach().clone()
        return out

    def init_kwargs(self) -> dict:
        return {"num_anchors": int(self.anchors.shape[0]), "k": self.k, "radius": self.radius}

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        _check_points(points)
        motions = idw_interpolate(points, self.anchors.to(points), self.motions.to(points),
                                  k=self.k, radius=self.radius)
        return points + motions
