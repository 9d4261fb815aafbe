"""Typed values that flow between the pipeline stages.

Conventions (see DESIGN.md): ``src``/``tgt`` everywhere, metres, and the 4DMatch relation
``R · (s_pc + s2t_flow) + t ≈ t_pc``. Point tensors are ``(N, 3)`` float; index tensors are
``(K,)`` int64.
"""

from __future__ import annotations

import importlib
import os
import pickle
import warnings
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
import torch

from .fsutil import to_plain

__all__ = [
    "MeshData",
    "Landmarks",
    "PointCloudPair",
    "Correspondences",
    "Deformation",
    "RegistrationResult",
    "load_deformation",
]


@dataclass
class MeshData:
    """Mesh attributes carried alongside a cloud so that the warped mesh can be exported intact.

    Fields:
        faces: (F, 3) int64 vertex indices, in the file's order.
        uv: (V, 2) float texture coordinates per vertex, or None.
        vertex_normals: (V, 3) float, or None (they are recomputed after warping).
        trimesh: the trimesh object as loaded (``process=False``), kept for exporters that need
            materials; may be None.
    """

    faces: np.ndarray
    uv: Optional[np.ndarray] = None
    vertex_normals: Optional[np.ndarray] = None
    trimesh: Any = None


@dataclass
class Landmarks:
    """User landmarks: source point ``src_idx[k]`` should land on ``tgt_points[k]``.

    Fields:
        src_idx: (K,) int64 indices into ``pair.src``.
        tgt_points: (K, 3) float positions in the target's frame (given, or the target points named by index).
        tgt_idx: (K,) int64 index into ``pair.tgt`` of the named (or the nearest) target point.
        source: where they came from (a file path, or ``<array (K, C)>``).
    """

    src_idx: torch.Tensor
    tgt_points: torch.Tensor
    tgt_idx: torch.Tensor
    source: str = ""

    def __len__(self) -> int:
        return int(self.src_idx.shape[0])

    def to(self, device: torch.device | str) -> "Landmarks":
        return Landmarks(self.src_idx.to(device), self.tgt_points.to(device), self.tgt_idx.to(device), self.source)


@dataclass
class PointCloudPair:
    """A source and a target cloud, with ground truth where it is known.

    Fields:
        src: (N, 3) float source points.
        tgt: (M, 3) float target points.
        name: identifier used in result rows, e.g. ``4DMatch/bear/cam1_0000_cam2_0010.npz``.
        src_mesh / tgt_mesh: faces and UVs when the input was a mesh (vertices are ``src``/``tgt``).
        gt_s2t_flow: (N, 3) non-rigid displacement applied before the rigid motion, or None.
        gt_rot: (3, 3) and gt_trans: (3,) rigid motion source -> target frame, or None.
        gt_correspondences: (K, 2) int64 [src_idx, tgt_idx] within 0.015 m (4DMatch), or None;
            defines the visible (``vis``) subset of source points.
        metric_index: (P,) int64 source indices used by NFMR, or None (then every point is used).
        meta: free-form provenance (file paths, overlap, ...).
        landmarks: user landmarks (:class:`Landmarks`, in this pair's frame), or None.
    """

    src: torch.Tensor
    tgt: torch.Tensor
    name: str = ""
    src_mesh: Optional[MeshData] = None
    tgt_mesh: Optional[MeshData] = None
    gt_s2t_flow: Optional[torch.Tensor] = None
    gt_rot: Optional[torch.Tensor] = None
    gt_trans: Optional[torch.Tensor] = None
    gt_correspondences: Optional[torch.Tensor] = None
    metric_index: Optional[torch.Tensor] = None
    meta: dict = field(default_factory=dict)
    landmarks: Optional[Landmarks] = None

    def __post_init__(self) -> None:
        for label, pts in (("src", self.src), ("tgt", self.tgt)):
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise ValueError(f"{label} must be (N, 3), got {tuple(pts.shape)}")
        if self.gt_s2t_flow is not None and self.gt_s2t_flow.shape != self.src.shape:
            raise ValueError(
                f"gt_s2t_flow must match src {tuple(self.src.shape)}, got {tuple(self.gt_s2t_flow.shape)}"
            )

    @property
    def has_gt(self) -> bool:
        return self.gt_s2t_flow is not None

    def gt_rigid(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(R (3, 3), t (3,)) of the ground truth; identity when only a flow is known."""
        dev, dt = self.src.device, self.src.dtype
        rot = self.gt_rot if self.gt_rot is not None else torch.eye(3, device=dev, dtype=dt)
        trans = self.gt_trans if self.gt_trans is not None else torch.zeros(3, device=dev, dtype=dt)
        return rot.to(dev, dt), trans.reshape(3).to(dev, dt)

    def gt_warp(self, points: torch.Tensor, s2t_flow: torch.Tensor) -> torch.Tensor:
        """R · (points + s2t_flow) + t: where ``points`` land in the target frame. (P, 3)."""
        rot, trans = self.gt_rigid()
        return (points + s2t_flow) @ rot.T + trans

    @property
    def gt_flow(self) -> Optional[torch.Tensor]:
        """Ground-truth scene flow in the target frame, R(s + s2t_flow) + t − s: (N, 3), or None."""
        if self.gt_s2t_flow is None:
            return None
        return self.gt_warp(self.src, self.gt_s2t_flow) - self.src

    @property
    def vis_mask(self) -> Optional[torch.Tensor]:
        """(N,) bool: source points listed in ``gt_correspondences`` (None without them)."""
        if self.gt_correspondences is None:
            return None
        mask = torch.zeros(self.src.shape[0], dtype=torch.bool, device=self.src.device)
        if self.gt_correspondences.numel():
            mask[self.gt_correspondences[:, 0].long()] = True
        return mask

    def to(self, device: torch.device | str) -> "PointCloudPair":
        def mv(x):
            return x.to(device) if isinstance(x, torch.Tensor) else x

        return PointCloudPair(
            src=mv(self.src), tgt=mv(self.tgt), name=self.name, src_mesh=self.src_mesh,
            tgt_mesh=self.tgt_mesh, gt_s2t_flow=mv(self.gt_s2t_flow), gt_rot=mv(self.gt_rot),
            gt_trans=mv(self.gt_trans), gt_correspondences=mv(self.gt_correspondences),
            metric_index=mv(self.metric_index), meta=dict(self.meta),
            landmarks=None if self.landmarks is None else self.landmarks.to(device),
        )


@dataclass(frozen=True)
class Correspondences:
    """Putative matches between source and target.

    Fields:
        src_idx: (K,) int64 index into ``pair.src`` of the input point nearest to each source
            landmark (matchers that work on superpoints map them back to input points).
        tgt_idx: (K,) int64 index into ``pair.tgt``, likewise.
        src_points: (K, 3) float exact source landmark positions (superpoints or input points).
        tgt_points: (K, 3) float exact target landmark positions.
        confidence: (K,) float in [0, 1].
        meta: provenance (matcher name, threshold, steps, ...).
    """

    src_idx: torch.Tensor
    tgt_idx: torch.Tensor
    src_points: torch.Tensor
    tgt_points: torch.Tensor
    confidence: torch.Tensor
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        k = self.src_idx.shape[0]
        shapes = {
            "tgt_idx": (self.tgt_idx.shape, (k,)),
            "src_points": (self.src_points.shape, (k, 3)),
            "tgt_points": (self.tgt_points.shape, (k, 3)),
            "confidence": (self.confidence.shape, (k,)),
        }
        for label, (got, want) in shapes.items():
            if tuple(got) != want:
                raise ValueError(f"Correspondences.{label} must be {want}, got {tuple(got)}")

    def __len__(self) -> int:
        return int(self.src_idx.shape[0])

    @classmethod
    def empty(cls, like: torch.Tensor, **meta) -> "Correspondences":
        idx = torch.zeros(0, dtype=torch.long, device=like.device)
        pts = torch.zeros(0, 3, dtype=like.dtype, device=like.device)
        conf = torch.zeros(0, dtype=like.dtype, device=like.device)
        return cls(idx, idx.clone(), pts, pts.clone(), conf, dict(meta))

    def select(self, mask: torch.Tensor) -> "Correspondences":
        """The subset where ``mask`` (K,) bool is true."""
        return Correspondences(
            self.src_idx[mask], self.tgt_idx[mask], self.src_points[mask],
            self.tgt_points[mask], self.confidence[mask], dict(self.meta),
        )


class Deformation(torch.nn.Module):
    """A continuous deformation: warps any (P, 3) points from the source into the target frame.

    Subclasses implement :meth:`warp` and :meth:`init_kwargs` (plain values that rebuild an empty
    instance; the learnt part lives in the ``state_dict``). ``diagnostics`` is a plain dict the
    fitting code fills (iterations, losses, fallbacks) and is saved with the deformation.
    """

    def __init__(self) -> None:
        super().__init__()
        self.diagnostics: dict = {}

    def warp(self, points: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.warp(points)

    def init_kwargs(self) -> dict:
        return {}

    def save(self, path: str | os.PathLike) -> None:
        """Write ``{class, init_kwargs, state_dict, diagnostics}``; atomic (temporary name, rename)."""
        cls = type(self)
        payload = {
            "class": f"{cls.__module__}:{cls.__qualname__}",
            "init_kwargs": self.init_kwargs(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "diagnostics": to_plain(self.diagnostics),
        }
        path = os.fspath(path)
        tmp = path + ".tmp"
        torch.save(payload, tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> "Deformation":
        return load_deformation(path, map_location)


def _deformation_packages() -> set[str]:
    """Top-level packages a saved deformation's class may come from: this project's and the back-end plugins'."""
    from importlib import metadata

    packages = {"nonrigid", "ndp", "diffpcr"}
    for ep in metadata.entry_points(group="nonrigid.backends"):
        packages.add(ep.value.split(":")[0].split(".")[0])
    return packages


def deformation_class(name: str, what: str = "saved deformation") -> type:
    """The :class:`Deformation` subclass ``name`` (``module:qualname``) names, importing only from this project's
    and the installed back-ends' packages; ValueError otherwise (``what`` starts the message)."""
    module_name, _, qualname = name.partition(":")
    if module_name.split(".")[0] not in _deformation_packages():
        # importing an arbitrary module named by a file would run that module's code
        raise ValueError(f"{what} names a class outside the installed back-ends: {name!r}")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"{what} names an unknown class {name!r}") from exc
    if not (isinstance(obj, type) and issubclass(obj, Deformation)):
        raise ValueError(f"{name!r} is not a Deformation")
    return obj


def load_deformation(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Deformation:
    """Rebuild a saved :class:`Deformation` without re-running the code that fitted it.

    Raises:
        ValueError: the file is not a saved deformation, or names a class that is not one.
    """
    try:
        with warnings.catch_warnings():  # torch's notes on pickle protocols are not the user's concern
            warnings.simplefilter("ignore")
            payload = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError("not a saved deformation: it holds Python objects other than tensors and plain values "
                         "(a general pickle; nothing in it was run)") from None
    except Exception as exc:  # not a zip/pickle, a truncated file, ...
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"not a saved deformation ({type(exc).__name__}: {first[:160]})") from None
    if not isinstance(payload, dict) or "class" not in payload or "state_dict" not in payload:
        raise ValueError("not a saved deformation (missing 'class' or 'state_dict')")
    obj = deformation_class(str(payload["class"]), "saved deformation")
    qualname = str(payload["class"]).partition(":")[2]
    state = payload["state_dict"]
    if isinstance(state, dict) and any(isinstance(v, torch.Tensor) and v.is_floating_point()
                                       and not bool(torch.isfinite(v).all()) for v in state.values()):
        raise ValueError("not a usable deformation: its parameters hold NaN or infinite values")
    try:
        deformation = obj(**dict(payload.get("init_kwargs") or {}))
        deformation.load_state_dict(payload["state_dict"])
        deformation.diagnostics = dict(payload.get("diagnostics") or {})
    except Exception as exc:  # wrong arguments or tensors for that class: another model's checkpoint
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"not a saved {qualname} ({type(exc).__name__}: {first[:160]})") from None
    return deformation.to(map_location)


@dataclass
class RegistrationResult:
    """Everything one pipeline run produced.

    Fields:
        pair: the input pair.
        correspondences: the matcher's output (possibly empty).
        deformation: the fitted deformation.
        flow: (N, 3) predicted scene flow at every source point (warped − src).
        metrics: EPE/AccS/... when ground truth is present, else None.
        timings: seconds per stage.
        diagnostics: counts, fallbacks and other facts worth reporting.
    """

    pair: PointCloudPair
    correspondences: Correspondences
    deformation: Deformation
    flow: torch.Tensor
    metrics: Optional[dict] = None
    timings: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)

    @property
    def warped_src(self) -> torch.Tensor:
        return self.pair.src + self.flow
