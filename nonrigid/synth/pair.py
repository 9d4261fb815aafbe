"""One synthetic pair: deform a shape, place two cameras, render, keep it if the overlap fits.

The recipe follows how 4DMatch was made from DeformingThings4D: two poses of one animated mesh
(here: two draws of one smooth deformation family), each seen by its own virtual depth camera;
the second camera is posed randomly around the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .deform import FAMILIES, available_families, sample_deformation
from .presets import Preset, SynthConfig
from .render import Camera, RenderedPair, assemble_pair, look_at, render_view
from .shapes import Shape

__all__ = [
    "SynthFailure", "PosedMesh", "intrinsics_of", "sample_camera", "pose_shape", "find_views", "make_pair",
    "rigid_fit_residual",
]


class SynthFailure(RuntimeError):
    """No pair in the preset's overlap range was found within the retry budget."""


@dataclass
class PosedMesh:
    """Two poses of a mesh and the deformation family that made them.

    Fields:
        src_vertices, tgt_vertices: (V, 3) world coordinates; faces: (F, 3).
    """

    src_vertices: np.ndarray
    tgt_vertices: np.ndarray
    faces: np.ndarray
    family: str


def intrinsics_of(config: SynthConfig) -> np.ndarray:
    """(3, 3) intrinsics matrix of the configured camera."""
    return np.array([[config.fx, 0.0, config.cx], [0.0, config.fy, config.cy], [0.0, 0.0, 1.0]])


def sample_camera(
    vertices: np.ndarray, config: SynthConfig, rng: np.random.Generator, azimuth: float, elevation: Optional[float] = None
) -> Camera:
    """A camera on a sphere around the bounding box centre of ``vertices`` (V, 3), looking at it.

    Args:
        azimuth: radians about the world z axis; elevation: radians (drawn from the config's
            range when None).
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    half_fov = min(np.arctan(config.cx / config.fx), np.arctan(config.cy / config.fy))
    fit = config.fit_fraction * radius / np.sin(half_fov)
    d_lo = max(config.distance_range[0], fit)
    d_hi = max(min(config.distance_range[1], fit / config.min_fill), d_lo)
    distance = rng.uniform(d_lo, d_hi)
    if elevation is None:
        elevation = np.deg2rad(rng.uniform(*config.elevation_deg))
    eye = center + distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    jitter = rng.uniform(-1.0, 1.0, size=3) * config.look_jitter * radius
    K = intrinsics_of(config)
    return Camera(K=K, T_world_cam=look_at(eye, center + jitter), width=config.width, height=config.height)


def pose_shape(shape: Shape, config: SynthConfig, rng: np.random.Generator, family: Optional[str] = None) -> PosedMesh:
    """Draw a family (unless given) and two poses of ``shape``: the source at
    ``source_amplitude`` without global motion, the target at full amplitude with a rigid motion
    on top (part of the ground-truth flow, like an animal walking between frames)."""
    families = available_families(shape.skeleton)
    if family is None:
        weights = np.array([config.family_weights[FAMILIES.index(f)] for f in families], dtype=np.float64)
        if weights.sum() <= 0:
            raise ValueError(f"family_weights leave no family for shape {shape.name!r} (available: {', '.join(families)})")
        family = str(rng.choice(families, p=weights / weights.sum()))
    elif family not in families:
        raise ValueError(f"family {family!r} does not apply to shape {shape.name!r} (available: {', '.join(families)})")
    rest = shape.vertices
    kw = dict(skeleton=shape.skeleton, amps=config.amps)
    if config.source_amplitude > 0:
        src = sample_deformation(family, rest, rng, amplitude=config.amplitude * config.source_amplitude, rigid=False, **kw)(rest)
    else:
        src = rest.copy()
    tgt = sample_deformation(family, rest, rng, amplitude=config.amplitude, rigid=True, **kw)(rest)
    return PosedMesh(src, tgt, shape.faces, family)


def find_views(
    posed: PosedMesh, preset: Preset, config: SynthConfig, rng: np.random.Generator, *, source_views: int = 1
) -> tuple[Optional[RenderedPair], int, Optional[float], int]:
    """Place cameras around two poses of a mesh until the pair's overlap is in the preset's range.

    Each source camera draws a target overlap uniformly in the preset's range and searches the
    target camera's azimuth offset for it: the first offset comes from the preset's range, and
    each try narrows a bracket (more offset when the overlap was too high, less when too low;
    the elevation and distance are re-drawn every time, so the bracket is reset when it
    collapses). A pair within ``config.overlap_tolerance`` of the target is kept; after half
    of ``config.camera_retries`` tries any pair in the preset's range is. This spreads the
    overlaps over the whole range instead of piling them up where cameras land most often.

    Tries ``source_views`` source cameras, each with up to ``config.camera_retries`` target
    cameras; views with fewer than ``config.min_points`` points are skipped. Returns (pair or
    None, target cameras tried, overlap of the last try or None, views skipped as too sparse).
    """
    view_kw = dict(noise=config.noise, missing=config.missing, blob_px=config.missing_blob_px, voxel=config.voxel,
                   max_points=config.max_points, nthreads=config.nthreads)
    tried, last, sparse = 0, None, 0
    for _ in range(source_views):
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        cam_src = sample_camera(posed.src_vertices, config, rng, azimuth)
        src_view = render_view(posed.src_vertices, posed.faces, cam_src, rng, **view_kw)
        if len(src_view.points) < config.min_points:
            sparse += 1
            continue
        goal = rng.uniform(*preset.overlap)
        bracket = [0.0, 180.0]
        offset_deg = rng.uniform(*preset.azimuth_offset_deg)
        side = rng.choice([-1.0, 1.0])
        for attempt in range(config.camera_retries):
            tried += 1
            cam_tgt = sample_camera(posed.tgt_vertices, config, rng, azimuth + side * np.deg2rad(offset_deg))
            tgt_view = render_view(posed.tgt_vertices, posed.faces, cam_tgt, rng, **view_kw)
            if len(tgt_view.points) < config.min_points:
                sparse += 1
                offset_deg = rng.uniform(*preset.azimuth_offset_deg)
                continue
            pair = assemble_pair(src_view, tgt_view, posed.src_vertices, posed.tgt_vertices, posed.faces, rng,
                                 radius=config.radius, metric_fraction=config.metric_fraction)
            last = pair.overlap
            near_goal = abs(pair.overlap - goal) <= config.overlap_tolerance
            if preset.accepts(pair.overlap) and (near_goal or 2 * (attempt + 1) > config.camera_retries):
                pair.meta.update(family=posed.family, attempts=tried, preset=preset.name, overlap_goal=goal)
                return pair, tried, last, sparse
            if pair.overlap > goal:
                bracket[0] = max(bracket[0], offset_deg)
            else:
                bracket[1] = min(bracket[1], offset_deg)
            if bracket[1] - bracket[0] < 2.0:
                bracket = [0.0, 180.0]
            offset_deg = rng.uniform(*bracket)
    return None, tried, last, sparse


def make_pair(
    shape: Shape, preset: Preset, config: SynthConfig, rng: np.random.Generator, family: Optional[str] = None
) -> tuple[RenderedPair, PosedMesh]:
    """A pair of ``shape`` whose overlap is in the preset's range.

    Up to ``deformation_retries`` poses, each with a new source camera and up to
    ``camera_retries`` target cameras (:func:`find_views`). ``pair.meta`` records the family,
    the shape and the number of cameras tried.

    Raises:
        SynthFailure: nothing in range within the budget.
    """
    attempts, last, sparse = 0, None, 0
    for _ in range(config.deformation_retries):
        posed = pose_shape(shape, config, rng, family)
        pair, tried, seen, skipped = find_views(posed, preset, config, rng)
        attempts += tried
        sparse += skipped
        last = seen if seen is not None else last
        if pair is not None:
            pair.meta.update(attempts=attempts, shape=shape.name)
            return pair, posed
    raise SynthFailure(
        f"shape {shape.name!r}: no pair with overlap in [{preset.overlap[0]:.2f}, {preset.overlap[1]:.2f}) "
        f"after {attempts} camera draws (last overlap: {last}; {sparse} views had < {config.min_points} points)"
    )


def rigid_fit_residual(src: np.ndarray, dst: np.ndarray) -> float:
    """Mean distance left after the best rigid fit (Kabsch) of ``src`` onto ``dst``, both (N, 3):
    how far a pair is from rigid."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must be equal (N, 3) arrays, got {src.shape} and {dst.shape}")
    if len(src) == 0:
        return 0.0
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - mu_s).T @ (dst - mu_d))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    moved = (src - mu_s) @ rot.T + mu_d
    return float(np.linalg.norm(moved - dst, axis=1).mean())
