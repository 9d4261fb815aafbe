"""Virtual depth cameras: ray-cast depth, back-projection, 4DMatch-style pairs with exact flow.

Cameras follow the OpenCV convention used by 4DMatch / DeformingThings4D: x right, y down, z
forward; a pixel (u, v) (column, row, integer centres) at depth z back-projects to
``((u - cx) z / fx, (v - cy) z / fy, z)``. Poses are ``T_world_cam`` (camera-to-world, the
convention of DeformingThings4D's ``cam1extr.txt``).

Ground truth is exact: every rendered pixel remembers the triangle it hit and the barycentric
coordinates of the hit, and the same barycentric point on the *deformed* triangle is where that
surface point went. Depth is ray-cast with ``open3d.t.geometry.RaycastingScene`` on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

from ..errors import InputError

__all__ = [
    "require_open3d",
    "IMAGE_WIDTH",
    "IMAGE_HEIGHT",
    "FOCAL",
    "default_intrinsics",
    "Camera",
    "look_at",
    "transform_points",
    "RayHits",
    "raycast",
    "backproject",
    "barycentric_points",
    "corrupt_depth",
    "voxel_pick",
    "View",
    "render_view",
    "RenderedPair",
    "overlap_correspondences",
    "assemble_pair",
    "render_pair",
]

#: DeformingThings4D / 4DMatch virtual camera (``cam1intr.txt``): 512 x 500 pixels.
IMAGE_WIDTH = 512
IMAGE_HEIGHT = 500
FOCAL = 443.6769409179687500


def default_intrinsics() -> np.ndarray:
    """(3, 3) float64: fx = fy = 443.68, cx = 256, cy = 250 (the 4DMatch camera)."""
    return np.array([[FOCAL, 0.0, 256.0], [0.0, FOCAL, 250.0], [0.0, 0.0, 1.0]])


def require_open3d():
    """The ``open3d`` module, or InputError naming the system package to install when it cannot load.

    Open3D's wheel links ``libusb-1.0``, ``libgomp`` and ``libEGL``/``libGL``, which a minimal Linux
    image lacks; only ray casting (``synth``, ``convert meshes --views``) needs it.
    """
    try:
        import open3d
    except ModuleNotFoundError:
        raise InputError("open3d", "is not installed; ray casting needs it: pip install open3d") from None
    except (ImportError, OSError) as exc:  # the wheel is there, a system library it links is not
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError("open3d", f"cannot be loaded ({reason}); ray casting needs it: install the system "
                                   "libraries with `sh scripts/setup_system.sh` (Debian/Ubuntu: apt-get install "
                                   "libusb-1.0-0 libgomp1 libegl1 libgl1)") from None
    return open3d


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera.

    Fields:
        K: (3, 3) intrinsics.
        T_world_cam: (4, 4) camera-to-world pose (OpenCV axes: x right, y down, z forward).
        width, height: image size in pixels.
    """

    K: np.ndarray
    T_world_cam: np.ndarray
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT

    @property
    def T_cam_world(self) -> np.ndarray:
        """(4, 4) world-to-camera transform (rigid inverse of the pose)."""
        rot, trans = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ trans
        return out

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.T_world_cam[:3, 3].copy()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) ``T_world_cam`` of an OpenCV camera at ``eye`` (3,) looking at ``target`` (3,).

    The image's y axis points along ``-up`` projected on the image plane (``up`` is world +z by
    default, like DeformingThings4D). Raises ValueError when ``eye`` and ``target`` coincide; an
    ``up`` parallel to the view direction falls back to another axis.
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    z = target - eye
    norm = np.linalg.norm(z)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z = z / norm
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight along `up`: any horizontal x will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points -> (N, 3) float64."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


class RayHits(NamedTuple):
    """Per-pixel ray-cast result of one camera.

    Fields:
        depth: (H, W) float64 camera-frame z of the hit (metres); 0 where the ray missed.
        primitive_ids: (H, W) int64 triangle index of the hit; -1 where the ray missed.
        uv: (H, W, 2) float64 barycentric (u, v) of the hit: point = (1-u-v) a + u b + v c.
    """

    depth: np.ndarray
    primitive_ids: np.ndarray
    uv: np.ndarray


def _pixel_directions(camera: Camera) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1, so that ray length t equals depth."""
    K = camera.K
    u = np.arange(camera.width, dtype=np.float64)
    v = np.arange(camera.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)  # (H, W) each
    return np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)


def raycast(vertices: np.ndarray, faces: np.ndarray, camera: Camera, nthreads: int = 0) -> RayHits:
    """Ray-cast a triangle mesh into a depth image.

    Args:
        vertices: (V, 3) float world coordinates.
        faces: (F, 3) int triangle vertex indices.
        camera: the viewing camera.
        nthreads: Open3D worker threads (0 = all cores; 1 inside a process pool).
    """
    o3d = require_open3d()

    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    dirs_cam = _pixel_directions(camera)  # (H, W, 3)
    rot, eye = camera.T_world_cam[:3, :3], camera.T_world_cam[:3, 3]
    dirs_world = dirs_cam @ rot.T  # lengths unchanged, so t_hit stays the depth
    rays = np.concatenate([np.broadcast_to(eye, dirs_world.shape), dirs_world], axis=-1)
    result = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)), nthreads=nthreads)
    t_hit = result["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit)
    prim = result["primitive_ids"].numpy().astype(np.int64)
    prim[~hit] = -1
    depth = np.where(hit, t_hit, 0.0)
    uv = result["primitive_uvs"].numpy().astype(np.float64)
    uv[~hit] = 0.0
    return RayHits(depth=depth, primitive_ids=prim, uv=uv)


def backproject(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image; pixels with zero or non-finite depth are skipped.

    Args:
        depth: (H, W) float depth in metres (camera-frame z).
        K: (3, 3) intrinsics.
    Returns:
        points: (N, 3) float64 camera-frame points, row-major pixel order.
        pixels: (N, 2) int64 (row, column) of each point.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[rows, cols]
    points = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
    return points, np.stack([rows, cols], axis=1).astype(np.int64)


def barycentric_points(vertices: np.ndarray, faces: np.ndarray, primitive_ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Points at barycentric (u, v) of triangles: (1-u-v) a + u b + v c.

    Args:
        vertices: (V, 3); faces: (F, 3); primitive_ids: (N,) triangle indices; uv: (N, 2).
    Returns:
        (N, 3) float64.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)[primitive_ids]]  # (N, 3 corners, 3)
    u, v = uv[:, 0:1], uv[:, 1:2]
    return (1.0 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]


def corrupt_depth(
    depth: np.ndarray, rng: np.random.Generator, noise: float = 0.0, missing: float = 0.0, blob_px: float = 4.0
) -> np.ndarray:
    """Sensor-like corruption of a depth image (zeros stay zeros = no measurement).

    Args:
        depth: (H, W) depth in metres, 0 where empty.
        noise: standard deviation (metres) of Gaussian noise added along each ray.
        missing: fraction in [0, 1) of valid pixels to drop (set to 0).
        blob_px: dropout comes in blobs: a white-noise image is blurred with a Gaussian of this
            standard deviation (pixels) and the lowest ``missing`` share of valid pixels is
            dropped; 0 drops independent pixels.
    Returns:
        (H, W) float64 new depth image.
    """
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    if not 0.0 <= missing < 1.0:
        raise ValueError(f"missing must be in [0, 1), got {missing}")
    out = np.array(depth, dtype=np.float64, copy=True)
    valid = out > 0
    if missing > 0 and valid.any():
        field = rng.standard_normal(out.shape)
        if blob_px > 0:
            from scipy.ndimage import gaussian_filter

            field = gaussian_filter(field, blob_px)
        cut = np.quantile(field[valid], missing)
        out[valid & (field < cut)] = 0.0
        valid = out > 0
    if noise > 0:
        out[valid] += rng.normal(0.0, noise, size=int(valid.sum()))
        out[out <= 0] = 0.0
    return out


def voxel_pick(points: np.ndarray, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of one randomly chosen point per occupied voxel (sorted).

    Unlike a voxel *average*, every kept point is a real measurement, so its exact ground truth
    (triangle and barycentric coordinates) survives the subsampling.

    Args:
        points: (N, 3); voxel: edge length in metres (<= 0 keeps everything).
    Returns:
        (K,) int64, K <= N.
    """
    n = len(points)
    if voxel <= 0 or n == 0:
        return np.arange(n, dtype=np.int64)
    keys = np.floor(np.asarray(points) / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = np.ravel_multi_index(keys.T, dims)
    order = rng.permutation(n)
    _, first = np.unique(flat[order], return_index=True)
    return np.sort(order[first])


@dataclass
class View:
    """One rendered, subsampled partial scan.

    Fields:
        points: (N, 3) float64 camera-frame points (after depth corruption).
        primitive_ids: (N,) int64 triangle each point's ray hit.
        uv: (N, 2) float64 barycentric coordinates of the hit.
        pixels: (N, 2) int64 (row, column).
        camera: the camera that saw it.
    """

    points: np.ndarray
    primitive_ids: np.ndarray
    uv: np.ndarray
    pixels: np.ndarray
    camera: Camera


def render_view(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    rng: np.random.Generator,
    *,
    noise: float = 0.0,
    missing: float = 0.0,
    blob_px: float = 4.0,
    voxel: float = 0.0,
    max_points: Optional[int] = None,
    nthreads: int = 0,
) -> View:
    """Ray-cast, corrupt, back-project and subsample one view of a mesh (see :func:`raycast`)."""
    hits = raycast(vertices, faces, camera, nthreads=nthreads)
    depth = corrupt_depth(hits.depth, rng, noise=noise, missing=missing, blob_px=blob_px)
    points, pixels = backproject(depth, camera.K)
    keep = voxel_pick(points, voxel, rng)
    if max_points is not None and len(keep) > max_points:
        keep = np.sort(rng.choice(keep, size=max_points, replace=False))
    points, pixels = points[keep], pixels[keep]
    prim = hits.primitive_ids[pixels[:, 0], pixels[:, 1]]
    uv = hits.uv[pixels[:, 0], pixels[:, 1]]
    return View(points=points, primitive_ids=prim, uv=uv, pixels=pixels, camera=camera)


@dataclass
class RenderedPair:
    """A 4DMatch-format pair with exact ground truth (relation R·(s_pc + s2t_flow) + t ≈ t_pc).

    Fields:
        s_pc: (N, 3) source points, source-camera frame.
        t_pc: (M, 3) target points, target-camera frame.
        s2t_flow: (N, 3) motion of each source point's surface point, source-camera frame.
        rot: (3, 3), trans: (3,) ``T_tgtcam_srccam``.
        correspondences: (K, 2) int64 [src_idx, tgt_idx]: nearest target point within ``radius``.
        overlap: share of source points whose warped position has a target point within
            ``radius`` (= K / N).
        metric_index: (P,) int64 random subset of the overlapping source points, or empty.
        src_view, tgt_view: the rendered views (cameras, triangle ids).
        meta: free-form facts (family, shape, attempts, ...).
    """

    s_pc: np.ndarray
    t_pc: np.ndarray
    s2t_flow: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    correspondences: np.ndarray
    overlap: float
    metric_index: np.ndarray
    src_view: View
    tgt_view: View
    meta: dict = field(default_factory=dict)

    def warped_source(self) -> np.ndarray:
        """(N, 3) R·(s_pc + s2t_flow) + t: the source points moved into the target frame."""
        return (self.s_pc + self.s2t_flow) @ self.rot.T + self.trans

    def npz_arrays(self) -> dict:
        """Keyword arguments for :func:`nonrigid.io.save_4dmatch_npz` (plus camera extras)."""
        return {
            "s_pc": self.s_pc,
            "t_pc": self.t_pc,
            "s2t_flow": self.s2t_flow,
            "rot": self.rot,
            "trans": self.trans,
            "correspondences": self.correspondences,
            "metric_index": self.metric_index,
            "s_overlap_rate": self.overlap,
            "has_gt_flow": np.asarray(True),
            "intrinsics": self.src_view.camera.K,
            "T_world_srccam": self.src_view.camera.T_world_cam,
            "T_world_tgtcam": self.tgt_view.camera.T_world_cam,
        }


def overlap_correspondences(warped_src: np.ndarray, tgt: np.ndarray, radius: float = 0.015) -> tuple[np.ndarray, float]:
    """Nearest target point within ``radius`` of each warped source point.

    Args:
        warped_src: (N, 3) source points moved into the target frame.
        tgt: (M, 3) target points.
    Returns:
        correspondences: (K, 2) int64 [src_idx, tgt_idx]; overlap: K / N (0 for empty input).
    """
    from scipy.spatial import cKDTree

    if len(warped_src) == 0 or len(tgt) == 0:
        return np.zeros((0, 2), dtype=np.int64), 0.0
    dist, idx = cKDTree(tgt).query(warped_src, k=1, distance_upper_bound=radius)
    found = np.isfinite(dist)
    src_idx = np.nonzero(found)[0]
    corr = np.stack([src_idx, idx[found]], axis=1).astype(np.int64)
    return corr, float(found.mean())


def assemble_pair(
    src_view: View,
    tgt_view: View,
    src_vertices: np.ndarray,
    tgt_vertices: np.ndarray,
    faces: np.ndarray,
    rng: np.random.Generator,
    *,
    radius: float = 0.015,
    metric_fraction: float = 0.25,
) -> RenderedPair:
    """Exact ground truth for two rendered views of two poses of one mesh (same faces).

    The source point seen at barycentric (u, v) of triangle f is the surface point
    ``bary(src_vertices, f, u, v)``; it moved to ``bary(tgt_vertices, f, u, v)``. The flow is
    that motion expressed in the source-camera frame, so with depth noise the warped point is off
    the target surface by the same noise, as in a real scan.
    """
    T_src_world = src_view.camera.T_cam_world
    anchor_before = transform_points(T_src_world, barycentric_points(src_vertices, faces, src_view.primitive_ids, src_view.uv))
    anchor_after = transform_points(T_src_world, barycentric_points(tgt_vertices, faces, src_view.primitive_ids, src_view.uv))
    s2t_flow = anchor_after - anchor_before
    T_tgt_src = tgt_view.camera.T_cam_world @ src_view.camera.T_world_cam
    rot, trans = T_tgt_src[:3, :3], T_tgt_src[:3, 3]
    warped = (src_view.points + s2t_flow) @ rot.T + trans
    corr, overlap = overlap_correspondences(warped, tgt_view.points, radius)
    num_metric = int(min(len(corr), np.floor(metric_fraction * len(src_view.points))))
    metric_index = np.sort(rng.choice(corr[:, 0], size=num_metric, replace=False)) if num_metric > 0 else np.zeros(0, np.int64)
    return RenderedPair(
        s_pc=src_view.points, t_pc=tgt_view.points, s2t_flow=s2t_flow, rot=rot, trans=trans,
        correspondences=corr, overlap=overlap, metric_index=metric_index.astype(np.int64),
        src_view=src_view, tgt_view=tgt_view,
    )


def render_pair(
    src_vertices: np.ndarray,
    tgt_vertices: np.ndarray,
    faces: np.ndarray,
    cam_src: Camera,
    cam_tgt: Camera,
    rng: np.random.Generator,
    *,
    noise: float = 0.0,
    missing: float = 0.0,
    blob_px: float = 4.0,
    voxel: float = 0.0,
    max_points: Optional[int] = None,
    radius: float = 0.015,
    metric_fraction: float = 0.25,
    nthreads: int = 0,
) -> RenderedPair:
    """Render ``src_vertices`` from ``cam_src`` and ``tgt_vertices`` (same faces) from ``cam_tgt``.

    Args:
        src_vertices, tgt_vertices: (V, 3) world coordinates of two poses of one mesh.
        faces: (F, 3) shared triangles.
    """
    src_vertices = np.asarray(src_vertices)
    tgt_vertices = np.asarray(tgt_vertices)
    if src_vertices.shape != tgt_vertices.shape:
        raise ValueError(f"source and target vertices differ in shape: {src_vertices.shape} vs {tgt_vertices.shape}")
    kw = dict(noise=noise, missing=missing, blob_px=blob_px, voxel=voxel, max_points=max_points, nthreads=nthreads)
    src_view = render_view(src_vertices, faces, cam_src, rng, **kw)
    tgt_view = render_view(tgt_vertices, faces, cam_tgt, rng, **kw)
    return assemble_pair(src_view, tgt_view, src_vertices, tgt_vertices, faces, rng, radius=radius, metric_fraction=metric_fraction)
