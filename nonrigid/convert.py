"""Converters from real scans to the 4DMatch pair format (see docs/DATA.md).

``convert_depth``: two 16-bit depth PNGs (millimetres, DeformingThings4D / 4DMatch raw depth)
and the camera intrinsics -> a pair. Back-projection: pixel (u, v) = (column, row) with integer
centres, ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``, ``z = depth / 1000``; no axis flips.
This reproduces the raw clouds of the 4DMatch moose pair (``s_pcd_raw``/``t_pcd_raw`` of its
Lepard export) to a median nearest-point distance of about 1e-7 m. Extrinsics files are
camera-to-world 4x4 matrices (``cam1extr.txt``: the back-projected moose stands on world z = 0).

Without scene flow the pair carries ``s2t_flow = 0`` and ``has_gt_flow = False``: it can be
registered but not evaluated. With a DeformingThings4D scene-flow EXR the flow at each source
pixel is read (channels B, G, R = x, y, z, axes flipped by [1, -1, -1] into the OpenCV camera).

``convert_meshes``: two meshes with the same vertex order -> a full-shape pair (flow = B - A)
or, with ``views=True``, two rendered partial scans with exact ground truth (same renderer as
``nonrigid synth``).
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import InputError
from .fsutil import check_file

__all__ = [
    "DEPTH_SCALE_MM",
    "EXR_FLOW_CHANNELS",
    "EXR_FLOW_FLIP",
    "read_depth_png",
    "read_intrinsics",
    "read_extrinsics",
    "read_flow_exr",
    "depth_to_points",
    "resolve_output",
    "convert_depth",
    "convert_meshes",
]

#: 4DMatch / DeformingThings4D depth PNGs store millimetres.
DEPTH_SCALE_MM = 1000.0
#: EXR channel holding x, y, z of the scene flow (the writer saved an OpenCV BGR image).
EXR_FLOW_CHANNELS = ("B", "G", "R")
#: Axis flip from the renderer's camera (y up, z backwards) into the OpenCV camera.
EXR_FLOW_FLIP = np.array([1.0, -1.0, -1.0])


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """A 16-bit depth image -> (H, W) uint16, values as stored (no scaling).

    Raises InputError for a missing or unreadable file, or an image that is not 16-bit
    (an 8-bit PNG is a picture, not a depth map).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    check_file(path)
    try:
        with Image.open(path) as img:
            mode = img.mode
            arr = np.array(img)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(path, f"cannot be read as an image ({exc})") from None
    if mode.startswith("I;16"):
        return arr.astype(np.uint16, copy=False)
    if mode == "I":  # 32-bit integer container (some writers); accept when the values fit 16 bits
        if arr.size and (arr.min() < 0 or arr.max() > np.iinfo(np.uint16).max):
            raise InputError(path, f"32-bit depth values outside 0..65535 (min {arr.min()}, max {arr.max()})")
        return arr.astype(np.uint16)
    raise InputError(path, f"expected a 16-bit depth PNG in millimetres, got image mode {mode!r} {arr.shape}")


def _load_matrix(path: Path, what: str) -> np.ndarray:
    check_file(path)
    try:
        mat = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise InputError(path, f"{what} must be whitespace-separated numbers ({str(exc).splitlines()[0]})") from None
    if not np.isfinite(mat).all():
        raise InputError(path, f"{what} has NaN or infinite entries")
    return mat


def read_intrinsics(path: str | os.PathLike, image_size: Optional[tuple[int, int]] = None) -> np.ndarray:
    """Camera intrinsics -> (3, 3) float64.

    Accepts a 3x3 matrix (``cam1intr.txt``), a 4x4 matrix with the 3x3 block top-left, or one
    line ``fx fy cx cy``. With ``image_size`` = (H, W) the principal point must lie inside it.
    """
    path = Path(path)
    mat = _load_matrix(path, "intrinsics")
    if mat.shape == (3, 3):
        K = mat
    elif mat.shape == (4, 4):
        K = mat[:3, :3]
    elif mat.shape == (1, 4):
        fx, fy, cx, cy = mat.ravel()
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise InputError(path, f"intrinsics must be a 3x3 matrix or 'fx fy cx cy', got shape {mat.shape}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise InputError(path, f"not an intrinsics matrix: expected rows [fx s cx], [0 fy cy], [0 0 1], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if image_size is not None:
        h, w = image_size
        if not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
            raise InputError(path, f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {w}x{h} depth image")
    return K.astype(np.float64)


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """A camera-to-world pose (4x4, or 3x4 without the last row) -> (4, 4) float64 with its
    rotation re-orthonormalised (files store ~7 digits)."""
    path = Path(path)
    mat = _load_matrix(path, "extrinsics")
    if mat.shape == (3, 4):
        mat = np.vstack([mat, [0.0, 0.0, 0.0, 1.0]])
    if mat.shape != (4, 4) or not np.allclose(mat[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(path, f"extrinsics must be a 4x4 rigid transform with last row 0 0 0 1, got shape {mat.shape}")
    rot = mat[:3, :3]
    if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) < 0:
        raise InputError(path, "the 3x3 block is not a rotation (R Rᵀ ≠ I or det < 0)")
    u, _, vt = np.linalg.svd(rot)
    out = mat.copy()
    out[:3, :3] = u @ vt
    return out


def read_flow_exr(path: str | os.PathLike) -> np.ndarray:
    """A DeformingThings4D scene-flow EXR -> (H, W, 3) float32 flow in the OpenCV camera frame.

    x, y, z are the EXR channels named in :data:`EXR_FLOW_CHANNELS` (``X``/``Y``/``Z`` are used
    when present instead), multiplied by :data:`EXR_FLOW_FLIP`. Needs the ``OpenEXR`` package.
    """
    path = Path(path)
    check_file(path)
    try:
        import OpenEXR
    except ImportError:
        raise InputError(path, "reading scene-flow .exr files needs the OpenEXR package: pip install OpenEXR") from None
    try:
        channels = OpenEXR.File(str(path), separate_channels=True).channels()
    except Exception as exc:  # the binding raises plain RuntimeError/ValueError/IOError variants
        raise InputError(path, f"cannot be read as an OpenEXR image ({exc})") from None
    names = set(channels)
    if {"X", "Y", "Z"} <= names:
        keys = ("X", "Y", "Z")
    elif set(EXR_FLOW_CHANNELS) <= names:
        keys = EXR_FLOW_CHANNELS
    else:
        raise InputError(path, f"expected flow channels {'/'.join(EXR_FLOW_CHANNELS)} or X/Y/Z, found {sorted(names)}")
    flow = np.stack([np.asarray(channels[k].pixels, dtype=np.float32) for k in keys], axis=-1)
    if flow.ndim != 3:
        raise InputError(path, f"flow channels must be 2-D images, got shape {flow.shape}")
    return (flow * EXR_FLOW_FLIP.astype(np.float32)).astype(np.float32)


def depth_to_points(depth: np.ndarray, K: np.ndarray, depth_scale: float = DEPTH_SCALE_MM) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a stored depth image (zeros skipped).

    Args:
        depth: (H, W) stored depth (uint16 millimetres for 4DMatch); K: (3, 3) intrinsics;
        depth_scale: stored units per metre.
    Returns:
        points: (N, 3) float64 camera-frame metres; pixels: (N, 2) int64 (row, column).
    """
    from .synth.render import backproject

    if depth_scale <= 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    return backproject(np.asarray(depth, dtype=np.float64) / depth_scale, K)


def resolve_output(out: str | os.PathLike, default_name: str) -> Path:
    """``out`` itself when it names a .npz file, else ``out/default_name`` (a folder)."""
    out = Path(out)
    return out if out.suffix.lower() == ".npz" else out / default_name


def convert_depth(
    src_depth: str | os.PathLike,
    tgt_depth: str | os.PathLike,
    intrinsics: str | os.PathLike,
    out: str | os.PathLike,
    *,
    tgt_intrinsics: Optional[str | os.PathLike] = None,
    src_extrinsics: Optional[str | os.PathLike] = None,
    tgt_extrinsics: Optional[str | os.PathLike] = None,
    flow: Optional[str | os.PathLike] = None,
    matches: Optional[str | os.PathLike] = None,
    depth_scale: float = DEPTH_SCALE_MM,
    voxel: float = 0.0,
    radius: float = 0.015,
    seed: int = 0,
) -> Path:
    """Two depth frames -> a 4DMatch pair; returns the written path.

    ``rot``/``trans`` are ``T_tgtcam_srccam`` = inv(tgt pose) · src pose when both extrinsics are
    given, identity otherwise (two frames of one camera). With ``flow`` (EXR aligned with the
    source depth) the pair has ground truth, correspondences within ``radius`` and its overlap;
    without it ``s2t_flow`` is zero and ``has_gt_flow`` False. ``matches`` (a Lepard export) is
    validated and copied beside the output as ``<name>_lepard.npz``. ``voxel`` > 0 keeps one
    pixel per voxel (0.0125 m ≈ the 4DMatch density; 0 keeps every pixel).
    """
    from .io import read_lepard_matches, save_4dmatch_npz
    from .synth.render import overlap_correspondences, voxel_pick

    src_depth, tgt_depth = Path(src_depth), Path(tgt_depth)
    if (src_extrinsics is None) != (tgt_extrinsics is None):
        raise InputError("--src-extrinsics/--tgt-extrinsics", "give both camera poses or neither")
    src_img, tgt_img = read_depth_png(src_depth), read_depth_png(tgt_depth)
    K_src = read_intrinsics(intrinsics, src_img.shape)
    K_tgt = read_intrinsics(tgt_intrinsics, tgt_img.shape) if tgt_intrinsics is not None else read_intrinsics(intrinsics, tgt_img.shape)
    src_pts, src_pix = depth_to_points(src_img, K_src, depth_scale)
    tgt_pts, _ = depth_to_points(tgt_img, K_tgt, depth_scale)
    for path, pts in ((src_depth, src_pts), (tgt_depth, tgt_pts)):
        if len(pts) < 10:
            raise InputError(path, f"only {len(pts)} pixels have depth; at least 10 are needed")
    T_tgt_src = np.eye(4)
    if src_extrinsics is not None:
        T_tgt_src = np.linalg.inv(read_extrinsics(tgt_extrinsics)) @ read_extrinsics(src_extrinsics)
    rot, trans = T_tgt_src[:3, :3], T_tgt_src[:3, 3]

    s2t_flow = np.zeros_like(src_pts)
    has_flow = flow is not None
    if has_flow:
        field = read_flow_exr(flow)
        if field.shape[:2] != src_img.shape:
            raise InputError(flow, f"flow image is {field.shape[1]}x{field.shape[0]} but the source depth is "
                                   f"{src_img.shape[1]}x{src_img.shape[0]}")
        s2t_flow = field[src_pix[:, 0], src_pix[:, 1]].astype(np.float64)
        finite = np.isfinite(s2t_flow).all(axis=1)
        if not finite.all():
            if finite.mean() < 0.5:
                raise InputError(flow, f"{int((~finite).sum())} of {len(finite)} source pixels have NaN or infinite flow")
            warnings.warn(f"{flow}: dropped {int((~finite).sum())} source pixels with non-finite flow")
            src_pts, src_pix, s2t_flow = src_pts[finite], src_pix[finite], s2t_flow[finite]

    rng = np.random.default_rng(seed)
    if voxel > 0:
        keep = voxel_pick(src_pts, voxel, rng)
        src_pts, src_pix, s2t_flow = src_pts[keep], src_pix[keep], s2t_flow[keep]
        tgt_pts = tgt_pts[voxel_pick(tgt_pts, voxel, rng)]

    extra: dict = {"has_gt_flow": np.asarray(has_flow), "intrinsics": K_src, "tgt_intrinsics": K_tgt}
    corr = overlap = None
    if has_flow:
        corr, overlap = overlap_correspondences((src_pts + s2t_flow) @ rot.T + trans, tgt_pts, radius)
    out_path = resolve_output(out, f"{src_depth.stem}_{tgt_depth.stem}.npz")
    if matches is not None:
        read_lepard_matches(matches)  # validates keys and indices
        match_path = out_path.with_name(f"{out_path.stem}_lepard.npz")
        out_path.parent.mkdir(parents=True, exist_ok=True)
        if Path(matches).resolve() != match_path.resolve():
            shutil.copyfile(matches, match_path)
        extra["matches_file"] = np.asarray(match_path.name)
    save_4dmatch_npz(out_path, s_pc=src_pts, t_pc=tgt_pts, s2t_flow=s2t_flow, rot=rot, trans=trans,
                     correspondences=corr, s_overlap_rate=overlap, **extra)
    return out_path


def convert_meshes(
    mesh_a: str | os.PathLike,
    mesh_b: str | os.PathLike,
    out: str | os.PathLike,
    *,
    views: bool = False,
    preset: str = "4dmatch",
    seed: int = 0,
    extent: Optional[float] = None,
    config=None,
) -> Path:
    """Two poses of one mesh (same vertex order) -> a pair; returns the written path.

    Without ``views``: the full shapes, ``s_pc`` = A's vertices, ``t_pc`` = B's, flow = B - A,
    identity rigid motion and identity correspondences. With ``views``: A seen from one virtual
    camera and B from another, placed until the overlap is in the preset's range, with exact
    barycentric ground truth on B's triangles (the ``synth`` renderer). The meshes are taken to
    be in metres, z up; ``extent`` rescales both so that A's largest side is that many metres.
    """
    from dataclasses import replace

    from .io import read_geometry, save_4dmatch_npz
    from .synth.pair import PosedMesh, find_views
    from .synth.presets import SynthConfig, get_preset

    mesh_a, mesh_b = Path(mesh_a), Path(mesh_b)
    geo_a, geo_b = read_geometry(mesh_a), read_geometry(mesh_b)
    if len(geo_a.points) != len(geo_b.points):
        raise InputError(mesh_b, f"has {len(geo_b.points)} vertices but {mesh_a.name} has {len(geo_a.points)}: "
                                 "the two meshes must share their vertex order")
    verts_a = geo_a.points.astype(np.float64)
    verts_b = geo_b.points.astype(np.float64)
    if extent is not None:
        if extent <= 0:
            raise InputError("--extent", f"must be > 0 metres, got {extent}")
        scale = extent / float(np.ptp(verts_a, axis=0).max())
        verts_a, verts_b = verts_a * scale, verts_b * scale
    out_path = resolve_output(out, f"{mesh_a.stem}_{mesh_b.stem}.npz")
    if not views:
        n = len(verts_a)
        save_4dmatch_npz(out_path, s_pc=verts_a, t_pc=verts_b, s2t_flow=verts_b - verts_a, rot=np.eye(3),
                         trans=np.zeros(3), correspondences=np.stack([np.arange(n)] * 2, axis=1),
                         s_overlap_rate=1.0, has_gt_flow=np.asarray(True))
        return out_path

    faces = geo_a.mesh.faces if geo_a.mesh is not None else None
    if faces is None or len(faces) == 0:
        raise InputError(mesh_a, "--views needs a triangle mesh (this file has no faces)")
    if geo_b.mesh is not None and not np.array_equal(geo_b.mesh.faces, faces):
        warnings.warn(f"{mesh_b}: faces differ from {mesh_a.name}; rendering both with {mesh_a.name}'s triangles")
    try:
        preset_obj = get_preset(preset)
    except ValueError as exc:
        raise InputError("--preset", str(exc)) from None
    config = config or SynthConfig()
    config = replace(config, min_points=min(config.min_points, 50))
    size = float(np.ptp(verts_a, axis=0).max())
    if not 0.05 <= size <= 20.0:
        warnings.warn(f"{mesh_a}: largest side is {size:.3g} units; views assume metres (pass --extent to rescale)")
    posed = PosedMesh(verts_a, verts_b, np.asarray(faces, dtype=np.int64), "file")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 3]))
    pair, tried, last, _ = find_views(posed, preset_obj, config, rng, source_views=config.deformation_retries)
    if pair is None:
        raise InputError(mesh_b, f"no camera placement gave an overlap in [{preset_obj.overlap[0]:.2f}, "
                                 f"{preset_obj.overlap[1]:.2f}) after {tried} tries (last {last}); try the other preset")
    save_4dmatch_npz(out_path, **pair.npz_arrays())
    return out_path
