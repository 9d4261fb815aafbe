"""Triangle-mesh geometry on numpy arrays, and the mesh-quality report of a warped mesh.

Pure functions over ``vertices: (V, 3) float`` and ``faces: (F, 3) int``; nothing here reads files or
holds state. Used by the refinement stage (:mod:`nonrigid.refine`) and by the pipeline's mesh-quality
report (:func:`mesh_quality`, written to ``report.json`` and ``metrics.json``).

Surface distances are exact point-to-triangle distances to a set of candidate triangles per query: the
triangles whose centroids are among the ``k`` nearest and every triangle around the nearest vertex. On
any mesh whose triangles are not extreme slivers that is the closest triangle; otherwise the value is an
upper bound on the true distance.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = [
    "mesh_edges",
    "boundary_vertices",
    "face_normals",
    "vertex_normals",
    "vertex_areas",
    "closest_point_on_triangles",
    "surface_distance",
    "closest_rotations",
    "one_ring_rotations",
    "flipped_faces",
    "folded_faces",
    "edge_distortion",
    "mesh_quality",
]


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh: (E, 2) int64, each edge once with ``i < j``, sorted."""
    edges, _ = _unique_edges(faces)
    return edges


def _unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edges (E, 2) with i < j, sorted; how many triangles use each (E,)). One int64 key per edge (i · n + j) and
    a 1-D unique: the same result as ``np.unique(pairs, axis=0)``, which took 10 s for 2.7 M triangles."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    pairs.sort(axis=1)
    n = int(faces.max()) + 1 if faces.size else 1
    keys, counts = np.unique(pairs[:, 0] * n + pairs[:, 1], return_counts=True)
    return np.stack([keys // n, keys % n], axis=1), counts


def boundary_vertices(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) bool: vertices on an edge that only one triangle uses (the border of an open mesh)."""
    edges, counts = _unique_edges(faces)
    mask = np.zeros(int(num_vertices), dtype=bool)
    mask[edges[counts == 1].reshape(-1)] = True
    return mask


def face_normals(vertices: np.ndarray, faces: np.ndarray, unit: bool = True) -> np.ndarray:
    """(F, 3) normals ``(b − a) × (c − a)``; unit length when ``unit`` (zero for degenerate triangles),
    else twice the triangle's area long."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if not unit:
        return cross
    norm = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals, the area-weighted sum of the adjacent triangles' normals (zero for a
    vertex no triangle uses)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    cross = face_normals(v, f, unit=False)
    out = np.zeros_like(v)
    for corner in range(3):
        for axis in range(3):
            out[:, axis] += np.bincount(f[:, corner], weights=cross[:, axis], minlength=len(v))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) lumped vertex areas: a third of the area of every triangle around the vertex."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    third = np.linalg.norm(face_normals(v, f, unit=False), axis=1) / 6.0
    return np.bincount(f.reshape(-1), weights=np.repeat(third, 3), minlength=len(v))


def closest_point_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The closest point of triangle (a, b, c) to each point: all (P, 3), row by row.

    The Voronoi-region test of the triangle's vertices, edges and interior (barycentric dot products);
    degenerate triangles fall into a vertex or edge region.
    """
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (points, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = np.where(denom != 0, vb / denom, 0.0)
        w_in = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v_in[:, None] + ac * w_in[:, None]  # interior
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        region = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out = np.where(region[:, None], b + (c - b) * np.nan_to_num(w_bc)[:, None], out)
        w_ac = d2 / (d2 - d6)
        region = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out = np.where(region[:, None], a + ac * np.nan_to_num(w_ac)[:, None], out)
        region = (d6 >= 0) & (d5 <= d6)
        out = np.where(region[:, None], c, out)
        v_ab = d1 / (d1 - d3)
        region = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out = np.where(region[:, None], a + ab * np.nan_to_num(v_ab)[:, None], out)
        region = (d3 >= 0) & (d4 <= d3)
        out = np.where(region[:, None], b, out)
        region = (d1 <= 0) & (d2 <= 0)
        out = np.where(region[:, None], a, out)
    return out


def _vertex_faces(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V, max valence) int64: the triangles around each vertex, padded with -1."""
    flat = faces.reshape(-1)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=num_vertices)
    width = max(1, int(counts.max()) if counts.size else 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(flat.size) - np.repeat(starts, counts)
    table = np.full((num_vertices, width), -1, dtype=np.int64)
    table[flat[order], rank] = order // 3
    return table


def surface_distance(points: np.ndarray, target_vertices: np.ndarray, target_faces: Optional[np.ndarray] = None,
                     k: int = 8, chunk: int = 65536) -> np.ndarray:
    """(P,) distance from each point to the target: its surface when ``target_faces`` is given (exact
    point-to-triangle distance over the candidate triangles of the module docstring), else its nearest point."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    verts = np.asarray(target_vertices, dtype=np.float64).reshape(-1, 3)
    vertex_tree = cKDTree(verts)
    near_dist, near_vertex = vertex_tree.query(pts, k=1)
    if target_faces is None or len(target_faces) == 0:
        return np.asarray(near_dist, dtype=np.float64)
    faces = np.asarray(target_faces, dtype=np.int64).reshape(-1, 3)
    centroids = verts[faces].mean(axis=1)
    k = min(int(k), len(faces))
    _, near_faces = cKDTree(centroids).query(pts, k=k)
    near_faces = np.asarray(near_faces, dtype=np.int64).reshape(len(pts), k)
    around = _vertex_faces(faces, len(verts))[near_vertex]  # (P, valence)
    candidates = np.concatenate([near_faces, around], axis=1)
    out = np.empty(len(pts))
    for start in range(0, len(pts), chunk):
        cand = candidates[start:start + chunk]
        valid = cand >= 0
        tri = faces[np.where(valid, cand, 0)]  # (c, m, 3)
        q = np.repeat(pts[start:start + chunk], cand.shape[1], axis=0)
        closest = closest_point_on_triangles(q, verts[tri[..., 0]].reshape(-1, 3), verts[tri[..., 1]].reshape(-1, 3),
                                             verts[tri[..., 2]].reshape(-1, 3))
        dist = np.linalg.norm(closest - q, axis=1).reshape(cand.shape)
        out[start:start + chunk] = np.where(valid, dist, np.inf).min(axis=1)
    return np.minimum(out, near_dist)


def closest_rotations(mats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the rotation nearest (Frobenius) to each matrix: U Vᵀ of its SVD, the sign of the last singular
    vector flipped where that would be a reflection."""
    u, _, vt = np.linalg.svd(mats)
    rot = u @ vt
    flip = np.linalg.det(rot) < 0
    if flip.any():
        u[flip, :, 2] *= -1
        rot[flip] = u[flip] @ vt[flip]
    return rot


def one_ring_rotations(rest: np.ndarray, current: np.ndarray, edges: np.ndarray,
                       weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(V, 3, 3) per vertex, the rotation R_i minimising Σ_j w_ij ‖(p_i − p_j) − R_i (r_i − r_j)‖² over its edges
    (E, 2) with ``weights`` (E,) (None: 1): the closest rotation to Σ_j w_ij (p_i − p_j)(r_i − r_j)ᵀ (the local step
    of as-rigid-as-possible)."""
    rest = np.asarray(rest, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    e_rest = rest[edges[:, 0]] - rest[edges[:, 1]]
    e_cur = current[edges[:, 0]] - current[edges[:, 1]]
    outer = np.einsum("ei,ej->eij", e_cur, e_rest).reshape(-1, 9)  # the same for both directions of an edge
    if weights is not None:
        outer = outer * np.asarray(weights, dtype=np.float64)[:, None]
    cov = np.zeros((len(rest), 9))
    for col in range(9):
        cov[:, col] = (np.bincount(edges[:, 0], weights=outer[:, col], minlength=len(rest))
                       + np.bincount(edges[:, 1], weights=outer[:, col], minlength=len(rest)))
    return closest_rotations(cov.reshape(-1, 3, 3))


def flipped_faces(src_vertices: np.ndarray, warped_vertices: np.ndarray, faces: np.ndarray,
                  remove_rotation: bool = False) -> np.ndarray:
    """(F,) bool: triangles whose warped normal points against their source normal (dot < 0); degenerate
    source or warped triangles count as not flipped. With ``remove_rotation`` the source is first turned by the
    rotation that best aligns it with the warped mesh as a whole (Kabsch), so that a change of pose is no flip;
    a part that turned by more than 90° still counts (see :func:`folded_faces`)."""
    src = np.asarray(src_vertices, dtype=np.float64)
    warped = np.asarray(warped_vertices, dtype=np.float64)
    before = face_normals(src, faces, unit=False)
    if remove_rotation:
        cov = (warped - warped.mean(0)).T @ (src - src.mean(0))
        before = before @ closest_rotations(cov[None])[0].T
    after = face_normals(warped, faces, unit=False)
    return np.einsum("ij,ij->i", before, after) < 0


def folded_faces(src_vertices: np.ndarray, warped_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: triangles folded over by the warp: the warped normal points against the source normal turned by
    the local rotation of the triangle's corners (:func:`one_ring_rotations`, summed over the three), so that a
    change of pose or an articulated part that turned by any angle is no fold, and an inverted triangle is."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rotations = one_ring_rotations(src_vertices, warped_vertices, mesh_edges(faces))
    before = face_normals(src_vertices, faces, unit=False)
    turned = np.einsum("fkij,fj->fi", rotations[faces], before)
    after = face_normals(warped_vertices, faces, unit=False)
    return np.einsum("ij,ij->i", turned, after) < 0


def edge_distortion(src_vertices: np.ndarray, warped_vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) |l'/l − 1| for each edge of source length l > 0 and warped length l' (zero-length source edges are left
    out)."""
    src = np.asarray(src_vertices, dtype=np.float64)
    warped = np.asarray(warped_vertices, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    before = np.linalg.norm(src[edges[:, 0]] - src[edges[:, 1]], axis=1)
    after = np.linalg.norm(warped[edges[:, 0]] - warped[edges[:, 1]], axis=1)
    keep = before > 0
    return np.abs(after[keep] / before[keep] - 1.0)


SURFACE_DISTANCE_POINTS = 20_000
"""Warped vertices whose surface distance :func:`mesh_quality` measures, at most (a seeded subset above)."""


def mesh_quality(src_vertices: np.ndarray, warped_vertices: np.ndarray, faces: np.ndarray,
                 target_points: np.ndarray, target_faces: Optional[np.ndarray] = None,
                 landmark_src_idx: Optional[np.ndarray] = None,
                 landmark_tgt_points: Optional[np.ndarray] = None,
                 max_points: Optional[int] = SURFACE_DISTANCE_POINTS, seed: int = 0) -> dict:
    """The quality of a warped mesh against its target, as plain floats (lengths in the inputs' units).

    Args:
        src_vertices, warped_vertices: (V, 3) the source mesh before and after the registration.
        faces: (F, 3) the source's triangles.
        target_points: (M, 3) the target's vertices or points; ``target_faces`` (T, 3) when it is a mesh.
        landmark_src_idx: (K,) source vertex indices, ``landmark_tgt_points`` (K, 3) where they should land.
        max_points, seed: a mesh of more vertices has its surface distance measured on a fixed random subset of
            ``max_points`` of them (``seed``; the count is ``surface_distance.sampled``), so that the report does
            not grow with the input (every vertex of a 1.35 M-vertex mesh took over 8 minutes); None: every vertex.

    Returns:
        ``{"surface_distance": {"mean", "max", "p50", "p90", "to": "surface" | "points", "sampled"},
        "landmark_error": mean distance of the warped landmark vertices to their targets (None without
        landmarks), "num_landmarks", "flipped_faces": triangles whose normal points against the source's
        (dot < 0, after the best global rotation: a part turned by more than 90° counts), "folded_faces":
        triangles inverted relative to their neighbourhood's own rotation (:func:`folded_faces`), "num_faces",
        "edge_distortion": {"p50", "p90", "p99"} of |l'/l − 1| over the source's edges}``.
    """
    warped = np.asarray(warped_vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    measured = warped
    if max_points is not None and len(warped) > max_points:
        measured = warped[np.sort(np.random.default_rng(seed).choice(len(warped), int(max_points), replace=False))]
    dist = surface_distance(measured, target_points, target_faces)
    distortion = edge_distortion(src_vertices, warped, mesh_edges(faces))
    landmark_error = None
    num_landmarks = 0
    if landmark_src_idx is not None and len(landmark_src_idx):
        idx = np.asarray(landmark_src_idx, dtype=np.int64)
        num_landmarks = int(idx.size)
        landmark_error = float(np.linalg.norm(warped[idx] - np.asarray(landmark_tgt_points, dtype=np.float64),
                                              axis=1).mean())

    def pct(values: np.ndarray, q: float) -> Optional[float]:
        return float(np.percentile(values, q)) if values.size else None

    return {
        "surface_distance": {"mean": float(dist.mean()), "max": float(dist.max()), "p50": pct(dist, 50),
                             "p90": pct(dist, 90), "to": "surface" if target_faces is not None and len(target_faces)
                             else "points", "sampled": int(len(measured))},
        "landmark_error": landmark_error,
        "num_landmarks": num_landmarks,
        "flipped_faces": int(flipped_faces(src_vertices, warped, faces, remove_rotation=True).sum()),
        "folded_faces": int(folded_faces(src_vertices, warped, faces).sum()),
        "num_faces": int(len(faces)),
        "edge_distortion": {"p50": pct(distortion, 50), "p90": pct(distortion, 90), "p99": pct(distortion, 99)},
    }
