"""Readers and writers for meshes, point clouds, 4DMatch pairs and Lepard match exports.

Every reader validates what it returns and raises :class:`nonrigid.errors.InputError` naming the
file and the problem (missing, empty, unknown extension, NaN coordinates, missing keys, ...).
Meshes are read with ``trimesh.load(process=False)`` so that vertex order survives: index-based
ground truth (mesh sequences) depends on it.
"""

from __future__ import annotations

import hashlib
import os
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .errors import InputError, InputWarning, collect_warnings
from .fsutil import atomic_path, check_file
from .pointfiles import check_mesh_header, read_pcd
from .types import Correspondences, MeshData, PointCloudPair

__all__ = [
    "MESH_EXTS",
    "POINT_EXTS",
    "READ_EXTS",
    "LoadedGeometry",
    "read_geometry",
    "load_pair",
    "load_4dmatch_npz",
    "save_4dmatch_npz",
    "read_lepard_matches",
    "pair_seed",
    "check_geometry",
]

MESH_EXTS = (".ply", ".obj", ".off", ".stl")
POINT_EXTS = (".pcd", ".xyz", ".npy", ".txt")
READ_EXTS = MESH_EXTS + POINT_EXTS + (".npz",)

#: Text formats without element counts in a header: truncation can only be guessed from the last byte.
HEADERLESS_TEXT_EXTS = (".obj", ".xyz", ".txt")
#: Fewer points than this cannot be registered meaningfully.
MIN_POINTS = 10
#: Non-finite points are dropped (with a warning) while they are at most this share of the cloud.
MAX_NONFINITE_SHARE = 0.5

FOURDMATCH_REQUIRED = ("s_pc", "t_pc", "s2t_flow", "rot", "trans")


@dataclass
class LoadedGeometry:
    """points: (N, 3) float32; mesh: faces/UVs when the file was a mesh with faces."""

    points: np.ndarray
    mesh: Optional[MeshData] = None


#: Larger coordinates are refused: no capture is that big in metres, and float32 squared distances
#: (kNN, chamfer) overflow near 1.8e19, so such values would turn into inf deep inside a stage.
MAX_ABS_COORDINATE = 1e9
#: A cloud whose RMS spread is below this (metres), or below ``COINCIDENT_RELATIVE`` × its largest
#: coordinate (float32 cannot tell its points apart then), is one point: no deformation is defined.
MIN_SPREAD = 1e-9
COINCIDENT_RELATIVE = 1e-6
#: A principal spread below this share of the largest one counts as flat (collinear or planar).
FLAT_RELATIVE = 1e-6


def _clean_points(path: Path, points: np.ndarray, faces: Optional[np.ndarray] = None):
    """Validate an (N, 3) array: drop a few non-finite rows with a warning, refuse many or too few."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(path, f"expected (N, 3) coordinates, got shape {points.shape}")
    if points.shape[0] == 0:
        raise InputError(path, "contains no points")
    if np.iscomplexobj(points):
        raise InputError(path, f"coordinates are complex numbers (dtype {points.dtype}); expected real x y z")
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(path, f"coordinates are not numbers (dtype {points.dtype})")
    finite = np.isfinite(points).all(axis=1)
    num_bad = int((~finite).sum())
    if num_bad:
        if num_bad > MAX_NONFINITE_SHARE * points.shape[0]:
            raise InputError(path, f"{num_bad} of {points.shape[0]} points have NaN or infinite coordinates")
        if faces is not None and faces.size:
            raise InputError(path, f"{num_bad} mesh vertices have NaN or infinite coordinates")
        warnings.warn(f"{path}: dropped {num_bad} of {points.shape[0]} points with NaN or infinite coordinates",
                      InputWarning, stacklevel=2)
        points = points[finite]
    if points.shape[0] < MIN_POINTS:
        raise InputError(path, f"only {points.shape[0]} points; at least {MIN_POINTS} are needed")
    check_geometry(path, points)
    return points.astype(np.float32, copy=False)


def check_geometry(path: object, points: np.ndarray, label: str = "") -> None:
    """Refuse coordinates that are too large or all in one place; warn when the points are collinear or planar.

    ``points``: (N, 3) finite numbers. ``label`` names the array inside the file (e.g. ``s_pc``).
    """
    what = f"{label} " if label else ""
    largest = float(np.abs(points).max())
    if largest > MAX_ABS_COORDINATE:
        raise InputError(path, f"{what}coordinates reach {largest:.3g}, beyond the limit of {MAX_ABS_COORDINATE:.0e} "
                               "in magnitude (metres expected; corrupted values or wrong units?)")
    centred = points.astype(np.float64) - points.astype(np.float64).mean(axis=0)
    # RMS spread per principal axis, largest first: the singular values of centred / √N, from the 3 × 3 covariance
    spreads = np.sqrt(np.clip(np.linalg.eigvalsh(centred.T @ centred / len(points))[::-1], 0.0, None))
    if spreads[0] <= max(MIN_SPREAD, COINCIDENT_RELATIVE * largest):
        raise InputError(path, f"{what}all {len(points)} points lie within {spreads[0]:.3g} m of one another: "
                               "no deformation is defined for a single point")
    if spreads[1] <= FLAT_RELATIVE * spreads[0]:
        warnings.warn(f"{path}: {what}points are collinear: the deformation away from their line is not "
                      "constrained by them", InputWarning, stacklevel=3)
    elif spreads[2] <= FLAT_RELATIVE * spreads[0]:
        warnings.warn(f"{path}: {what}points are planar: the deformation normal to their plane is not "
                      "constrained by them", InputWarning, stacklevel=3)


def _read_mesh(path: Path) -> LoadedGeometry:
    import trimesh

    declared = check_mesh_header(path).counts
    try:
        loaded = trimesh.load(str(path), process=False, force=None)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InputError(path, f"cannot be read as a mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.geometry.values())
        if not geoms:
            raise InputError(path, "mesh has no vertices")
        if len(geoms) != 1:
            raise InputError(path, f"holds {len(geoms)} geometries; expected exactly one mesh or cloud")
        loaded = geoms[0]
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))))
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.size == 0:
        raise InputError(path, "mesh has no vertices")
    # a reader that stops early (a truncated file) must not silently drop part of the mesh
    for element, got in (("vertex", len(vertices)), ("face", len(faces))):
        if element in declared and got < declared[element]:
            raise InputError(path, f"truncated or corrupted: the header declares {declared[element]} {element} "
                                   f"elements but only {got} could be read")
    points = _clean_points(path, vertices, faces)
    if faces.size == 0:
        return LoadedGeometry(points)
    if faces.min() < 0 or faces.max() >= points.shape[0]:
        raise InputError(path, "faces index vertices that do not exist")
    uv = None
    visual = getattr(loaded, "visual", None)
    if visual is not None and getattr(visual, "uv", None) is not None:
        uv = np.asarray(visual.uv, dtype=np.float32)
        if uv.shape != (points.shape[0], 2):
            uv = None
    normals = None
    # only normals the file carries (trimesh caches them at load); asking for ``vertex_normals`` would compute
    # them for every mesh (12 s and a sparse vertex-face matrix for 1.35 M vertices) for nothing
    if "vertex_normals" in getattr(loaded, "_cache", {}):
        try:
            normals = np.asarray(loaded.vertex_normals, dtype=np.float32)
        except Exception:
            normals = None
    return LoadedGeometry(points, MeshData(faces=faces, uv=uv, vertex_normals=normals, trimesh=loaded))


#: An array whose header asks for more bytes than this is refused before anything is allocated.
MAX_ARRAY_BYTES = 1 << 31


def _check_npy_header(path: object, fh, available: int, label: str = "") -> None:
    """Read an .npy header from ``fh`` and refuse arrays of objects, or larger than the bytes that follow.

    ``np.load`` allocates the whole array the header declares before it reads the data, so a
    20-byte file claiming shape (10**9, 3) would otherwise ask for 24 GB.
    """
    what = f"{label!r} " if label else ""
    try:
        version = np.lib.format.read_magic(fh)
        start = fh.tell()
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(fh)
        header_bytes = fh.tell() - start + 8  # magic and version
    except Exception as exc:  # not an .npy header (versions 2 and 3 share their layout)
        raise InputError(path, f"{what}is not a valid .npy array ({(str(exc).splitlines() or [''])[0]})") from None
    if dtype.hasobject:
        raise InputError(path, f"{what}holds Python objects, not numbers (it is not loaded)")
    needed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    if needed > MAX_ARRAY_BYTES:
        raise InputError(path, f"{what}declares shape {shape} ({needed / 2**30:.3g} GiB), more than the limit of "
                               f"{MAX_ARRAY_BYTES / 2**30:.0f} GiB")
    if needed > available - header_bytes:
        raise InputError(path, f"truncated: {what}declares shape {shape} ({needed} bytes) but "
                               f"{max(available - header_bytes, 0)} bytes follow its header")


def _read_points(path: Path) -> LoadedGeometry:
    ext = path.suffix.lower()
    if ext == ".npy":
        with open(path, "rb") as fh:
            _check_npy_header(path, fh, path.stat().st_size)
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise InputError(path, f"not a valid .npy array ({exc})") from None
        return LoadedGeometry(_clean_points(path, arr))
    if ext in (".txt", ".xyz"):  # .xyz is the same: one "x y z [more columns]" line per point
        try:
            arr = np.loadtxt(path, ndmin=2)
        except Exception as exc:
            raise InputError(path, f"not whitespace-separated numbers ({str(exc).splitlines()[0]})") from None
        if arr.shape[1] < 3:
            raise InputError(path, f"expected at least 3 columns (x y z), got {arr.shape[1]}")
        return LoadedGeometry(_clean_points(path, arr[:, :3]))
    # .pcd: a numpy reader (nonrigid.pointfiles), no system library needed
    return LoadedGeometry(_clean_points(path, read_pcd(path)))


def read_geometry(path: str | os.PathLike) -> LoadedGeometry:
    """Read one mesh or point cloud: .ply .obj .off .stl (trimesh), .pcd .xyz .npy .txt (numpy)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_EXTS + POINT_EXTS:
        raise InputError(path, f"unknown extension {ext or '(none)'!r}; expected one of {', '.join(MESH_EXTS + POINT_EXTS)}")
    check_file(path)
    if ext in HEADERLESS_TEXT_EXTS:
        with open(path, "rb") as fh:
            fh.seek(-1, os.SEEK_END)
            if fh.read(1) not in (b"\n", b"\r"):
                # these formats declare no counts: a cut-short file would otherwise read as a smaller one
                warnings.warn(f"{path}: does not end with a line break; if the file was cut short, its last rows "
                              "are missing", InputWarning, stacklevel=2)
    return _read_mesh(path) if ext in MESH_EXTS else _read_points(path)


def pair_seed(name: str, seed: int = 0) -> int:
    """A per-pair seed derived from the pair's name, so sampling does not depend on file order."""
    digest = hashlib.sha256(f"{seed}:{name}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def _open_npz(path: Path):
    """(the open NpzFile, its set of keys); InputError when the file is missing, empty or not an .npz."""
    check_file(path)
    try:
        data = np.load(path, allow_pickle=False)
        return data, set(data.keys())
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise InputError(path, f"not a valid .npz file ({exc})") from None


def _npz_array(path: Path, data, key: str, shape: tuple | None = None) -> np.ndarray:
    """``data[key]`` as a real numeric array (reshaped to ``shape`` when given); InputError otherwise."""
    if key not in data:
        raise InputError(path, f"missing required key {key!r} (has: {', '.join(sorted(data.keys()))})")
    try:
        member = data.zip.getinfo(f"{key}.npy")
        with data.zip.open(member) as fh:
            _check_npy_header(path, fh, member.file_size, key)
        arr = np.asarray(data[key])
    except InputError:
        raise
    except Exception as exc:  # object arrays (pickles), a corrupted member, ...
        raise InputError(path, f"{key!r} cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    if np.iscomplexobj(arr):
        raise InputError(path, f"{key!r} holds complex numbers (dtype {arr.dtype}); expected real values")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise InputError(path, f"{key!r} is not numeric (dtype {arr.dtype})")
    if shape is not None:
        try:
            arr = arr.reshape(shape)
        except ValueError:
            raise InputError(path, f"{key!r} has shape {arr.shape}; expected {shape}") from None
    return arr


def load_4dmatch_npz(
    path: str | os.PathLike, max_points: int | None = 30000, seed: int = 0, name: str | None = None
) -> PointCloudPair:
    """Read a 4DMatch pair (keys in docs/DATA.md §D1) with the relation R·(s_pc + s2t_flow) + t ≈ t_pc.

    Clouds above ``max_points`` are randomly subsampled, seeded from the pair's name; the
    source's ``s2t_flow`` uses the same indices (the reference forgets it), ``correspondences``
    are remapped to the kept points and ``metric_index`` likewise. Warnings about the input
    (degenerate geometry) are issued and also kept in ``meta['warnings']``.
    """
    caught: list[str] = []
    with collect_warnings(caught):
        pair = _load_4dmatch_npz(Path(path), max_points, seed, name)
    pair.meta["warnings"] = caught
    return pair


def _load_4dmatch_npz(path: Path, max_points: int | None, seed: int, name: str | None) -> PointCloudPair:
    data, keys = _open_npz(path)
    with data:
        arrays = {k: _npz_array(path, data, k) for k in FOURDMATCH_REQUIRED}
        corr = _npz_array(path, data, "correspondences", (-1, 2)).astype(np.int64) if "correspondences" in keys else None
        metric_index = _npz_array(path, data, "metric_index", (-1,)).astype(np.int64) if "metric_index" in keys else None
        overlap = float(_npz_array(path, data, "s_overlap_rate", (1,))[0]) if "s_overlap_rate" in keys else None
        # converted captures without scene flow say so (nonrigid.convert): no ground truth then
        has_gt_flow = bool(_npz_array(path, data, "has_gt_flow", (1,))[0]) if "has_gt_flow" in keys else True
    src = np.asarray(arrays["s_pc"], dtype=np.float64)
    tgt = np.asarray(arrays["t_pc"], dtype=np.float64)
    flow = np.asarray(arrays["s2t_flow"], dtype=np.float64)
    if flow.shape != src.shape:
        raise InputError(path, f"s2t_flow has shape {flow.shape} but s_pc has {src.shape}")
    rot = np.asarray(arrays["rot"], dtype=np.float64)
    trans = np.asarray(arrays["trans"], dtype=np.float64).reshape(-1)
    if rot.shape != (3, 3) or trans.shape != (3,):
        raise InputError(path, f"rot must be (3, 3) and trans (3,) or (3, 1); got {rot.shape} and {trans.shape}")
    if not (np.isfinite(rot).all() and np.isfinite(trans).all()):
        raise InputError(path, "rot or trans has NaN or infinite values")
    for label, pts in (("s_pc", src), ("t_pc", tgt)):
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(path, f"{label} must be (N, 3), got {pts.shape}")
        if pts.shape[0] < MIN_POINTS:
            raise InputError(path, f"{label} has only {pts.shape[0]} points; at least {MIN_POINTS} are needed")
        if not np.isfinite(pts).all():
            raise InputError(path, f"{label} has NaN or infinite coordinates")
        check_geometry(path, pts, label)
    if not np.isfinite(flow).all():
        raise InputError(path, "s2t_flow has NaN or infinite values")
    if np.abs(flow).max(initial=0.0) > MAX_ABS_COORDINATE:
        raise InputError(path, f"s2t_flow reaches {np.abs(flow).max():.3g}, beyond {MAX_ABS_COORDINATE:.0e}")
    if corr is not None and corr.size and (corr.min() < 0 or corr[:, 0].max() >= len(src) or corr[:, 1].max() >= len(tgt)):
        raise InputError(path, "correspondences index points that do not exist")
    if metric_index is not None and metric_index.size and (metric_index.min() < 0 or metric_index.max() >= len(src)):
        raise InputError(path, "metric_index indexes points that do not exist")

    name = name or path.name
    rng = np.random.default_rng(pair_seed(name, seed))
    src_keep = tgt_keep = None
    if max_points and len(src) > max_points:
        src_keep = np.sort(rng.choice(len(src), max_points, replace=False))
        src, flow = src[src_keep], flow[src_keep]
    if max_points and len(tgt) > max_points:
        tgt_keep = np.sort(rng.choice(len(tgt), max_points, replace=False))
        tgt = tgt[tgt_keep]
    if corr is not None and (src_keep is not None or tgt_keep is not None):
        corr = _remap_pairs(corr, src_keep, tgt_keep, len(arrays["s_pc"]), len(arrays["t_pc"]))
    if metric_index is not None and src_keep is not None:
        metric_index = _remap_index(metric_index, src_keep, len(arrays["s_pc"]))

    def t(x, dtype=torch.float32):
        return None if x is None else torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

    meta = {"path": str(path), "format": "4dmatch", "has_gt_flow": has_gt_flow}
    if overlap is not None:
        meta["overlap"] = overlap
    return PointCloudPair(
        src=t(src), tgt=t(tgt), name=name, gt_s2t_flow=t(flow) if has_gt_flow else None, gt_rot=t(rot),
        gt_trans=t(trans),
        gt_correspondences=t(corr, torch.long), metric_index=t(metric_index, torch.long), meta=meta,
    )


def _remap_index(index: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
    """Old indices -> positions in ``keep``; indices that were dropped disappear."""
    lut = np.full(n, -1, dtype=np.int64)
    lut[keep] = np.arange(len(keep))
    new = lut[index]
    return new[new >= 0]


def _remap_pairs(corr, src_keep, tgt_keep, n_src, n_tgt) -> np.ndarray:
    cols = []
    for col, keep, n in ((corr[:, 0], src_keep, n_src), (corr[:, 1], tgt_keep, n_tgt)):
        if keep is None:
            cols.append(col)
        else:
            lut = np.full(n, -1, dtype=np.int64)
            lut[keep] = np.arange(len(keep))
            cols.append(lut[col])
    out = np.stack(cols, axis=1)
    return out[(out >= 0).all(axis=1)]


def save_4dmatch_npz(
    path: str | os.PathLike,
    *,
    s_pc: np.ndarray,
    t_pc: np.ndarray,
    s2t_flow: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    correspondences: np.ndarray | None = None,
    metric_index: np.ndarray | None = None,
    s_overlap_rate: float | None = None,
    **extra,
) -> Path:
    """Write a 4DMatch-format pair atomically (float32 points, int64 indices, trans as (3, 1)).

    ``extra`` arrays or scalars are stored under their own keys (loaders ignore unknown keys).
    """
    path = Path(path)
    s_pc = np.asarray(s_pc, dtype=np.float32)
    s2t_flow = np.asarray(s2t_flow, dtype=np.float32)
    if s2t_flow.shape != s_pc.shape:
        raise ValueError(f"s2t_flow {s2t_flow.shape} must match s_pc {s_pc.shape}")
    arrays = {
        "s_pc": s_pc,
        "t_pc": np.asarray(t_pc, dtype=np.float32),
        "s2t_flow": s2t_flow,
        "rot": np.asarray(rot, dtype=np.float32).reshape(3, 3),
        "trans": np.asarray(trans, dtype=np.float32).reshape(3, 1),
    }
    if correspondences is not None:
        arrays["correspondences"] = np.asarray(correspondences, dtype=np.int64).reshape(-1, 2)
    if metric_index is not None:
        arrays["metric_index"] = np.asarray(metric_index, dtype=np.int64).reshape(-1, 1)
    if s_overlap_rate is not None:
        arrays["s_overlap_rate"] = np.asarray(s_overlap_rate, dtype=np.float32)
    for key, value in extra.items():
        arrays[key] = np.asarray(value)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return path


def read_lepard_matches(path: str | os.PathLike, like: torch.Tensor | None = None) -> Correspondences:
    """Read a Lepard match export (docs/DATA.md §D2) as correspondences between coarse nodes.

    Landmarks are ``src_pcd[0][match[:, 1]]`` → ``tgt_pcd[0][match[:, 2]]``. ``src_idx``/``tgt_idx``
    index the coarse nodes here; the matcher plugin maps them to a pair's input points. The
    confidence is the file's ``conf`` when present, else 1. ``ir_mask`` (GT inlier flags) is kept
    in ``meta['ir_mask']`` when present.
    """
    path = Path(path)
    data, keys = _open_npz(path)
    with data:
        for key in ("src_pcd", "tgt_pcd", "match"):
            if key not in keys:
                raise InputError(path, f"missing required key {key!r} of a Lepard match export")
        src_nodes = _npz_array(path, data, "src_pcd", (-1, 3)).astype(np.float64)
        tgt_nodes = _npz_array(path, data, "tgt_pcd", (-1, 3)).astype(np.float64)
        match = _npz_array(path, data, "match")
        conf = _npz_array(path, data, "conf", (-1,)).astype(np.float32) if "conf" in keys else None
        ir_mask = _npz_array(path, data, "ir_mask", (-1,)).astype(bool) if "ir_mask" in keys else None
    if not (np.isfinite(src_nodes).all() and np.isfinite(tgt_nodes).all()):
        raise InputError(path, "'src_pcd' or 'tgt_pcd' has NaN or infinite coordinates")
    if np.issubdtype(match.dtype, np.floating) and not (np.isfinite(match).all() and (match == np.round(match)).all()):
        raise InputError(path, "'match' holds values that are not whole indices")
    match = match.astype(np.int64)
    if match.ndim != 2 or match.shape[1] not in (2, 3):
        raise InputError(path, f"'match' must be (K, 3) rows (batch, src_idx, tgt_idx), got {match.shape}")
    si, ti = (match[:, 1], match[:, 2]) if match.shape[1] == 3 else (match[:, 0], match[:, 1])
    if len(match) and (si.min() < 0 or si.max() >= len(src_nodes) or ti.min() < 0 or ti.max() >= len(tgt_nodes)):
        raise InputError(path, "'match' indexes nodes that do not exist")
    if conf is None:
        conf = np.ones(len(match), dtype=np.float32)
    elif conf.shape[0] != len(match):
        raise InputError(path, f"'conf' has {conf.shape[0]} entries for {len(match)} matches")
    elif not np.isfinite(conf).all():
        raise InputError(path, "'conf' has NaN or infinite values")
    dtype = like.dtype if like is not None else torch.float32
    device = like.device if like is not None else None
    meta = {"source": str(path), "num_src_nodes": len(src_nodes), "num_tgt_nodes": len(tgt_nodes)}
    if ir_mask is not None and ir_mask.shape[0] == len(match):
        meta["ir_mask"] = ir_mask
    return Correspondences(
        src_idx=torch.as_tensor(si, device=device),
        tgt_idx=torch.as_tensor(ti, device=device),
        src_points=torch.as_tensor(src_nodes[si], dtype=dtype, device=device),
        tgt_points=torch.as_tensor(tgt_nodes[ti], dtype=dtype, device=device),
        confidence=torch.as_tensor(conf, dtype=dtype, device=device),
        meta=meta,
    )


def load_pair(
    source: str | os.PathLike | None = None,
    target: str | os.PathLike | None = None,
    pair: str | os.PathLike | None = None,
    *,
    max_points: int | None = 30000,
    seed: int = 0,
    gt: str = "auto",
) -> PointCloudPair:
    """Load a registration problem from a 4DMatch ``pair`` .npz or from two geometry files.

    ``gt`` for two files: ``"auto"`` treats them as index-aligned (vertex i ↔ vertex i, as in a
    mesh sequence) when both are meshes with the same vertex count and identical faces;
    ``"index"`` requires equal point counts and always does; ``"none"`` never does.
    """
    if pair is not None:
        if source is not None or target is not None:
            raise InputError("--pair", "give either --pair or --source/--target, not both")
        if Path(pair).suffix.lower() != ".npz":
            raise InputError(pair, "a --pair file must be a 4DMatch .npz")
        return load_4dmatch_npz(pair, max_points=max_points, seed=seed)
    if source is None or target is None:
        raise InputError("--source/--target", "both a source and a target are needed (or --pair)")
    if gt not in ("auto", "index", "none"):
        raise InputError("--set io.gt", f"expected auto, index or none, got {gt!r}")
    if Path(source).suffix.lower() == ".npz" or Path(target).suffix.lower() == ".npz":
        raise InputError(source if Path(source).suffix.lower() == ".npz" else target,
                         "a 4DMatch .npz holds a whole pair: pass it with --pair")
    from .progress import bar

    from concurrent.futures import ThreadPoolExecutor

    caught: list[str] = []
    with collect_warnings(caught), bar(desc="load", total=2, unit="file") as progress, ThreadPoolExecutor(1) as pool:
        # the target is parsed beside the source (much of a large file's parsing and checking is GIL-free numpy);
        # a bad source is still the error reported first
        pending = pool.submit(read_geometry, target)
        src_geo = read_geometry(source)
        progress.update()
        tgt_geo = pending.result()
        progress.update()
    same_topology = (
        src_geo.mesh is not None and tgt_geo.mesh is not None
        and src_geo.points.shape == tgt_geo.points.shape
        and np.array_equal(src_geo.mesh.faces, tgt_geo.mesh.faces)
    )
    index_gt = gt == "index" or (gt == "auto" and same_topology)
    if gt == "index" and src_geo.points.shape != tgt_geo.points.shape:
        raise InputError(target, f"io.gt=index needs equal point counts, got {len(src_geo.points)} and {len(tgt_geo.points)}")
    src = torch.as_tensor(src_geo.points)
    tgt = torch.as_tensor(tgt_geo.points)
    meta = {"source": str(source), "target": str(target), "gt": "index" if index_gt else "none", "warnings": caught}
    flow = (tgt - src) if index_gt else None
    return PointCloudPair(
        src=src, tgt=tgt, name=f"{Path(source).name}->{Path(target).name}",
        src_mesh=src_geo.mesh, tgt_mesh=tgt_geo.mesh, gt_s2t_flow=flow, meta=meta,
        gt_correspondences=(torch.stack([torch.arange(len(src))] * 2, 1) if index_gt else None),
    )
