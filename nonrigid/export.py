"""Writers for the pipeline's artefacts: the warped mesh or cloud, the flow, the correspondences.

Every file goes through :func:`nonrigid.fsutil.atomic_path`: it is written under a temporary name
in the target folder and renamed into place only when the writer finished, so a crash never leaves
a half-written file and never damages an existing one.

What each geometry format keeps (checked by ``tests/nonrigid/test_export.py`` with trimesh 4.x,
reading back with ``trimesh.load(path, process=False)``):

======  =====================================================================================
.ply    binary little-endian. Mesh: vertices (float32) in order, faces, per-vertex UVs
        (``s``/``t``), normals recomputed from the warped vertices, vertex colours when the input
        mesh had them. Points: a vertex-only PLY.
.obj    written here (not by trimesh) so that vertex ``i`` is line ``v`` number ``i``: ``v``, then
        ``vt`` when UVs are present, ``vn`` (recomputed), and ``f a/a/a``-style faces that use the
        same index for position, UV and normal, so no reader needs to split or merge vertices.
        Positions are written with 9 significant digits (exact for float32). When the input mesh
        carried a texture image, ``<stem>.mtl`` and ``<stem>_texture.png`` are written beside it;
        vertex colours (of a mesh without UVs) go on the ``v`` lines as ``v x y z r g b`` (0-1, no alpha).
        Points: ``v`` lines only.
.glb    trimesh's glTF exporter. With trimesh 4.x the vertex order, faces and UVs survive a
        trimesh round trip (positions are float32 in glTF; trimesh flips the V texture coordinate
        on export and back on import, as the glTF convention requires). Other glTF tools may
        re-index vertices. Points: a glTF POINTS primitive.
.off    mesh only: vertices in order and faces; no UVs or normals.
.stl    mesh only: a binary triangle soup. **Vertex order and sharing are lost** (every triangle
        stores its own three corners; readers merge them in their own order); no UVs.
.xyz    points: ``x y z`` text lines, 9 significant digits. A mesh's faces are dropped.
.pcd    points: binary PCD (float32 on disk; nonrigid.pointfiles, no Open3D). A mesh's faces are dropped.
.npy    points: (V, 3) float32. A mesh's faces are dropped.
======  =====================================================================================
"""

from __future__ import annotations

import io
import json
import numbers
import os
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .errors import InputError
from .fsutil import atomic_path
from .pointfiles import write_pcd
from .types import Correspondences, MeshData

__all__ = [
    "MESH_EXTS",
    "POINT_EXTS",
    "GEOMETRY_EXTS",
    "write_geometry",
    "write_flow",
    "write_correspondences",
]

#: Extensions that hold a mesh (faces kept).
MESH_EXTS = (".ply", ".obj", ".glb", ".off", ".stl")
#: Extensions that hold points (a mesh written to .xyz/.pcd/.npy keeps its vertices only).
POINT_EXTS = (".ply", ".obj", ".glb", ".xyz", ".pcd", ".npy")
GEOMETRY_EXTS = tuple(dict.fromkeys(MESH_EXTS + POINT_EXTS))

# Keys of the Lepard match export (docs/DATA.md §D2) plus the ones this project adds.
_CORR_KEYS = frozenset({"src_pcd", "tgt_pcd", "match", "conf", "src_idx", "tgt_idx"})


def _numpy(x: Any, dtype=None) -> np.ndarray:
    """A numpy copy-or-view of an array-like or a (possibly CUDA, possibly grad-tracking) tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check_points(label: str, x: Any) -> np.ndarray:
    arr = _numpy(x)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{label} must be (N, 3), got {tuple(arr.shape)}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{label} must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


# ----------------------------------------------------------------------------------------------
# geometry


def write_geometry(path: str | os.PathLike, vertices: Any, mesh: Optional[MeshData] = None) -> Path:
    """Write warped vertices as a mesh (when ``mesh`` is given) or as a point cloud.

    Args:
        path: output file; the format follows the extension (see the module docstring for what
            each one keeps). The parent folder is created when missing.
        vertices: (V, 3) float array or tensor, in the order of ``mesh``'s vertices.
        mesh: faces (F, 3) int indexing ``vertices``, optional UVs (V, 2); its normals are not
            used (they are recomputed from ``vertices``). ``mesh.trimesh`` supplies vertex colours
            and a texture image when it has them.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: unsupported extension, or a mesh-only extension (.off, .stl) without a mesh.
        ValueError: ``vertices`` is not (V, 3), or ``mesh`` does not fit it.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in GEOMETRY_EXTS:
        raise InputError(
            path, f"unsupported output extension {ext or '(none)'!r}; expected one of {', '.join(GEOMETRY_EXTS)}"
        )
    verts = _check_points("vertices", vertices)
    if mesh is None and ext not in POINT_EXTS:
        raise InputError(path, f"{ext} holds meshes only, but there are no faces to write (use .ply for points)")
    if mesh is not None and ext not in MESH_EXTS:
        mesh = None  # the caller asked for a points format: keep the vertices, drop the faces
    faces = uv = None
    if mesh is not None:
        faces, uv = _check_mesh(verts, mesh)
    path.parent.mkdir(parents=True, exist_ok=True)

    if ext == ".npy":
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, verts.astype(np.float32))
    elif ext == ".xyz":
        with atomic_path(path) as tmp, open(tmp, "w") as fh:
            np.savetxt(fh, verts, fmt="%.9g")
    elif ext == ".pcd":
        _write_pcd(path, verts)
    elif ext == ".obj":
        _write_obj(path, verts, faces, uv, mesh)
    else:
        _write_with_trimesh(path, ext, verts, faces, uv, mesh)
    return path


def _check_mesh(verts: np.ndarray, mesh: MeshData) -> tuple[np.ndarray, Optional[np.ndarray]]:
    faces = _numpy(mesh.faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"mesh.faces must be (F, 3), got {tuple(faces.shape)}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"mesh.faces must be integer indices, got dtype {faces.dtype}")
    faces = faces.astype(np.int64, copy=False)
    if faces.size and (faces.min() < 0 or faces.max() >= verts.shape[0]):
        raise ValueError(
            f"mesh.faces index vertices in [{faces.min()}, {faces.max()}] but vertices has {verts.shape[0]} rows"
        )
    uv = None
    if mesh.uv is not None:
        uv = _numpy(mesh.uv, np.float64)
        if uv.shape != (verts.shape[0], 2):
            raise ValueError(f"mesh.uv must be (V, 2) = ({verts.shape[0]}, 2), got {tuple(uv.shape)}")
    return faces, uv


def _vertex_colors(mesh: Optional[MeshData], num_vertices: int) -> Optional[np.ndarray]:
    """(V, 4) uint8 colours of the input mesh, when it had one per vertex."""
    visual = getattr(getattr(mesh, "trimesh", None), "visual", None)
    if visual is None or getattr(visual, "kind", None) != "vertex":
        return None
    colors = np.asarray(visual.vertex_colors)
    return colors if colors.shape[0] == num_vertices else None


def _texture_material(mesh: Optional[MeshData]):
    visual = getattr(getattr(mesh, "trimesh", None), "visual", None)
    return getattr(visual, "material", None)


def _texture_image(mesh: Optional[MeshData]):
    """The input mesh's texture image (a PIL image), or None."""
    material = _texture_material(mesh)
    if material is None:
        return None
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    # trimesh gives a mesh that has UVs but no texture a placeholder one-colour 2x2 image
    # (``empty_material``); a uniform image carries nothing worth a side file.
    extrema = image.convert("RGBA").getextrema()
    if all(lo == hi for lo, hi in extrema):
        return None
    return image


def _build_trimesh(verts: np.ndarray, faces: np.ndarray, uv: Optional[np.ndarray], mesh: MeshData):
    import trimesh

    visual = None
    if uv is not None:
        visual = trimesh.visual.TextureVisuals(uv=uv, material=_texture_material(mesh))
    else:
        colors = _vertex_colors(mesh, verts.shape[0])
        if colors is not None:
            visual = trimesh.visual.ColorVisuals(vertex_colors=colors)
    # process=False/validate=False: no merging, no reordering, no dropped faces. Normals are recomputed from the
    # warped vertices (area-weighted, vertex_normals below; trimesh's own angle-weighted ones took 5 s of the 6 s
    # it spent writing a 1.35 M-vertex mesh).
    return trimesh.Trimesh(vertices=verts, faces=faces, visual=visual, vertex_normals=vertex_normals(verts, faces),
                           process=False, validate=False)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the sum of the adjacent faces' cross products (area-weighted), normalised;
    (0, 0, 0) for a vertex in no face or only in degenerate ones. ``verts`` (V, 3), ``faces`` (F, 3) int."""
    x, y, z = (np.ascontiguousarray(np.asarray(verts, dtype=np.float64)[:, c]) for c in range(3))
    i, j, k = (np.ascontiguousarray(faces[:, c]) for c in range(3))
    ax, ay, az = x[j] - x[i], y[j] - y[i], z[j] - z[i]  # edge i -> j of every face
    bx, by, bz = x[k] - x[i], y[k] - y[i], z[k] - z[i]  # edge i -> k
    cross = (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)  # |.| = twice the face's area
    normals = np.zeros((len(verts), 3))
    for corner in (i, j, k):
        for c in range(3):
            normals[:, c] += np.bincount(corner, weights=cross[c], minlength=len(verts))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _write_with_trimesh(path: Path, ext: str, verts, faces, uv, mesh) -> None:
    import trimesh
    from trimesh.exchange import gltf, off, ply, stl

    geom = trimesh.PointCloud(verts) if faces is None else _build_trimesh(verts, faces, uv, mesh)
    with atomic_path(path) as tmp:
        # Exporters are called directly (bytes out) so no writer guesses the format from the
        # temporary file name or drops side files next to it.
        if ext == ".ply":
            data = ply.export_ply(geom, encoding="binary", vertex_normal=faces is not None)
        elif ext == ".glb":
            data = gltf.export_glb(trimesh.Scene(geom), include_normals=faces is not None)
        elif ext == ".off":
            data = off.export_off(geom, digits=9)
        elif ext == ".stl":
            data = stl.export_stl(geom)
        else:  # pragma: no cover - guarded by write_geometry
            raise AssertionError(ext)
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


def _write_pcd(path: Path, verts: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        write_pcd(tmp, verts)  # numpy only: writing a cloud needs no system library


def _write_obj(path: Path, verts, faces, uv, mesh) -> None:
    lines = io.StringIO()
    lines.write("# written by nonrigid.export: vertex i of the input is v line i\n")
    image = _texture_image(mesh) if uv is not None else None
    mtl_name = f"{path.stem}.mtl"
    if image is not None:
        lines.write(f"mtllib {mtl_name}\nusemtl material0\n")
    colors = _vertex_colors(mesh, verts.shape[0]) if faces is not None and uv is None else None
    if colors is None:
        np.savetxt(lines, verts, fmt="v %.9g %.9g %.9g")
    else:  # the common extension "v x y z r g b", colours in [0, 1] (the alpha channel is not kept)
        np.savetxt(lines, np.c_[verts, colors[:, :3] / 255.0], fmt="v %.9g %.9g %.9g %.6f %.6f %.6f")
    if faces is None:
        text = lines.getvalue()
    else:
        import trimesh

        normals = vertex_normals(verts, faces)
        if uv is not None:
            np.savetxt(lines, uv, fmt="vt %.9g %.9g")
        np.savetxt(lines, normals, fmt="vn %.6f %.6f %.6f")
        one = faces + 1  # OBJ indices are 1-based
        if uv is not None:
            face_rows = np.repeat(one, 3, axis=1)  # a/a/a b/b/b c/c/c: position, uv, normal
            np.savetxt(lines, face_rows, fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
        else:
            face_rows = np.repeat(one, 2, axis=1)  # a//a b//b c//c: position, normal
            np.savetxt(lines, face_rows, fmt="f %d//%d %d//%d %d//%d")
        text = lines.getvalue()
    if image is not None:
        # Side files first, so the .obj never names a material that is not there yet.
        texture_name = f"{path.stem}_texture.png"
        with atomic_path(path.with_name(texture_name)) as tmp:
            image.save(tmp, format="PNG")
        mtl = f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture_name}\n"
        with atomic_path(path.with_name(mtl_name)) as tmp:
            tmp.write_text(mtl)
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# ----------------------------------------------------------------------------------------------
# flow and correspondences


def write_flow(path: str | os.PathLike, flow: Any) -> Path:
    """Write the predicted scene flow ``flow: (N, 3)`` (warped − src, metres) as float32 ``.npy``.

    Raises:
        InputError: ``path`` does not end in ``.npy``.
        ValueError: ``flow`` is not (N, 3).
    """
    path = Path(path)
    if path.suffix.lower() != ".npy":
        raise InputError(path, f"unsupported output extension {path.suffix or '(none)'!r} for a flow; expected .npy")
    arr = _check_points("flow", flow).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, arr)
    return path


def _meta_value(key: str, value: Any) -> Optional[np.ndarray]:
    """A metadata value as an array ``np.load(allow_pickle=False)`` can read back, or None to skip."""
    if value is None:
        return None
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    if isinstance(value, (str, bool, numbers.Number, np.generic)):
        return np.asarray(value)
    if isinstance(value, np.ndarray) and value.dtype != object:
        return value  # e.g. Lepard's ir_mask (K,) bool
    try:
        return np.asarray(json.dumps(value))  # lists, dicts: stored as a JSON string
    except TypeError:
        return np.asarray(str(value))


def write_correspondences(path: str | os.PathLike, corr: Correspondences, **meta: Any) -> Path:
    """Write correspondences as ``.npz`` in the Lepard match-export layout (docs/DATA.md §D2).

    Keys:
        src_pcd: (1, K, 3) float32, the correspondence source points ``corr.src_points``.
        tgt_pcd: (1, K, 3) float32, the target points ``corr.tgt_points``.
        match: (K, 3) int64 rows ``(0, k, k)``, so ``src_pcd[0][match[:, 1]]`` →
            ``tgt_pcd[0][match[:, 2]]`` are the landmarks, as for a Lepard file.
        conf: (K,) float32 confidence.
        src_idx, tgt_idx: (K,) int64 indices into the pair's input source / target points.
        and one key per metadata entry: ``corr.meta`` updated with ``meta`` (pair name, matcher,
        threshold, steps, seed, ...). Scalars are 0-d arrays (strings as unicode), arrays are kept
        (e.g. ``ir_mask``), other values (lists, dicts) are JSON strings; None is skipped.
        Everything reads back with ``np.load(path, allow_pickle=False)``.

    Raises:
        InputError: ``path`` does not end in ``.npz``.
        ValueError: a metadata key collides with one of the array keys above.
    """
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise InputError(
            path, f"unsupported output extension {path.suffix or '(none)'!r} for correspondences; expected .npz"
        )
    num = len(corr)
    arrays: dict[str, np.ndarray] = {
        "src_pcd": _numpy(corr.src_points, np.float32).reshape(1, num, 3),
        "tgt_pcd": _numpy(corr.tgt_points, np.float32).reshape(1, num, 3),
        "match": np.stack([np.zeros(num, np.int64), np.arange(num), np.arange(num)], axis=1).astype(np.int64),
        "conf": _numpy(corr.confidence, np.float32).reshape(num),
        "src_idx": _numpy(corr.src_idx, np.int64).reshape(num),
        "tgt_idx": _numpy(corr.tgt_idx, np.int64).reshape(num),
    }
    clash = sorted(_CORR_KEYS & set(meta))
    if clash:
        raise ValueError(f"metadata keys {clash} collide with the correspondence arrays")
    for key, value in {**corr.meta, **meta}.items():
        if key in _CORR_KEYS:
            continue  # a matcher's own meta entry never overrides the arrays
        arr = _meta_value(key, value)
        if arr is not None:
            arrays[str(key)] = arr
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    return path
