"""Triangle-mesh geometry on numpy arrays, and the mesh-quality report of a warped mesh.

Pure functions over ``vertices: (V, 3) float`` and ``faces: (F, 3) int``; nothing here reads files or
holds state. Used by the refinement stage (:mod:`nonrigid.refine`) and by the pipeline's mesh-quality
report (:func:`mesh_quality`, written to ``report.json`` and ``metrics.json``).

Surface distances are exact point-to-triangle distances to a set of candidate triangles per query: every
triangle around the ``k`` nearest target vertices (only the triangles touching those vertices are indexed,
so 20 000 queries against a 2.7 M-triangle mesh cost a vertex tree and a pass over the faces). On a mesh
whose triangles are not much larger than the spacing of the vertices around them that includes the closest
triangle; otherwise the value is an upper bound on the true distance.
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
    "cluster_mesh",
    "cluster_means",
    "proxy_mesh",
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
    keys = pairs[:, 0] * n + pairs[:, 1]
    keys.sort()  # in place; np.unique(..., return_counts=True) took 8x as long as this sort on 8 M keys
    if not keys.size:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    counts = np.diff(np.r_[starts, keys.size])
    keys = keys[starts]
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
    corners = np.ascontiguousarray(f.T)  # np.take of contiguous index rows: a third of v[f[:, i]]'s time at 2.7 M
    a = np.take(v, corners[0], axis=0)
    b, c = np.take(v, corners[1], axis=0) - a, np.take(v, corners[2], axis=0) - a
    cross = np.empty_like(b)  # b × c per component: 0.085 s on 2.7 M triangles, np.cross 0.11-0.29 s
    np.multiply(b[:, 1], c[:, 2], out=cross[:, 0])
    cross[:, 0] -= b[:, 2] * c[:, 1]
    np.multiply(b[:, 2], c[:, 0], out=cross[:, 1])
    cross[:, 1] -= b[:, 0] * c[:, 2]
    np.multiply(b[:, 0], c[:, 1], out=cross[:, 2])
    cross[:, 2] -= b[:, 1] * c[:, 0]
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


def _faces_around(faces: np.ndarray, vertices: np.ndarray, num_vertices: int) -> np.ndarray:
    """(len(vertices), max valence) int64: the triangles around each of ``vertices``, padded with -1. Only the
    triangles touching those vertices are sorted, so the cost follows the query, not the mesh."""
    vertices = np.asarray(vertices, dtype=np.int64).reshape(-1)
    row_of = np.full(int(num_vertices), -1, dtype=np.int64)
    row_of[vertices] = np.arange(len(vertices))
    rows = row_of[faces]  # (F, 3)
    touching = np.flatnonzero((rows >= 0).any(axis=1))
    rows = rows[touching].reshape(-1)
    owner = np.repeat(touching, 3)
    keep = rows >= 0
    rows, owner = rows[keep], owner[keep]
    order = np.argsort(rows, kind="stable")
    rows, owner = rows[order], owner[order]
    counts = np.bincount(rows, minlength=len(vertices))
    width = max(1, int(counts.max()) if counts.size else 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    table = np.full((len(vertices), width), -1, dtype=np.int64)
    table[rows, np.arange(rows.size) - starts[rows]] = owner
    return table


def surface_distance(points: np.ndarray, target_vertices: np.ndarray, target_faces: Optional[np.ndarray] = None,
                     k: int = 8, chunk: int = 65536) -> np.ndarray:
    """(P,) distance from each point to the target: its surface when ``target_faces`` is given (exact
    point-to-triangle distance over the candidate triangles of the module docstring), else its nearest point."""
    from .ops.knn import kdtree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    verts = np.asarray(target_vertices, dtype=np.float64).reshape(-1, 3)
    k = max(1, min(int(k), len(verts)))
    near_dist, near_vertex = kdtree(verts).query(pts, k=k)
    near_dist = np.asarray(near_dist, dtype=np.float64).reshape(len(pts), k)[:, 0]
    if target_faces is None or len(target_faces) == 0:
        return near_dist
    faces = np.asarray(target_faces, dtype=np.int64).reshape(-1, 3)
    near_vertex = np.asarray(near_vertex, dtype=np.int64).reshape(len(pts), k)
    unique, inverse = np.unique(near_vertex, return_inverse=True)
    around = _faces_around(faces, unique, len(verts))  # (U, valence)
    out = np.empty(len(pts))
    for start in range(0, len(pts), chunk):
        cand = around[inverse.reshape(near_vertex.shape)[start:start + chunk]].reshape(min(chunk, len(pts) - start), -1)
        valid = cand >= 0
        tri = faces[np.where(valid, cand, 0)]  # (c, m, 3)
        q = np.repeat(pts[start:start + chunk], cand.shape[1], axis=0)
        closest = closest_point_on_triangles(q, verts[tri[..., 0]].reshape(-1, 3), verts[tri[..., 1]].reshape(-1, 3),
                                             verts[tri[..., 2]].reshape(-1, 3))
        dist = np.linalg.norm(closest - q, axis=1).reshape(cand.shape)
        out[start:start + chunk] = np.where(valid, dist, np.inf).min(axis=1)
    return np.minimum(out, near_dist)


def _closest_rotations_svd(mats: np.ndarray) -> np.ndarray:
    """U diag(1, 1, det(U Vᵀ)) Vᵀ from LAPACK's SVD of each (N, 3, 3) matrix: the reference the Jacobi path is
    tested against, and its fallback."""
    u, _, vt = np.linalg.svd(mats)
    rot = u @ vt
    flip = np.linalg.det(rot) < 0
    if flip.any():
        u[flip, :, 2] *= -1
        rot[flip] = u[flip] @ vt[flip]
    return rot


JACOBI_SWEEPS = 4
"""Cyclic Jacobi sweeps of :func:`_closest_rotations` (3 plane rotations each); rows whose off-diagonal part is not
below 1e-10 of the trace afterwards go to the SVD."""


def _closest_rotations(mats: np.ndarray, rank_tol: float = 1e-6) -> np.ndarray:
    """The closest rotations of (N, 3, 3) matrices M, elementwise over the batch (no per-matrix LAPACK call).

    Cyclic Jacobi on S = MᵀM gives V and σ² (:data:`JACOBI_SWEEPS` sweeps); with v1, v2 the two leading right
    singular vectors, u1 = M v1 / ‖M v1‖ and u2 the normalised part of M v2 orthogonal to u1,
    R = u1 v1ᵀ + u2 v2ᵀ + (u1 × u2)(v1 × v2)ᵀ = U diag(1, 1, det(U Vᵀ)) Vᵀ, which needs no third singular
    vector (a flat one-ring, σ3 = 0, is exact). Rows of rank below 2 (σ2 ≤ ``rank_tol`` σ1), unconverged or
    non-finite go to :func:`_closest_rotations_svd`. 1.35 M random matrices: 1.0 s against 3.0 s for the SVD on
    one core, largest difference 7e-13 (where σ2 ≈ σ3).
    """
    mats = np.asarray(mats, dtype=np.float64).reshape(-1, 3, 3)
    num = len(mats)
    if num == 0:
        return mats.copy()
    m = [mats[:, i // 3, i % 3] for i in range(9)]  # m[3 i + j] = M_ij
    sym = {(j, k): m[j] * m[k] + m[3 + j] * m[3 + k] + m[6 + j] * m[6 + k] for j in range(3) for k in range(j, 3)}
    vec = [[np.full(num, float(i == j)) for j in range(3)] for i in range(3)]  # vec[i][j] = V_ij

    def key(p: int, q: int) -> tuple:
        return (p, q) if p <= q else (q, p)

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(JACOBI_SWEEPS):
            for p, q in ((0, 1), (0, 2), (1, 2)):  # the rotation in the (p, q) plane that zeroes S_pq
                r = 3 - p - q
                spq, spp, sqq = sym[p, q], sym[p, p], sym[q, q]
                active = spq != 0
                theta = (sqq - spp) / (2.0 * np.where(active, spq, 1.0))
                t = np.where(active, np.copysign(1.0, theta) / (np.abs(theta) + np.sqrt(1.0 + theta * theta)), 0.0)
                t = np.where(np.isfinite(t), t, 0.0)  # |θ| overflowed: S_pq is negligible
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = t * c
                spr, sqr = sym[key(p, r)], sym[key(q, r)]
                sym[p, p], sym[q, q], sym[p, q] = spp - t * spq, sqq + t * spq, np.zeros(num)
                sym[key(p, r)], sym[key(q, r)] = c * spr - s * sqr, s * spr + c * sqr
                for i in range(3):
                    vp, vq = vec[i][p], vec[i][q]
                    vec[i][p], vec[i][q] = c * vp - s * vq, s * vp + c * vq
        eig = np.stack([sym[0, 0], sym[1, 1], sym[2, 2]], axis=1)
        order = np.argsort(-eig, axis=1)
        v_all = np.stack([np.stack(vec[i], axis=1) for i in range(3)], axis=1)  # (N, 3, 3), columns = vectors
        v_all = np.take_along_axis(v_all, order[:, None, :], axis=2)
        v1, v2 = v_all[:, :, 0], v_all[:, :, 1]
        a1 = np.einsum("nij,nj->ni", mats, v1)
        a2 = np.einsum("nij,nj->ni", mats, v2)
        n1 = np.linalg.norm(a1, axis=1)
        u1 = a1 / n1[:, None]
        a2 -= np.einsum("ni,ni->n", u1, a2)[:, None] * u1
        n2 = np.linalg.norm(a2, axis=1)
        u2 = a2 / n2[:, None]
        rot = (u1[:, :, None] * v1[:, None, :] + u2[:, :, None] * v2[:, None, :]
               + np.cross(u1, u2)[:, :, None] * np.cross(v1, v2)[:, None, :])
        off = np.abs(sym[0, 1]) + np.abs(sym[0, 2]) + np.abs(sym[1, 2])
        converged = off <= 1e-10 * np.abs(eig).sum(axis=1)
        bad = ~(converged & (n2 > rank_tol * n1) & np.isfinite(rot).all(axis=(1, 2)))
    if bad.any():
        rot[bad] = _closest_rotations_svd(mats[bad])
    return rot


ROTATION_CHUNK = 16_384
"""Matrices per task of :func:`closest_rotations`: the Jacobi passes stay in cache, and a batch of more than one chunk is
spread over threads (numpy's elementwise loops release the GIL)."""


def closest_rotations(mats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) the rotation nearest (Frobenius) to each matrix: U diag(1, 1, det(U Vᵀ)) Vᵀ of its SVD, computed
    without a per-matrix LAPACK call (:func:`_closest_rotations`, tested against :func:`_closest_rotations_svd`).
    Batches above ``ROTATION_CHUNK`` are done in chunks of that many, spread over
    :func:`~nonrigid.ops.knn.worker_threads` threads."""
    from .ops.knn import worker_threads

    mats = np.asarray(mats, dtype=np.float64)
    threads = worker_threads()
    if len(mats) <= ROTATION_CHUNK:
        return _closest_rotations(mats)
    pieces = [mats[start:start + ROTATION_CHUNK] for start in range(0, len(mats), ROTATION_CHUNK)]
    if threads == 1:
        return np.concatenate([_closest_rotations(piece) for piece in pieces])
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(threads, len(pieces))) as pool:
        return np.concatenate(list(pool.map(_closest_rotations, pieces)))


def one_ring_rotations(rest: np.ndarray, current: np.ndarray, edges: np.ndarray,
                       weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(V, 3, 3) per vertex, the rotation R_i minimising Σ_j w_ij ‖(p_i − p_j) − R_i (r_i − r_j)‖² over its edges
    (E, 2) with ``weights`` (E,) (None: 1): the closest rotation to Σ_j w_ij (p_i − p_j)(r_i − r_j)ᵀ (the local step
    of as-rigid-as-possible)."""
    rest = np.asarray(rest, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    import scipy.sparse as sp

    weights = None if weights is None else np.asarray(weights, dtype=np.float64)
    cov = np.zeros((len(rest), 9))
    block = 1 << 18
    for start in range(0, len(edges), block):  # blocks of edges: the (E, 9) outer products never exist at once
        part = edges[start:start + block]
        ends = np.ascontiguousarray(part.T)
        e_rest = np.take(rest, ends[0], axis=0) - np.take(rest, ends[1], axis=0)
        e_cur = np.take(current, ends[0], axis=0) - np.take(current, ends[1], axis=0)
        if weights is not None:
            e_cur *= weights[start:start + block, None]
        outer = (e_cur[:, :, None] * e_rest[:, None, :]).reshape(-1, 9)  # the same for both directions of an edge
        # added to both vertices of its edge: the transpose of the (e, V) matrix whose row holds the edge's vertices
        count = len(part)
        incidence = sp.csr_matrix((np.ones(2 * count), part.reshape(-1), np.arange(0, 2 * count + 1, 2)),
                                  shape=(count, len(rest))).T
        cov += incidence @ outer
    return closest_rotations(cov.reshape(-1, 3, 3))


def flipped_faces(src_vertices: np.ndarray, warped_vertices: np.ndarray, faces: np.ndarray,
                  remove_rotation: bool = False, normals: Optional[tuple] = None) -> np.ndarray:
    """(F,) bool: triangles whose warped normal points against their source normal (dot < 0); degenerate
    source or warped triangles count as not flipped. With ``remove_rotation`` the source is first turned by the
    rotation that best aligns it with the warped mesh as a whole (Kabsch), so that a change of pose is no flip;
    a part that turned by more than 90° still counts (see :func:`folded_faces`). ``normals``: the source's and the
    warped mesh's ``face_normals(..., unit=False)``, when the caller has them."""
    src = np.asarray(src_vertices, dtype=np.float64)
    warped = np.asarray(warped_vertices, dtype=np.float64)
    before, after = normals if normals is not None else (face_normals(src, faces, unit=False),
                                                         face_normals(warped, faces, unit=False))
    if remove_rotation:
        cov = (warped - warped.mean(0)).T @ (src - src.mean(0))
        before = before @ closest_rotations(cov[None])[0].T
    return np.einsum("ij,ij->i", before, after) < 0


def folded_faces(src_vertices: np.ndarray, warped_vertices: np.ndarray, faces: np.ndarray,
                 edges: Optional[np.ndarray] = None, normals: Optional[tuple] = None) -> np.ndarray:
    """(F,) bool: triangles folded over by the warp: the warped normal points against the source normal turned by
    the local rotation of the triangle's corners (:func:`one_ring_rotations`, summed over the three), so that a
    change of pose or an articulated part that turned by any angle is no fold, and an inverted triangle is.
    ``edges``: the faces' :func:`mesh_edges`, ``normals`` the two meshes' face normals (as for
    :func:`flipped_faces`), when the caller has them."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rotations = one_ring_rotations(src_vertices, warped_vertices, mesh_edges(faces) if edges is None else edges)
    before, after = normals if normals is not None else (face_normals(src_vertices, faces, unit=False),
                                                         face_normals(warped_vertices, faces, unit=False))
    out = np.empty(len(faces), dtype=bool)
    for start in range(0, len(faces), 1 << 18):  # (chunk, 3, 3) gathers instead of one (F, 3, 3, 3)
        part = slice(start, start + (1 << 18))
        turned = sum(np.einsum("fij,fj->fi", rotations[faces[part, k]], before[part]) for k in range(3))
        out[part] = np.einsum("ij,ij->i", turned, after[part]) < 0
    return out


def edge_distortion(src_vertices: np.ndarray, warped_vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) |l'/l − 1| for each edge of source length l > 0 and warped length l' (zero-length source edges are left
    out)."""
    src = np.asarray(src_vertices, dtype=np.float64)
    warped = np.asarray(warped_vertices, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    ends = np.ascontiguousarray(edges.T)
    before = np.linalg.norm(np.take(src, ends[0], axis=0) - np.take(src, ends[1], axis=0), axis=1)
    after = np.linalg.norm(np.take(warped, ends[0], axis=0) - np.take(warped, ends[1], axis=0), axis=1)
    keep = before > 0
    return np.abs(after[keep] / before[keep] - 1.0)


def _cluster_labels(vertices: np.ndarray, normals: np.ndarray, size: float) -> np.ndarray:
    """(V,) int64 labels 0..C-1: the cell of a grid of spacing ``size`` each vertex is in, split by the dominant
    axis and sign of its normal (the two sides of a part thinner than a cell stay apart)."""
    cell = np.floor((vertices - vertices.min(axis=0)) / size).astype(np.int64)
    dims = cell.max(axis=0) + 1
    axis = np.abs(normals).argmax(axis=1)
    side = axis * 2 + (normals[np.arange(len(normals)), axis] < 0)
    key = ((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]) * 6 + side
    return np.unique(key, return_inverse=True)[1].reshape(-1).astype(np.int64)


def cluster_mesh(vertices: np.ndarray, faces: np.ndarray, max_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """A coarse proxy of a mesh by vertex clustering (Rossignac & Borrel 1993): (labels (V,) int64, the proxy vertex
    of each vertex; proxy faces (F', 3) int64 over the labels).

    Vertices are grouped by a uniform grid cell and the side their normal faces (:func:`_cluster_labels`); the cell
    size starts from the mesh's area per wanted vertex and grows until at most ``max_vertices`` clusters remain. A
    face whose corners fall in three different clusters becomes a proxy face (its orientation kept; repeats once).
    The proxy vertices' positions are the caller's choice (e.g. the members' mean, ``np.bincount`` per axis). The
    cost is a few passes over the vertices and faces.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    max_vertices = max(4, int(max_vertices))
    if len(v) <= max_vertices:
        return np.arange(len(v), dtype=np.int64), f.copy()
    cross = face_normals(v, f, unit=False)
    normals = np.stack([np.bincount(f.reshape(-1), weights=np.repeat(cross[:, axis], 3), minlength=len(v))
                        for axis in range(3)], axis=1)  # area-weighted, unnormalised: only the dominant axis matters
    area = float(np.linalg.norm(cross, axis=1).sum() / 2.0)
    extent = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    # a surface crosses about 1.5 area / size² cells of a grid, and the normal split adds a few: start there
    size = np.sqrt(2.0 * area / max_vertices) if area > 0 else extent / np.cbrt(max_vertices)
    size = max(size, 1e-12 * max(extent, 1e-300))
    for _ in range(32):
        labels = _cluster_labels(v, normals, size)
        count = int(labels.max()) + 1
        if count <= max_vertices:
            break
        size *= max(1.02, 1.01 * float(np.sqrt(count / max_vertices)))
    corners = labels[f]
    good = (corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2]) & (corners[:, 0] != corners[:, 2])
    corners = corners[good]
    # one proxy face per set of three clusters, whichever order the first occurrence has
    ordered = np.sort(corners, axis=1)
    if count < 2 ** 20:  # one int64 key per face
        _, first = np.unique((ordered[:, 0] * count + ordered[:, 1]) * count + ordered[:, 2], return_index=True)
    else:
        _, first = np.unique(ordered, axis=0, return_index=True)
    return labels, corners[np.sort(first)]


def cluster_means(labels: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The mean of ``values`` ((N,) or (N, C)) over each cluster of ``labels`` ((N,) int, 0..K-1, every one used, as
    :func:`cluster_mesh` gives them): (K,) or (K, C) float64."""
    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(len(labels), -1)
    num = int(labels.max()) + 1 if len(labels) else 0
    counts = np.bincount(labels, minlength=num)
    sums = np.stack([np.bincount(labels, weights=flat[:, j], minlength=num) for j in range(flat.shape[1])], 1)
    return (sums / counts[:, None]).reshape((num,) + values.shape[1:])


PROXY_SAMPLE = 5_000
"""Vertices (a seeded subset) on which :func:`proxy_mesh` measures a proxy's deviation from its mesh."""


def proxy_mesh(vertices: np.ndarray, faces: np.ndarray, max_vertices: int, tolerance: float,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """The coarsest vertex-clustering proxy (:func:`cluster_mesh`, vertices at their clusters' means) that stays within
    ``tolerance`` of the mesh, of at most ``max_vertices`` vertices.

    The deviation is the mean distance from the mesh's vertices (a seeded subset of :data:`PROXY_SAMPLE`) to the
    proxy's surface, over the mesh's bounding-box diagonal. The first proxy asked for has a quarter of
    ``max_vertices``; while its deviation is above ``tolerance`` the next asks for as many more vertices as the
    deviation is too large, and a fifth or last try has ``max_vertices`` (on a smooth surface the deviation falls
    about as 1 / vertices, so one or two tries suffice). ``tolerance`` 0 asks for ``max_vertices`` at once.

    Returns (labels (V,), proxy faces (F', 3), ``{"deviation": the chosen proxy's, relative, "tries":
    [{"asked", "vertices", "deviation"}, ...]}``).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    max_vertices = max(4, int(max_vertices))
    extent = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    sample = v
    if len(v) > PROXY_SAMPLE:
        sample = v[np.sort(np.random.default_rng(seed).choice(len(v), PROXY_SAMPLE, replace=False))]
    asked = max_vertices if tolerance <= 0 else max(4, max_vertices // 4)
    tries = []
    for attempt in range(5):
        labels, proxy_faces = cluster_mesh(v, f, asked)
        distance = surface_distance(sample, cluster_means(labels, v), proxy_faces)
        deviation = float(distance.mean()) / extent if extent > 0 else 0.0
        tries.append({"asked": int(asked), "vertices": int(labels.max()) + 1, "deviation": deviation})
        if deviation <= tolerance or asked >= max_vertices:
            break
        grow = 1.2 * deviation / tolerance
        asked = max_vertices if attempt == 3 else min(max_vertices, int(np.ceil(asked * grow)))
    return labels, proxy_faces, {"deviation": deviation, "tries": tries}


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
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:  # the surface distance (GIL-free tree work) beside the edge and fold passes
        pending = pool.submit(surface_distance, measured, target_points, target_faces)
        normals_pending = [pool.submit(face_normals, v, faces, False) for v in (src_vertices, warped)]
        edges = mesh_edges(faces)
        distortion = edge_distortion(src_vertices, warped, edges)
        normals = tuple(p.result() for p in normals_pending)
        folded = int(folded_faces(src_vertices, warped, faces, edges, normals).sum())
        flipped = int(flipped_faces(src_vertices, warped, faces, remove_rotation=True, normals=normals).sum())
        dist = pending.result()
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
        "flipped_faces": flipped,
        "folded_faces": folded,
        "num_faces": int(len(faces)),
        "edge_distortion": {"p50": pct(distortion, 50), "p90": pct(distortion, 90), "p99": pct(distortion, 99)},
    }
