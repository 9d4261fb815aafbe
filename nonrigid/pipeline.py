"""The staged pipeline: load → match → prune → deform → interpolate → refine → evaluate → export.

Stages are plain functions over typed values; :class:`Pipeline` calls them in order, times each
one and keeps the matcher (which may hold network weights) across pairs.

Configuration is one nested dict (YAML-compatible), resolved from the code defaults below, an
optional ``--config`` file and ``--set dotted.key=value`` overrides::

    matcher: {name: none, ...options of that matcher}
    pruner: {name: consistency, ...options of that pruner}
    backend: {name: ndp, ...options of that back-end}
    refine: {name: auto, ...options of that refiner}   # auto: arap for a mesh source, none for a cloud
    seed: 0
    device: cpu
    io: {max_points: 30000, gt: auto}
    eval: {...thresholds}
    export: {...}
"""

from __future__ import annotations

import copy
import os
import platform
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from . import __version__
from .config import apply_overrides, build_dataclass, deep_merge, load_yaml
from .devices import synchronize
from .errors import InputError, NumericalError, collect_warnings
from .fsutil import write_json
from .io import load_4dmatch_npz, load_pair, pair_seed
from .registry import build_backend, build_matcher, build_pruner, build_refiner
from .types import Correspondences, PointCloudPair, RegistrationResult

__all__ = [
    "DEFAULT_CONFIG",
    "IOConfig",
    "EvalConfig",
    "ExportConfig",
    "resolve_config",
    "Pipeline",
    "evaluate",
    "correspondence_metrics",
    "export_result",
    "ensure_writable_dir",
    "environment_versions",
    "pair_key",
    "pair_run_seed",
]

DEFAULT_CONFIG: dict = {
    # Diff-PCR with the shipped weights (diffpcr/weights/diffpcr_small.pt) feeding NDP; ``--matcher none`` gives
    # chamfer-only NDP without any learned component.
    "matcher": {"name": "diffpcr"},
    # Rejects matches inconsistent with a smooth deformation before the back-end sees them
    # (nonrigid/pruners.py); ``--pruner none`` passes every match through.
    "pruner": {"name": "consistency"},
    "backend": {"name": "ndp"},
    # After the deform stage, a mesh source is moved onto the target surface (nonrigid/refine.py); ``auto`` is
    # ``arap`` for a mesh source and ``none`` for a cloud, ``--refine none`` keeps the back-end's result.
    "refine": {"name": "auto"},
    "seed": 0,
    "device": "cpu",
    "io": {"max_points": 30000, "gt": "auto"},
    # Units and pose (nonrigid/normalize.py, nonrigid/pose.py): both leave a pair in metres and in pose
    # exactly as it is; a 4DMatch .npz pair is metres and skips the rigid initialisation by default.
    "normalize": {"units": "auto"},
    "rigid_init": {"method": "default"},
    "eval": {},
    "export": {},
}


@dataclass
class IOConfig:
    max_points: Optional[int] = 30000
    """Random cap on points per cloud for 4DMatch pairs (flow subsampled with the same indices)."""
    gt: str = "auto"
    """Two input files: 'auto' = index-aligned ground truth when both are meshes with identical
    faces (a mesh sequence), 'index' = always (equal counts), 'none' = never."""


@dataclass
class EvalConfig:
    acc_strict: float = 0.025
    """AccS threshold, metres and relative (OR), docs/NDP.md §N5."""
    acc_relaxed: float = 0.05
    """AccR threshold, metres and relative (OR)."""
    outlier: float = 0.3
    """Outlier: relative error above this."""
    match_thresh: float = 0.04
    """IR and NFMR success radius in metres (docs/NDP.md §N6)."""
    nfmr_radius: float = 0.1
    """NFMR interpolation: anchors beyond this count as 1e10 away."""


@dataclass
class ExportConfig:
    preview: bool = True
    """Render preview.png off-screen with pyvista."""
    mesh_name: str = "warped_source.ply"
    """File name (and so format: .ply .obj .glb ...) of the warped source."""


def resolve_config(
    config_file: str | os.PathLike | None = None,
    overrides: tuple[str, ...] | list[str] = (),
    *,
    matcher: str | None = None,
    backend: str | None = None,
    pruner: str | None = None,
    refine: str | None = None,
    seed: int | None = None,
    device: str | None = None,
    base: dict | None = None,
) -> dict:
    """Defaults ← ``base`` ← config file ← command-line flags ← ``--set`` overrides, validated."""
    config = copy.deepcopy(DEFAULT_CONFIG)
    if base:
        config = deep_merge(config, base)
    if config_file is not None:
        config = deep_merge(config, load_yaml(config_file))
    for key, value in (("seed", seed), ("device", device)):
        if value is not None:
            config[key] = value
    if matcher is not None:
        config["matcher"] = {"name": matcher} if config["matcher"].get("name") != matcher else config["matcher"]
    if backend is not None:
        config["backend"] = {"name": backend} if config["backend"].get("name") != backend else config["backend"]
    if pruner is not None:
        config["pruner"] = {"name": pruner} if config["pruner"].get("name") != pruner else config["pruner"]
    if refine is not None:
        config["refine"] = {"name": refine} if config["refine"].get("name") != refine else config["refine"]
    apply_overrides(config, overrides)
    unknown = sorted(set(config) - set(DEFAULT_CONFIG))
    if unknown:
        raise InputError("--config/--set", f"unknown top-level key(s): {', '.join(unknown)}")
    for section in ("matcher", "pruner", "backend", "refine"):
        if not isinstance(config[section], dict) or not config[section].get("name"):
            raise InputError("--config/--set", f"{section} must be a mapping with a 'name'")
    if config["device"] not in ("cpu", "cuda") and not str(config["device"]).startswith("cuda:"):
        raise InputError("--device", f"expected cpu or cuda, got {config['device']!r}")
    if str(config["device"]).startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", "CUDA was asked for but torch sees no CUDA device")
    if not isinstance(config["seed"], int):
        raise InputError("--seed", f"expected an integer, got {config['seed']!r}")
    # Type-check the pipeline's own sections now, so bad values fail before any work.
    build_dataclass(IOConfig, config["io"], "io")
    from .normalize import NormalizeConfig
    from .pose import RigidInitConfig

    build_dataclass(NormalizeConfig, config["normalize"], "normalize")
    build_dataclass(RigidInitConfig, config["rigid_init"], "rigid_init")
    build_dataclass(EvalConfig, config["eval"], "eval")
    build_dataclass(ExportConfig, config["export"], "export")
    return config


def _plugin_options(section: dict) -> dict:
    return {k: v for k, v in section.items() if k != "name"}


class Pipeline:
    """Runs the stages for one pair at a time with a resolved ``config`` (see :func:`resolve_config`)."""

    def __init__(self, config: dict) -> None:
        self.config = config
        self.device = torch.device(config["device"])
        self.io_cfg = build_dataclass(IOConfig, config["io"], "io")
        self.eval_cfg = build_dataclass(EvalConfig, config["eval"], "eval")
        self.matcher_name = config["matcher"]["name"]
        self.backend_name = config["backend"]["name"]
        self.pruner_name = config["pruner"]["name"]
        self.matcher = build_matcher(self.matcher_name, _plugin_options(config["matcher"]),
                                     device=self.device, seed=config["seed"])
        self.pruner = build_pruner(self.pruner_name, _plugin_options(config["pruner"]), device=self.device,
                                   seed=config["seed"])
        # Fail on bad back-end options now rather than after matching.
        build_backend(self.backend_name, _plugin_options(config["backend"]), device=self.device, seed=config["seed"])
        self.refine_name = config["refine"]["name"]
        self.refiners = {name: build_refiner(name, _plugin_options(config["refine"]) if name != "none" else {},
                                             device=self.device, seed=config["seed"])
                         for name in _refiner_names(self.refine_name)}

    def load(self, source=None, target=None, pair=None) -> PointCloudPair:
        """The pair of ``run`` (``source``/``target`` files or a 4DMatch ``pair`` .npz) and of ``eval``.

        A 4DMatch pair is named :func:`pair_key` of its path, so its point subsample (and the seeds the
        stages derive from ``pair.name``) are the same whichever command or data folder loads it.
        """
        if pair is not None and source is None and target is None and Path(pair).suffix.lower() == ".npz":
            return load_4dmatch_npz(pair, max_points=self.io_cfg.max_points, seed=self.config["seed"],
                                    name=pair_key(pair))
        return load_pair(source, target, pair, max_points=self.io_cfg.max_points, seed=self.config["seed"],
                         gt=self.io_cfg.gt)

    def run(self, pair: PointCloudPair, seed: int | None = None) -> RegistrationResult:
        """match → prune → deform → interpolate → evaluate. ``seed`` defaults to the config's seed.

        ``result.correspondences`` are the pruned matches the back-end used; the metrics' IR / NFMR are
        those of the matcher's raw output (the paper's matcher metrics) and ``metrics["pruned"]`` those
        of the pruned set. ``diagnostics['warnings']`` lists the warnings for the user: the input's
        (``pair.meta``) and those the stages issued. A stage whose values turn non-finite raises
        :class:`~nonrigid.errors.NumericalError` naming it; nothing non-finite travels on.
        """
        return self._with_warnings(pair, lambda: self._match_and_register(pair, seed))

    def register(self, pair: PointCloudPair, corr: Optional[Correspondences], seed: int | None = None,
                 timings: Optional[dict] = None) -> RegistrationResult:
        """prune → deform → interpolate → evaluate for correspondences made elsewhere (None: none at all).

        ``run`` does this after its matcher; benchmarks call it with correspondences they built
        (e.g. contaminated ground truth). Warnings and errors as in :meth:`run`.
        """
        return self._with_warnings(pair, lambda: self._register(pair, corr, seed, timings))

    @staticmethod
    def _with_warnings(pair: PointCloudPair, stages) -> RegistrationResult:
        caught: list[str] = list(pair.meta.get("warnings", []))
        with collect_warnings(caught):
            result = stages()
        result.diagnostics["warnings"] = caught
        return result

    def _match_and_register(self, pair: PointCloudPair, seed: int | None) -> RegistrationResult:
        seed = self.config["seed"] if seed is None else seed
        pair = pair.to(self.device)
        frame, timings = self._frame(pair, seed)
        if frame["scale"] == 1.0 and frame["pose"] is None:  # already in the models' frame: exactly as before
            result, _ = self._match_then_register(pair, seed, timings)
            result.diagnostics.update(frame["diagnostics"])
            return _with_mesh_quality(result, frame["metres_per_unit"])
        from .normalize import move_target

        inner = frame["scaled"]
        if frame["pose"] is not None:
            inner = move_target(inner, *frame["pose"])
        result = self._to_user_frame(pair, *self._match_then_register(inner, seed, timings), frame)
        return _with_mesh_quality(result, frame["metres_per_unit"])

    def _frame(self, pair: PointCloudPair, seed: int) -> tuple[dict, dict]:
        """The normalise and rigid-init stages: ``({"scale", "metres_per_unit", "pose", "scaled", "diagnostics"},
        timings)``; ``scaled`` is the pair in the internal units (``pair`` itself when the scale is 1).

        ``pose`` is None or (R, t) with target ≈ R · source + t in the scaled frame (nonrigid/normalize.py,
        nonrigid/pose.py).
        """
        from .normalize import NormalizeConfig, UNIT_SCALES, largest_side, resolve_units, scale_pair
        from .pose import RigidInitConfig, rigid_init

        metric_file = pair.meta.get("format") == "4dmatch"
        t0 = time.perf_counter()
        units = resolve_units(largest_side(pair.src), build_dataclass(NormalizeConfig, self.config["normalize"],
                                                                      "normalize"), metric_file=metric_file)
        timings = {"normalize": time.perf_counter() - t0}
        rigid_cfg = build_dataclass(RigidInitConfig, self.config["rigid_init"], "rigid_init")
        method = rigid_cfg.method if rigid_cfg.method != "default" else ("none" if metric_file else "auto")
        t0 = time.perf_counter()
        scaled = scale_pair(pair, units["scale"])
        pose, rigid_diag = rigid_init(scaled.src, scaled.tgt, rigid_cfg, seed=seed, method=method)
        timings["rigid_init"] = time.perf_counter() - t0
        frame = {"scale": units["scale"], "metres_per_unit": UNIT_SCALES[units["units"]], "pose": pose,
                 "scaled": scaled,
                 "diagnostics": {"normalize": units, "rigid_init": rigid_diag}}
        return frame, timings

    def _to_user_frame(self, pair: PointCloudPair, inner: RegistrationResult, raw: Optional[Correspondences],
                       frame: dict) -> RegistrationResult:
        """The result of the fit in the internal frame, as the user's: deformation, flow, correspondences and
        metrics (in metres, against the user pair's own ground truth)."""
        from .normalize import FramedDeformation, scale_pair

        scale = frame["scale"]
        rot, trans = frame["pose"] if frame["pose"] is not None else (torch.eye(3), torch.zeros(3))
        deformation = FramedDeformation(inner.deformation, scale, rot.to(pair.src), trans.to(pair.src))
        t0 = time.perf_counter()
        with torch.no_grad():
            # deformation.warp(pair.src) from the inner fit's own warp of every source point (inner.pair.src is
            # scale · pair.src), without a second pass of the back-end over all of them
            inner_warped = inner.pair.src + inner.flow
            flow = (inner_warped @ deformation.rot.to(inner_warped).T + deformation.trans.to(inner_warped)) / scale
            flow = flow.to(pair.src) - pair.src
        timings = dict(inner.timings)
        timings["interpolate"] = timings.get("interpolate", 0.0) + time.perf_counter() - t0
        if not torch.isfinite(flow).all():
            raise NumericalError("interpolate", f"{pair.name}: the fitted deformation produced non-finite flow")

        def to_user(corr: Correspondences) -> Correspondences:
            r, t = rot.to(corr.tgt_points), trans.to(corr.tgt_points)
            return Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points / scale,
                                   (corr.tgt_points @ r.T + t) / scale, corr.confidence, dict(corr.meta))

        kept_user = to_user(inner.correspondences)
        t0 = time.perf_counter()
        mpu = frame["metres_per_unit"]
        metric_pair = scale_pair(pair, mpu)
        metrics = None
        if inner.metrics is not None:
            metrics = evaluate(metric_pair, flow * mpu, None, self.eval_cfg)
            if raw is not None:
                metrics.update(correspondence_metrics(metric_pair, _scaled(to_user(raw), mpu), self.eval_cfg))
                metrics["pruned"] = correspondence_metrics(metric_pair, _scaled(kept_user, mpu), self.eval_cfg)
            else:
                metrics.update({"IR": None, "NFMR": None, "num_correspondences": 0})
        timings["evaluate"] = timings.get("evaluate", 0.0) + time.perf_counter() - t0
        diagnostics = dict(inner.diagnostics)
        diagnostics.update(frame["diagnostics"])
        t0 = time.perf_counter()
        diagnostics.update(chamfer_diagnostics(metric_pair.src, metric_pair.src + flow * mpu, metric_pair.tgt,
                                               diagnostics.get("seed", 0)))
        timings["diagnostics"] = timings.get("diagnostics", 0.0) + time.perf_counter() - t0
        return RegistrationResult(pair=pair, correspondences=kept_user, deformation=deformation, flow=flow,
                                  metrics=metrics, timings=timings, diagnostics=diagnostics)

    def _match_then_register(self, pair: PointCloudPair, seed: int,
                             timings: dict) -> tuple[RegistrationResult, Optional[Correspondences]]:
        """match → prune → deform → ... on ``pair``: (the result, the matcher's raw correspondences or None)."""
        torch.manual_seed(seed)
        t0 = time.perf_counter()
        with torch.no_grad():
            corr = self.matcher.match(pair)
        synchronize(self.device)
        match_seconds = time.perf_counter() - t0
        uses_matches = getattr(self.matcher, "produces_matches", True)
        raw = corr if uses_matches else None
        return self._register(pair, raw, seed, timings={**timings, "match": match_seconds}), raw

    def _refine(self, pair: PointCloudPair, deformation, flow: torch.Tensor, timings: dict,
                diagnostics: dict) -> tuple:
        """The refine stage (nonrigid/refine.py) on the deform stage's ``flow`` (N, 3): (deformation, flow), both
        the refined ones when a refiner ran (a :class:`~nonrigid.refine.RefinedDeformation` reproduces the refined
        source vertices), else as they came. Records ``timings["refine"]`` and ``diagnostics["refine"]``."""
        from .refine import RefinedDeformation

        name = _resolve_refiner(self.refine_name, pair)
        if name == "none":
            diagnostics["refine"] = {"name": "none"}
            return deformation, flow
        t0 = time.perf_counter()
        warped = pair.src + flow
        with torch.no_grad():
            refined, info = self.refiners[name].refine(pair, warped)
        timings["refine"] = time.perf_counter() - t0
        diagnostics["refine"] = {"name": name, **info}
        if info.get("skipped"):
            warnings.warn(f"refine {name}: skipped ({info['skipped']})")
        if refined is warped:
            return deformation, flow
        if not torch.isfinite(refined).all():
            raise NumericalError("refine", f"{pair.name}: the refinement produced non-finite vertices")
        return RefinedDeformation(deformation, pair.src, refined - warped), refined - pair.src

    def _register(self, pair: PointCloudPair, corr: Optional[Correspondences], seed: int | None,
                  timings: Optional[dict]) -> RegistrationResult:
        seed = self.config["seed"] if seed is None else seed
        torch.manual_seed(seed)
        pair = pair.to(self.device)
        timings = dict(timings or {})
        diagnostics: dict = {"seed": seed}
        info = getattr(self.matcher, "info", None)  # optional plugin method: weights, settings
        diagnostics["matcher"] = {"name": self.matcher_name, **(info() if callable(info) else {})}
        uses_matches = corr is not None
        if corr is None:
            corr = Correspondences.empty(pair.src, matcher=self.matcher_name)
        diagnostics["num_correspondences"] = len(corr)

        raw_corr = corr
        if uses_matches:
            _check_finite_correspondences(corr)
            corr = Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points.to(self.device),
                                   corr.tgt_points.to(self.device), corr.confidence.to(self.device), dict(corr.meta))
            t0 = time.perf_counter()
            with torch.no_grad():
                corr = self.pruner.prune(pair, corr)
            synchronize(self.device)
            timings["prune"] = time.perf_counter() - t0
            diagnostics["prune"] = dict(corr.meta.get("prune", {}))
            diagnostics["num_correspondences_kept"] = len(corr)
        pruned = corr
        if pair.landmarks is not None:  # the user's landmarks join after the pruner, which never drops them
            corr = _with_landmarks(corr if uses_matches else None, pair)
            diagnostics["num_landmarks"] = len(pair.landmarks)

        t0 = time.perf_counter()
        backend = build_backend(self.backend_name, _plugin_options(self.config["backend"]), device=self.device, seed=seed)
        deformation = backend.fit(pair, corr if uses_matches or pair.landmarks is not None else None)
        synchronize(self.device)
        timings["deform"] = time.perf_counter() - t0
        diagnostics["backend"] = dict(getattr(deformation, "diagnostics", {}))

        t0 = time.perf_counter()
        with torch.no_grad():
            flow = warp_points(deformation, pair.src) - pair.src
        synchronize(self.device)
        timings["interpolate"] = time.perf_counter() - t0
        if not torch.isfinite(flow).all():
            raise NumericalError("interpolate", f"{pair.name}: the fitted deformation produced non-finite flow")
        deformation, flow = self._refine(pair, deformation, flow, timings, diagnostics)

        t0 = time.perf_counter()
        metrics = evaluate(pair, flow, raw_corr if uses_matches else None, self.eval_cfg)
        if metrics is not None and uses_matches:
            metrics["pruned"] = correspondence_metrics(pair, pruned, self.eval_cfg)
        timings["evaluate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        diagnostics.update(chamfer_diagnostics(pair.src, pair.src + flow, pair.tgt, seed))
        timings["diagnostics"] = time.perf_counter() - t0
        return RegistrationResult(pair=pair, correspondences=corr, deformation=deformation, flow=flow,
                                  metrics=metrics, timings=timings, diagnostics=diagnostics)


def _scaled(corr: Correspondences, factor: float) -> Correspondences:
    if factor == 1.0:
        return corr
    return Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points * factor, corr.tgt_points * factor,
                           corr.confidence, dict(corr.meta))


def _refiner_names(name: str) -> list[str]:
    """The refiner plugins a ``refine.name`` may use: ``auto`` is ``arap`` for a mesh source, ``none`` otherwise."""
    return ["arap", "none"] if name == "auto" else [name]


def _resolve_refiner(name: str, pair: PointCloudPair) -> str:
    """``auto`` is ``arap`` for a mesh source (of any size: above ``refine.max_vertices`` it refines a proxy,
    :func:`nonrigid.refine.refine_mesh`), ``none`` for a cloud."""
    if name != "auto":
        return name
    if pair.src_mesh is None or not len(pair.src_mesh.faces):
        return "none"
    return "arap"


def _with_landmarks(corr: Optional[Correspondences], pair: PointCloudPair) -> Correspondences:
    """The back-end's correspondences: ``corr`` (None: none) with the pair's landmarks appended, confidence 1;
    ``meta["landmarks"]`` counts them (the last rows)."""
    lm = pair.landmarks
    src_idx = lm.src_idx.to(pair.src.device)
    points = pair.src.index_select(0, src_idx)
    landmarks = Correspondences(src_idx, lm.tgt_idx.to(pair.src.device), points, lm.tgt_points.to(points),
                                torch.ones(len(lm), dtype=points.dtype, device=points.device))
    if corr is None or len(corr) == 0:
        meta = {} if corr is None else dict(corr.meta)
        return Correspondences(landmarks.src_idx, landmarks.tgt_idx, landmarks.src_points, landmarks.tgt_points,
                               landmarks.confidence, {**meta, "landmarks": len(lm)})
    return Correspondences(torch.cat([corr.src_idx, landmarks.src_idx]), torch.cat([corr.tgt_idx, landmarks.tgt_idx]),
                           torch.cat([corr.src_points, landmarks.src_points.to(corr.src_points)]),
                           torch.cat([corr.tgt_points, landmarks.tgt_points.to(corr.tgt_points)]),
                           torch.cat([corr.confidence, landmarks.confidence.to(corr.confidence)]),
                           {**corr.meta, "landmarks": len(lm)})


def _with_mesh_quality(result: RegistrationResult, metres_per_unit: float) -> RegistrationResult:
    """``result`` with the mesh-quality report (:func:`nonrigid.meshops.mesh_quality`, lengths in metres) in
    ``diagnostics["mesh_quality"]`` and, when there are metrics, ``metrics["mesh_quality"]``; a cloud source has
    none. Its seconds go to ``timings["mesh_quality"]``."""
    from .meshops import mesh_quality

    pair = result.pair
    if pair.src_mesh is None or len(pair.src_mesh.faces) == 0:
        return result
    t0 = time.perf_counter()
    mpu = float(metres_per_unit)
    src = pair.src.detach().cpu().double().numpy() * mpu
    warped = result.warped_src.detach().cpu().double().numpy() * mpu
    tgt = pair.tgt.detach().cpu().double().numpy() * mpu
    lm_idx = lm_pts = None
    if pair.landmarks is not None:
        lm_idx = pair.landmarks.src_idx.cpu().numpy()
        lm_pts = pair.landmarks.tgt_points.detach().cpu().double().numpy() * mpu
    quality = mesh_quality(src, warped, np.asarray(pair.src_mesh.faces), tgt,
                           None if pair.tgt_mesh is None else np.asarray(pair.tgt_mesh.faces), lm_idx, lm_pts)
    result.diagnostics["mesh_quality"] = quality
    if result.metrics is not None:
        result.metrics["mesh_quality"] = quality
    result.timings["mesh_quality"] = time.perf_counter() - t0
    return result


WARP_CHUNK = 1 << 18
"""Points per call of ``deformation.warp`` in the interpolate stage (:func:`warp_points`)."""
DIAGNOSTIC_POINTS = 20_000
"""Points per cloud of the chamfer diagnostics (:func:`chamfer_diagnostics`)."""


def warp_points(deformation, points: torch.Tensor, chunk: int = WARP_CHUNK) -> torch.Tensor:
    """``deformation.warp(points)`` for any number of points: (P, 3) -> (P, 3), ``chunk`` points per call into one
    preallocated output, with a progress bar (:mod:`nonrigid.progress`). Back-ends chunk further inside as they need."""
    from .progress import bar

    if points.shape[0] <= chunk:
        return deformation.warp(points)
    out = torch.empty_like(points)
    with bar(desc="interpolate", total=points.shape[0], unit="pt", unit_scale=True) as progress:
        for start in range(0, points.shape[0], chunk):
            piece = points[start:start + chunk]
            out[start:start + piece.shape[0]] = deformation.warp(piece)
            progress.update(piece.shape[0])
    return out


def chamfer_diagnostics(src: torch.Tensor, warped: torch.Tensor, tgt: torch.Tensor, seed: int,
                        num_points: int = DIAGNOSTIC_POINTS) -> dict:
    """``{chamfer_before, chamfer_after}``: :func:`~nonrigid.metrics.chamfer_l1` of source → target and warped source
    → target, metres.

    On clouds above ``num_points`` both are computed on a fixed random subset of ``num_points`` source points (the
    same for before and after) and of ``num_points`` target points, drawn from a CPU generator seeded with
    ``seed``: an estimate of the full figure whose cost does not grow with the input (on 1.35 M points the exact
    value took minutes). Smaller clouds use every point.
    """
    from .metrics import chamfer_l1

    gen = torch.Generator().manual_seed(int(seed))

    def pick(n: int) -> Optional[torch.Tensor]:
        return None if n <= num_points else torch.randperm(n, generator=gen)[:num_points].sort().values

    s_idx, t_idx = pick(src.shape[0]), pick(tgt.shape[0])
    if s_idx is not None:
        src, warped = src[s_idx.to(src.device)], warped[s_idx.to(warped.device)]
    if t_idx is not None:
        tgt = tgt[t_idx.to(tgt.device)]
    return {"chamfer_before": float(chamfer_l1(src, tgt)), "chamfer_after": float(chamfer_l1(warped, tgt))}


def _check_finite_correspondences(corr: Correspondences) -> None:
    """NumericalError (stage 'match') when a matcher returned NaN or infinite points or confidences."""
    for label, values in (("confidence", corr.confidence), ("source points", corr.src_points),
                          ("target points", corr.tgt_points)):
        if values.numel() and not bool(torch.isfinite(values).all()):
            num_bad = int((~torch.isfinite(values.reshape(len(values), -1))).any(1).sum())
            raise NumericalError("match", f"the matcher returned {num_bad} correspondence(s) with non-finite {label}")


def evaluate(pair: PointCloudPair, flow: torch.Tensor, corr: Optional[Correspondences],
             cfg: EvalConfig | None = None) -> Optional[dict]:
    """The paper's metrics when the pair has ground truth, else None.

    Returns ``{EPE, AccS, AccR, Outlier, vis: {...} | None, occ: {...} | None, IR, NFMR,
    num_correspondences}`` with EPE in metres and the rest in percent; IR/NFMR are None without
    correspondences. AccS / AccR / Outlier use ``cfg``'s ``acc_strict`` / ``acc_relaxed`` / ``outlier``
    (the defaults are the paper's 0.025 / 0.05 / 0.3).
    """
    from .metrics import registration_metrics

    cfg = cfg or EvalConfig()
    if not pair.has_gt:
        return None
    gt_flow = pair.gt_flow
    sub = registration_metrics(flow, gt_flow, pair.vis_mask, strict=cfg.acc_strict, relaxed=cfg.acc_relaxed,
                               outlier=cfg.outlier)  # full / vis / occ, with the configured thresholds
    out: dict = dict(sub["full"])
    out["vis"], out["occ"] = sub["vis"], sub["occ"]
    out.update(correspondence_metrics(pair, corr, cfg))
    return out


def correspondence_metrics(pair: PointCloudPair, corr: Optional[Correspondences],
                           cfg: EvalConfig | None = None) -> dict:
    """``{IR, NFMR, num_correspondences}`` of ``corr`` against the pair's ground truth (IR / NFMR None without
    correspondences); the pair must have ground truth."""
    from .metrics import coarse_gt_target, inlier_ratio, nfmr

    cfg = cfg or EvalConfig()
    out: dict = {"IR": None, "NFMR": None, "num_correspondences": 0 if corr is None else len(corr)}
    if corr is not None:
        rot, trans = pair.gt_rigid()
        gt_tgt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
        out["IR"] = inlier_ratio(corr.src_points, corr.tgt_points, gt_tgt, thresh=cfg.match_thresh)
        idx = pair.metric_index if pair.metric_index is not None else torch.arange(pair.src.shape[0], device=pair.src.device)
        query = pair.src[idx]
        out["NFMR"] = nfmr(corr.src_points, corr.tgt_points, query, pair.gt_warp(query, pair.gt_s2t_flow[idx]),
                           thresh=cfg.match_thresh, radius=cfg.nfmr_radius)
    return out


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and prove it is writable; InputError otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise InputError(path, f"output folder cannot be written ({exc.strerror or exc})") from None
    return path


def environment_versions() -> dict:
    versions = {"nonrigid": __version__, "python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "platform": platform.platform()}
    for module in ("scipy", "open3d", "trimesh", "pyvista"):
        mod = sys.modules.get(module)
        if mod is not None:
            versions[module] = getattr(mod, "__version__", "?")
    return versions


def export_result(result: RegistrationResult, out_dir: str | os.PathLike, config: dict,
                  export_cfg: ExportConfig | None = None, extra_report: dict | None = None,
                  started: float | None = None) -> dict:
    """Write every artefact of ``run`` into ``out_dir`` (each file atomically). Returns name -> path.

    ``report.json``'s ``timings_s`` are ``result.timings`` (seconds per stage) plus ``export`` (the files other
    than the preview) and ``preview``; with ``started`` (a :func:`time.perf_counter` value: when the command
    began) also ``total``, the seconds from then to just before report.json is written, and ``unaccounted``,
    ``total`` minus the sum of the stages. ``result.timings`` is updated to what the report says.
    """
    from .export import write_correspondences, write_flow, write_geometry
    from .progress import bar, finish_timings

    export_cfg = export_cfg or build_dataclass(ExportConfig, config.get("export", {}), "export")
    out_dir = ensure_writable_dir(out_dir)
    pair = result.pair
    t0 = time.perf_counter()
    warped = result.warped_src.detach().cpu()
    written: dict[str, str] = {}

    with bar(desc="export", total=5, unit="file") as progress:
        mesh_path = out_dir / export_cfg.mesh_name
        written["warped_source"] = str(write_geometry(mesh_path, warped.numpy(), pair.src_mesh))
        progress.update()
        flow_path = out_dir / "flow.npy"
        write_flow(flow_path, result.flow.detach().cpu().numpy())
        written["flow"] = str(flow_path)
        progress.update()
        corr_path = out_dir / "correspondences.npz"
        write_correspondences(corr_path, _cpu_corr(result.correspondences), pair=pair.name,
                              matcher=config["matcher"]["name"])
        written["correspondences"] = str(corr_path)
        progress.update()
        deformation_path = out_dir / "deformation.pt"
        result.deformation.save(deformation_path)
        written["deformation"] = str(deformation_path)
        progress.update()
        if result.metrics is not None:
            write_json(out_dir / "metrics.json", result.metrics)
            written["metrics"] = str(out_dir / "metrics.json")
        progress.update()
    timings = dict(result.timings)
    timings["export"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    preview_note = "disabled"
    if export_cfg.preview:
        from .viz import render_preview

        errors = None
        if pair.has_gt:
            errors = (result.flow - pair.gt_flow).norm(dim=1).detach().cpu().numpy()
        try:
            render_preview(out_dir / "preview.png", pair.src.cpu().numpy(), pair.tgt.cpu().numpy(), warped.numpy(),
                           src_faces=None if pair.src_mesh is None else pair.src_mesh.faces,
                           tgt_faces=None if pair.tgt_mesh is None else pair.tgt_mesh.faces,
                           errors=errors, title=pair.name)
            written["preview"] = str(out_dir / "preview.png")
            preview_note = "written"
        except RuntimeError as exc:  # no OpenGL at all: say so, do not fail the registration
            preview_note = f"skipped: {exc}"
            warnings.warn(f"preview skipped: {exc}")
    timings["preview"] = time.perf_counter() - t0

    report = {
        "pair": pair.name,
        "inputs": {k: v for k, v in pair.meta.items() if isinstance(v, (str, int, float, bool))},
        "config": config,
        "seed": result.diagnostics.get("seed", config["seed"]),
        "device": str(pair.src.device),
        "versions": environment_versions(),
        "timings_s": timings,
        "diagnostics": {**result.diagnostics, "num_src_points": int(pair.src.shape[0]),
                        "num_tgt_points": int(pair.tgt.shape[0]), "preview": preview_note},
        "metrics": result.metrics,
        "outputs": written,
    }
    if extra_report:
        report.update(extra_report)
    report["timings_s"] = result.timings = finish_timings(timings, started)  # the last thing measured
    write_json(out_dir / "report.json", report)
    written["report"] = str(out_dir / "report.json")
    return written


def _cpu_corr(corr: Correspondences) -> Correspondences:
    return Correspondences(corr.src_idx.cpu(), corr.tgt_idx.cpu(), corr.src_points.cpu(), corr.tgt_points.cpu(),
                           corr.confidence.cpu(), dict(corr.meta))


def pair_key(path: str | os.PathLike) -> str:
    """The name a 4DMatch pair file goes by wherever it is run: ``<its folder>/<its file name>``.

    4DMatch keeps pairs as ``<benchmark>/<sequence>/cam1_XXXX_cam2_YYYY.npz``, so this is the usual
    ``<seq>/<pair>.npz``, whatever folder ``eval --data`` was given (``eval`` names its rows relative to
    that folder; this key is what seeds the pair). Symbolic links are not followed.
    """
    path = Path(os.path.abspath(os.fspath(path)))
    return f"{path.parent.name}/{path.name}" if path.parent.name else path.name


def pair_run_seed(name: str, seed: int) -> int:
    """The seed of one 4DMatch pair's run, in ``eval`` and in ``run --pair`` alike: derived from the
    config ``seed`` and the pair's name (:func:`pair_key`, as :meth:`Pipeline.load` names it), so it
    does not depend on the order of the pairs nor on the command that runs it."""
    return pair_seed(name, seed) % (2**31)
