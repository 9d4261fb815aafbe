"""The normalise stage: the user's units and pose in, the models' frame inside, the user's frame out.

The network and NDP constants are metric and were set on objects 0.5-2 m across. A pair is mapped into
an internal frame by ``x_internal = scale · x_user`` (``scale`` from the units, :func:`resolve_units`), and
the rigid initialisation (nonrigid/pose.py) then moves the *target* into the source's frame, so the
matcher and the back-end see the source where the user put it. Every output is mapped back:
:class:`FramedDeformation` warps user points to user points, ``R · D(scale · x) + t`` divided by
``scale``. Metrics are computed in metres (the paper's protocol): for a 4DMatch .npz pair, metres are
the file's units and nothing is rescaled.

Units rule (``normalize.units``, ``--units``): ``m``, ``cm``, ``mm`` say what the files are in;
``auto`` (the default) keeps metres when the source's largest bounding-box side is between 0.05 and 20,
and otherwise picks centimetres or millimetres, whichever puts that side nearer 0.7 m (on a log scale),
with a warning naming the guess. ``normalize.extent`` (metres, default off) rescales instead so that the
source's largest side is that long, for objects far from the trained sizes.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional

import torch

from .errors import InputError
from .types import Deformation, Landmarks, PointCloudPair

__all__ = ["NormalizeConfig", "UNIT_SCALES", "largest_side", "resolve_units", "scale_pair", "move_target",
           "FramedDeformation"]

UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Metres per unit."""
METRE_RANGE = (0.05, 20.0)
"""``auto`` keeps metres when the source's largest side (in file units) lies in this range."""
TYPICAL_SIDE_M = 0.7
"""``auto`` otherwise picks the unit that puts the largest side nearest this (log scale)."""
TRAINED_SIDE_M = (0.2, 5.0)
"""A warning says a scan is far from anything seen in training outside this range (metres)."""


@dataclass
class NormalizeConfig:
    units: str = "auto"
    """Units of the input files: auto, m, cm or mm (4DMatch .npz pairs are metres whatever this says)."""
    extent: Optional[float] = None
    """When set (metres), rescale so that the source's largest bounding-box side is this long, instead of
    converting units; outputs are mapped back all the same."""


def largest_side(points: torch.Tensor) -> float:
    """Largest side of the axis-aligned bounding box of (N, 3) points."""
    if points.numel() == 0:
        return 0.0
    return float((points.max(0).values - points.min(0).values).max())


def resolve_units(side: float, cfg: NormalizeConfig, metric_file: bool = False) -> dict:
    """``{"units", "scale", "guessed", "side_input", "side_m"}`` for a source whose largest side is ``side``.

    ``scale`` maps file units to the internal frame (metres, or the ``extent`` rescale). Warns when the
    units were guessed as other than metres and when the metric size is far from the trained sizes.
    """
    if cfg.units not in ("auto", *UNIT_SCALES):
        raise InputError("--units", f"expected auto, m, cm or mm, got {cfg.units!r}")
    if cfg.extent is not None and not (math.isfinite(cfg.extent) and cfg.extent > 0):
        raise InputError("--set normalize.extent", f"must be a positive length in metres, got {cfg.extent!r}")
    guessed = False
    if metric_file:
        units = "m"
    elif cfg.units != "auto":
        units = cfg.units
    elif side <= 0 or METRE_RANGE[0] <= side <= METRE_RANGE[1]:
        units = "m"
    else:
        guessed = True
        units = min(("cm", "mm"), key=lambda u: abs(math.log10(side * UNIT_SCALES[u] / TYPICAL_SIDE_M)))
    side_m = side * UNIT_SCALES[units]
    scale = UNIT_SCALES[units]
    if cfg.extent is not None and side > 0:
        scale = cfg.extent / side
    if guessed:
        warnings.warn(f"the source's largest side is {side:.4g} file units: assumed {units} ({side_m:.3g} m); "
                      "pass --units m|cm|mm to say otherwise", stacklevel=2)
    if side > 0 and cfg.extent is None and not TRAINED_SIDE_M[0] <= side_m <= TRAINED_SIDE_M[1]:
        warnings.warn(f"the source is {side_m:.3g} m across, far from the 0.5-2 m objects the models were set on "
                      "(check --units, or try --set normalize.extent=1.0)", stacklevel=2)
    return {"units": units, "scale": scale, "guessed": guessed, "side_input": side, "side_m": side_m,
            "extent": cfg.extent}


def scale_pair(pair: PointCloudPair, scale: float) -> PointCloudPair:
    """The pair with every length multiplied by ``scale`` (points, ground-truth flow and translation)."""
    if scale == 1.0:
        return pair

    def mul(x):
        return None if x is None else x * scale

    landmarks = pair.landmarks
    if landmarks is not None:
        landmarks = Landmarks(landmarks.src_idx, landmarks.tgt_points * scale, landmarks.tgt_idx, landmarks.source)
    return PointCloudPair(src=pair.src * scale, tgt=pair.tgt * scale, name=pair.name, src_mesh=pair.src_mesh,
                          tgt_mesh=pair.tgt_mesh, gt_s2t_flow=mul(pair.gt_s2t_flow), gt_rot=pair.gt_rot,
                          gt_trans=mul(pair.gt_trans), gt_correspondences=pair.gt_correspondences,
                          metric_index=pair.metric_index, meta=dict(pair.meta), landmarks=landmarks)


def move_target(pair: PointCloudPair, rot: torch.Tensor, trans: torch.Tensor) -> PointCloudPair:
    """The pair with its target mapped by the inverse of ``x -> rot · x + trans`` (target ≈ rot · source +
    trans), i.e. into the source's frame; the ground truth follows (R' = rotᵀ R, t' = rotᵀ (t − trans))."""
    rot = rot.to(pair.tgt)
    trans = trans.to(pair.tgt).reshape(3)
    tgt = (pair.tgt - trans) @ rot
    gt_rot = gt_trans = None
    if pair.gt_s2t_flow is not None:
        r0, t0 = pair.gt_rigid()
        gt_rot, gt_trans = rot.T @ r0, (t0 - trans) @ rot
    landmarks = pair.landmarks
    if landmarks is not None:  # target positions follow the target
        moved = (landmarks.tgt_points - trans.to(landmarks.tgt_points)) @ rot.to(landmarks.tgt_points)
        landmarks = Landmarks(landmarks.src_idx, moved, landmarks.tgt_idx, landmarks.source)
    return PointCloudPair(src=pair.src, tgt=tgt, name=pair.name, src_mesh=pair.src_mesh, tgt_mesh=pair.tgt_mesh,
                          gt_s2t_flow=pair.gt_s2t_flow, gt_rot=gt_rot, gt_trans=gt_trans,
                          gt_correspondences=pair.gt_correspondences, metric_index=pair.metric_index,
                          meta=dict(pair.meta), landmarks=landmarks)


class FramedDeformation(Deformation):
    """``x -> (rot · inner(scale · x) + trans) / scale``: a deformation fitted in the internal frame, used in
    the user's. ``rot`` (3, 3), ``trans`` (3,) in internal units; saved and loaded like any deformation."""

    def __init__(self, inner: Optional[Deformation] = None, scale: float = 1.0, rot: Optional[torch.Tensor] = None,
                 trans: Optional[torch.Tensor] = None, inner_class: str = "", inner_kwargs: Optional[dict] = None):
        super().__init__()
        if inner is None:  # rebuilt by load_deformation from init_kwargs, then the state dict fills it
            inner = _build_inner(inner_class, inner_kwargs or {})
        self.inner = inner
        self.scale = float(scale)
        self.register_buffer("rot", torch.eye(3) if rot is None else rot.detach().clone().reshape(3, 3).float())
        self.register_buffer("trans", torch.zeros(3) if trans is None else trans.detach().clone().reshape(3).float())
        self.diagnostics = dict(getattr(inner, "diagnostics", {}))

    def init_kwargs(self) -> dict:
        cls = type(self.inner)
        return {"scale": self.scale, "inner_class": f"{cls.__module__}:{cls.__qualname__}",
                "inner_kwargs": self.inner.init_kwargs()}

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        inner = self.inner.warp(points * self.scale)
        return (inner @ self.rot.to(inner).T + self.trans.to(inner)) / self.scale


def _build_inner(name: str, kwargs: dict) -> Deformation:
    """An empty inner deformation of the class ``name`` (module:qualname), resolved as load_deformation does."""
    from .types import deformation_class

    return deformation_class(name, "framed deformation")(**kwargs)
