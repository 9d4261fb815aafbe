"""The refine stage: a warped source mesh moved onto the target surface, its landmarks kept.

After the non-rigid fit, the warped mesh is close to the target but does not sit on it (NDP's chamfer
fit leaves millimetres to centimetres). The refinement moves every warped vertex that sees the target
onto the target surface, keeping the mesh locally as rigid as the deformation allows, and leaves the
vertices that see nothing (the missing parts of a partial scan) where the fit put them.

Refiners are plugins (entry-point group ``nonrigid.refiners``; ``Refiner(options, *, device, seed)`` with
``refine(pair, warped) -> (vertices, diagnostics)``). Built-ins:

- ``none``: the warped vertices unchanged.
- ``arap`` (the default for mesh sources): as-rigid-as-possible non-rigid ICP. The energy over the vertex
  positions p (V, 3), with the source (scaled to the warped mesh's area; ``rest: source``) or the fitted
  deformation's mesh p0 (``rest: warped``) as the rest shape r, is::

      E(p, R) = α Σ_i Σ_{j∈N(i)} w_ij ‖(p_i − p_j) − R_i (r_i − r_j)‖²      (ARAP)
              + Σ_i m_i ‖p_i − q_i‖²                                        (data, m_i ∈ {0, 1}: gated)
              + λ Σ_{i unmatched} ‖p_i − s_i‖²                               (stay)
              + Σ_l Σ_k β_lk ‖p_k − (p_k + t_l − p_{v_l})‖²                  (landmarks)

  minimised by alternation (Sorkine & Alexa 2007): per-vertex rotations R_i by SVD, then one sparse
  linear solve for p, for a few ICP iterations per stiffness of a decreasing schedule (Amberg et al. 2007:
  stiff first, so that the mesh moves as a whole, then softer, so that it follows the surface).
  The data target q_i is the point-to-plane foot of the current position on the tangent plane of the
  closest target point c_i with normal n_i, ``q_i = p_i + n_i n_iᵀ (c_i − p_i)``, blended with c_i by
  ``point_to_point`` (so the data pull is along the normal: vertices slide along the surface as the
  regulariser wants). A correspondence counts only when it is nearer than ``max_distance``, its normals
  agree within ``max_angle`` and c_i is neither on the target's rim nor passed by the vertex
  (:func:`match_and_gate`). An unmatched vertex stays (s_i) where the fit put it while it never had a
  match, else where the last iteration left it. Each landmark (vertex v_l, target t_l) moves a Gaussian
  neighbourhood of σ = ℓ/2 by its remaining offset, with weight ``landmark_weight`` in all. The edge weights
  w_ij = (mean edge / edge)² (``edge_weights: relative``) make relative changes of every edge cost alike, so
  slivers do not turn over; triangles a solve turns over anyway lose the data terms of their corners and
  the solve is repeated (``fold_repairs``). The stiffness α of a step is set from a smoothing length ℓ
  (``schedule``, fractions of the warped mesh's bounding-box diagonal) so that it means the same at any mesh
  resolution: α = V ℓ² / Σ_e w_e |r_i − r_j|² (the data and the ARAP terms balance for a correction that
  varies over ℓ). Everything is solved in coordinates divided by the bounding-box diagonal, so no setting
  depends on units.

  The linear system (α L_w + M + λ + β) p = α b(R) + M q + λ s + β t has one V × V matrix (L_w the weighted
  graph Laplacian) for the three coordinates; it is solved by conjugate gradients warm-started from the
  current positions, preconditioned by Jacobi plus a coarse space of ~8-vertex aggregates grown on the mesh
  graph (:func:`graph_aggregates`, :func:`coarse_correction`), so a step costs tens to hundreds of sparse
  products of size V (``bench --only template`` times V = 10 242, 40 962 and 163 842; docs/REFINE.md).

Why not per-vertex affine transforms (Amberg's own regulariser): the 4V × 4V system with rank-one 4 × 4
data blocks takes 24 s to factor with SuperLU (scipy's ``spsolve``) at V = 40 962, and conjugate gradients
need 16 times the work per product and more iterations; the ARAP energy has one scalar V × V matrix.

A mesh of more than ``max_vertices`` vertices is refined through a vertex-clustering proxy whose offsets are blended
onto every vertex (:func:`refine_mesh`), so the cost beyond the proxy is linear passes over the mesh.

The refined vertices are the output (warped mesh, flow). The deformation the pipeline saves is a
:class:`RefinedDeformation`: the fitted deformation plus the refinement's offsets at the source vertices,
so ``warp`` of the source vertices reproduces the refined mesh, and other points (a denser scan of the
same object) get the offsets of their nearest source vertices blended by inverse distance.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import NamedTuple, Optional

import numpy as np
import torch

from .config import NoOptions, build_dataclass
from .errors import InputError
from .meshops import boundary_vertices, face_normals, mesh_edges, one_ring_rotations, vertex_areas, vertex_normals
from .ops.knn import worker_threads
from .types import Deformation, PointCloudPair

__all__ = [
    "NoRefiner",
    "ArapRefiner",
    "ArapConfig",
    "RefinedDeformation",
    "TargetSurface",
    "target_surface",
    "estimate_normals",
    "laplacian",
    "match_and_gate",
    "data_targets",
    "arap_rotations",
    "arap_rhs",
    "stiffness_for_length",
    "solve_step",
    "graph_aggregates",
    "coarse_correction",
    "pcg",
    "refine_arap",
    "refine_mesh",
]


# ------------------------------------------------------------------------------------------------ plugins



class NoRefiner:
    """Refiner ``none``: the warped vertices as the deformation put them."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        build_dataclass(NoOptions, options, "refine")

    def refine(self, pair: PointCloudPair, warped: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return warped, {"refiner": "none"}


@dataclass
class ArapConfig:
    """Settings of the ``arap`` refiner. Lengths are fractions of the warped mesh's bounding-box diagonal."""

    schedule: list[float] = field(default_factory=lambda: [0.1, 0.05, 0.025, 0.012, 0.006, 0.003])
    """Smoothing lengths ℓ of the stiffness steps, stiff to soft; each is at least ``min_length_edges``
    mean edge lengths."""
    min_length_edges: float = 1.0
    """Lower bound on every smoothing length, in mean edge lengths of the rest mesh."""
    iterations: int = 4
    """ICP iterations (match, rotations, solve) per stiffness step at most."""
    tolerance: float = 1e-4
    """A step ends early when no vertex moved more than this in an iteration."""
    point_to_point: float = 0.1
    """Share of the closest point itself in the data target; the rest is its tangent plane (point-to-plane)."""
    max_distance: float = 0.03
    """Correspondences farther than this are dropped (unseen parts are not dragged onto the nearest scan)."""
    max_angle: float = 60.0
    """Correspondences whose normals differ by more than this (degrees) are dropped."""
    boundary: bool = True
    """Drop correspondences on the target's boundary (border edges of a mesh, the rim of a cloud)."""
    boundary_ratio: float = 0.55
    """A cloud point is on the rim when the centroid of its neighbours lies farther than this times their mean
    distance from it, along its tangent plane (a half-disc neighbourhood gives 0.64, a full one near 0)."""
    neighbours: int = 16
    """Neighbours for a cloud target's normals, rim test and denoising."""
    denoise: bool = True
    """Project a cloud target's points onto the plane of their neighbours before matching."""
    prior_weight: float = 1.0
    """Weight λ holding an unmatched vertex where it is, relative to a matched vertex's data weight: where the fit put
    it while it never had a match (the parts a partial scan does not see move only as much as their seen neighbours
    drag them), else where the last iteration left it."""
    landmark_weight: float = 100.0
    """Weight β of one landmark, relative to a matched vertex's data weight: at the stiff steps a landmark moves its
    whole neighbourhood, at the soft ones it holds its vertex on its target."""
    rest: str = "source"
    """Rest shape of the ARAP term: "source" (the source mesh, scaled to the warped mesh's area: the refinement
    undoes the fit's local stretching and shearing where the data allow) or "warped" (the fitted deformation's
    mesh: only corrections of it are penalised)."""
    edge_weights: str = "relative"
    """ARAP edge weights: "relative" ((mean edge / edge)²: every edge's relative change costs alike, so slivers and
    small triangles do not turn over) or "uniform" (1: absolute changes)."""
    fold_repairs: int = 3
    """When a solve turns triangles over (against the fit's normals), the vertices around them lose their data term
    and the solve is repeated, at most this many times per iteration."""
    cg_tolerance: float = 1e-5
    """Relative residual at which conjugate gradients stop (each ICP iteration solves again from there)."""
    coarse_size: int = 8
    """Vertices per aggregate of the two-level preconditioner's coarse space; 0: Jacobi only."""
    cg_max_iterations: int = 2000
    """Conjugate-gradient iterations per solve at most."""
    target_points_per_vertex: int = 8
    """The target is matched through at most this many of its points per refined vertex (a seeded random subset,
    :func:`target_surface`), and never fewer than ``min_target_points``; 0: every point. A 1.35 M-vertex target took
    13 s of tree queries against 28 k proxy vertices; 8 points per vertex sample it at about a third of the vertices'
    spacing."""
    min_target_points: int = 50_000
    """The least number of target points :attr:`target_points_per_vertex` keeps."""
    max_vertices: int = 50_000
    """A source mesh of more vertices is refined through a proxy of at most this many (vertex clustering,
    :func:`nonrigid.meshops.proxy_mesh`), whose offsets are interpolated to every vertex (:func:`refine_mesh`): the
    cost then grows with the mesh only through linear passes. 0: always refine every vertex (about 1.2-2 s per
    10 000 vertices on one core). A proxy costs precision: AlienSoldier (24 856 vertices) through a 15 000-vertex
    proxy ended 3.8 mm from Ortiz's surface at the median against 1.35 mm refined whole (docs/refine_bench.json,
    docs/refine_bench_proxy15k.json), hence a bound that refines meshes of the usual template sizes whole."""
    proxy_tolerance: float = 2e-4
    """Above :attr:`max_vertices`, the proxy is the coarsest (from a quarter of ``max_vertices`` up) whose surface
    stays within this fraction of the mesh's bounding-box diagonal of its vertices on average
    (:func:`nonrigid.meshops.proxy_mesh`): 0.19 mm on the 0.95 m cactus, about the refinement's own accuracy there
    (0.162 mm mean surface distance on the full scan, docs/refine_bench.json), so a finer proxy buys nothing the
    refinement could keep. A scan denser than its detail (the 1.35 M-vertex subdivided cactus: a 10 k proxy, 6 s)
    then costs a quarter of the bound's proxy (38 k, 17 s). 0: always ``max_vertices``."""

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise InputError("--set refine", f"{name}: {why}")

        if not self.schedule or any(not (isinstance(s, float) and s > 0) for s in self.schedule):
            bad("schedule", f"expected a list of positive lengths, got {self.schedule!r}")
        if self.edge_weights not in ("relative", "uniform"):
            bad("edge_weights", f"expected relative or uniform, got {self.edge_weights!r}")
        if self.rest not in ("warped", "source"):
            bad("rest", f"expected warped or source, got {self.rest!r}")
        if not 0.0 <= self.point_to_point <= 1.0:
            bad("point_to_point", f"must be in [0, 1], got {self.point_to_point}")
        if not 0.0 < self.max_angle <= 180.0:
            bad("max_angle", f"must be in (0, 180], got {self.max_angle}")
        for name in ("max_distance", "tolerance", "cg_tolerance"):
            if not getattr(self, name) > 0:
                bad(name, f"must be > 0, got {getattr(self, name)}")
        for name in ("prior_weight", "landmark_weight", "min_length_edges", "coarse_size", "max_vertices",
                     "target_points_per_vertex", "min_target_points", "proxy_tolerance"):
            if not getattr(self, name) >= 0:
                bad(name, f"must be >= 0, got {getattr(self, name)}")
        for name in ("iterations", "neighbours", "cg_max_iterations"):
            if getattr(self, name) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.fold_repairs < 0:
            bad("fold_repairs", f"must be >= 0, got {self.fold_repairs}")


class ArapRefiner:
    """Refiner ``arap``: as-rigid-as-possible non-rigid ICP onto the target surface (module docstring)."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(ArapConfig, dict(options), "refine")

    def refine(self, pair: PointCloudPair, warped: torch.Tensor) -> tuple[torch.Tensor, dict]:
        if pair.src_mesh is None or len(pair.src_mesh.faces) == 0:
            return warped, {"refiner": "arap", "skipped": "the source has no faces"}
        faces = np.asarray(pair.src_mesh.faces, dtype=np.int64)
        tgt_faces = None
        if pair.tgt_mesh is not None and len(pair.tgt_mesh.faces):
            tgt_faces = np.asarray(pair.tgt_mesh.faces, dtype=np.int64)
        lm_idx = lm_pts = None
        if pair.landmarks is not None and len(pair.landmarks):
            lm_idx = pair.landmarks.src_idx.cpu().numpy()
            lm_pts = pair.landmarks.tgt_points.detach().cpu().double().numpy()
        warped_np = warped.detach().cpu().double().numpy()
        rest = None if self.cfg.rest == "warped" else pair.src.detach().cpu().double().numpy()
        refined, diagnostics = refine_mesh(rest, warped_np, faces, pair.tgt.detach().cpu().double().numpy(),
                                           tgt_faces, lm_idx, lm_pts, self.cfg)
        diagnostics = {"refiner": "arap", **diagnostics, "config": asdict(self.cfg)}
        return torch.as_tensor(refined, dtype=warped.dtype, device=warped.device), diagnostics


# ------------------------------------------------------------------------------------------------ the target


class TargetSurface(NamedTuple):
    """The target as the refinement matches against it.

    points: (M, 3) float64; normals: (M, 3) unit; boundary: (M,) bool (on the border / rim); spacing: (M,) the
    mean distance to the nearest other points; tree: a ``scipy.spatial.cKDTree`` on ``points``; kind: "mesh" or
    "cloud".
    """

    points: np.ndarray
    normals: np.ndarray
    boundary: np.ndarray
    spacing: np.ndarray
    tree: object
    kind: str


def _spacing(points: np.ndarray, tree, k: int = 8) -> np.ndarray:
    """(M,) the mean distance of each point to its ``k`` - 1 nearest other points."""
    k = max(2, min(int(k), len(points)))
    dist, _ = tree.query(points, k=k, workers=worker_threads())
    return np.asarray(dist, dtype=np.float64)[:, 1:].mean(axis=1)


def estimate_normals(points: np.ndarray, k: int = 16, boundary_ratio: float = 0.55,
                     tree=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA normals of a cloud, its rim points and its points projected onto their local planes.

    Args:
        points: (M, 3) float.
        k: neighbours per point (the point itself included).
        boundary_ratio: see :attr:`ArapConfig.boundary_ratio`; a point is on the rim when its neighbours' centroid
            is that far off and at least two of its seven nearest are too.

    Returns:
        normals (M, 3) unit, unoriented; boundary (M,) bool; projected (M, 3) the points moved along their
        normal onto the plane through their neighbours' centroid.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    tree = tree or cKDTree(pts)
    k = max(3, min(int(k), len(pts)))
    _, idx = tree.query(pts, k=k, workers=worker_threads())
    nbrs = pts[idx]  # (M, k, 3)
    centroid = nbrs.mean(axis=1)
    centred = nbrs - centroid[:, None, :]
    cov = np.einsum("mki,mkj->mij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    shift = centroid - pts
    tangential = shift - normals * np.einsum("ij,ij->i", shift, normals)[:, None]
    spread = np.linalg.norm(nbrs[:, 1:] - pts[:, None, :], axis=2).mean(axis=1)
    boundary = np.linalg.norm(tangential, axis=1) > boundary_ratio * np.maximum(spread, 1e-300)
    # a rim is a band: a flagged point with fewer than two flagged among its 7 nearest is sampling noise
    boundary &= boundary[idx[:, 1:8]].sum(axis=1) >= 2
    projected = pts + normals * np.einsum("ij,ij->i", shift, normals)[:, None]
    return normals, boundary, projected


def target_surface(points: np.ndarray, faces: Optional[np.ndarray] = None, k: int = 16,
                   boundary_ratio: float = 0.55, denoise: bool = True,
                   max_points: Optional[int] = None, seed: int = 0) -> TargetSurface:
    """The target to match: a mesh's vertices and triangle centroids with their normals and border, or a cloud's
    (denoised) points with PCA normals and rim (:func:`estimate_normals`).

    ``max_points``: at most this many target points (None: all). A mesh with more than half as many vertices drops
    its centroids and keeps at most ``max_points`` of its vertices (a seeded random subset), their normals and border
    flags exact from the triangles around them; a cloud keeps a seeded random subset before its normals are
    estimated. The subset follows the input's density."""
    from .ops.knn import kdtree

    pts = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)

    def subset(count: int) -> Optional[np.ndarray]:
        if max_points is None or count <= max_points:
            return None
        return np.sort(rng.choice(count, int(max_points), replace=False))

    if faces is not None and len(faces):
        faces = np.asarray(faces, dtype=np.int64)
        used = np.zeros(len(pts), dtype=bool)
        used[faces.reshape(-1)] = True
        vertices = np.flatnonzero(used)
        if max_points is not None and 2 * len(vertices) > max_points:  # no centroids; at most max_points vertices
            pick = subset(len(vertices))
            vertices = vertices if pick is None else vertices[pick]
            chosen = np.zeros(len(pts), dtype=bool)
            chosen[vertices] = True
            # every triangle around a chosen vertex: its normal and its border edges are exact from these alone
            local = faces[chosen[faces].any(axis=1)]
            normals = vertex_normals(pts, local)[vertices]
            on_border = boundary_vertices(local, len(pts))[vertices]
            keep = np.linalg.norm(normals, axis=1) > 0
            points, normals, on_border = pts[vertices][keep], normals[keep], on_border[keep]
        else:
            cross = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
            norm = np.linalg.norm(cross, axis=1, keepdims=True)
            good = norm[:, 0] > 0
            border = boundary_vertices(faces, len(pts))
            points = np.concatenate([pts[used], pts[faces[good]].mean(axis=1)])
            normals = np.concatenate([vertex_normals(pts, faces)[used], cross[good] / norm[good]])
            on_border = np.concatenate([border[used], border[faces[good]].any(axis=1)])
            keep = np.flatnonzero(np.linalg.norm(normals, axis=1) > 0)
            pick = subset(len(keep))
            keep = keep if pick is None else keep[pick]
            points, normals, on_border = points[keep], normals[keep], on_border[keep]
        tree = kdtree(points)
        return TargetSurface(points, normals, on_border, _spacing(points, tree), tree, "mesh")
    pick = subset(len(pts))
    if pick is not None:
        pts = pts[pick]
    normals, boundary, projected = estimate_normals(pts, k, boundary_ratio, kdtree(pts))
    if denoise:
        pts = projected
    tree = kdtree(pts)
    return TargetSurface(pts, normals, boundary, _spacing(pts, tree), tree, "cloud")


def _orient_target(target: TargetSurface, warped: np.ndarray, warped_normals: np.ndarray) -> TargetSurface:
    """Target normals made to agree with the nearest warped vertex: point by point for a cloud (PCA normals
    have no sign), and as a whole for a mesh (an inside-out mesh)."""
    from .ops.knn import kdtree

    _, nearest = kdtree(warped).query(target.points, k=1, workers=worker_threads())
    agree = np.einsum("ij,ij->i", target.normals, warped_normals[nearest]) >= 0
    if target.kind == "cloud":
        normals = np.where(agree[:, None], target.normals, -target.normals)
    else:
        normals = target.normals if agree.mean() >= 0.5 else -target.normals
    return target._replace(normals=normals)


# ------------------------------------------------------------------------------------------------ the pieces


def laplacian(edges: np.ndarray, num_vertices: int, weights: Optional[np.ndarray] = None):
    """The graph Laplacian L = D − A of the edges (E, 2) with edge ``weights`` (E,) (None: 1): (V, V) scipy CSR,
    L_ii the weighted degree."""
    import scipy.sparse as sp

    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    ones = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    adjacency = sp.coo_matrix((np.r_[ones, ones], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                              shape=(num_vertices, num_vertices)).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    return (sp.diags(degree) - adjacency).tocsr()


def match_and_gate(points: np.ndarray, normals: np.ndarray, target: TargetSurface, max_distance: float,
                   max_angle: float, use_boundary: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The closest target point of each vertex and whether the correspondence counts: it must be nearer than
    ``max_distance``, its normals must agree within ``max_angle``, and (``use_boundary``) the target point must be
    neither on the target's rim nor passed by the vertex (the offset runs more than two spacings along the surface).

    Args:
        points: (V, 3) current vertex positions; normals: (V, 3) their unit normals.
        max_distance: correspondences farther than this are dropped; max_angle: degrees between the normals.

    Returns:
        closest (V, 3), their normals (V, 3), valid (V,) bool, and ``{"distance", "angle", "boundary"}``: how
        many were dropped for each reason (a correspondence counts under the first reason that drops it).
    """
    dist, idx = target.tree.query(points, k=1, workers=worker_threads())
    closest = target.points[idx]
    t_normals = target.normals[idx]
    far = dist > max_distance
    cos = np.einsum("ij,ij->i", normals, t_normals)
    turned = ~far & (cos < np.cos(np.deg2rad(max_angle)))
    rim = np.zeros(len(points), dtype=bool)
    if use_boundary:
        # on the rim, or beyond the edge of the target: the offset to the closest point runs along the surface
        # (farther than twice the point spacing), which a point above the surface never does
        offset = points - closest
        along = offset - t_normals * np.einsum("ij,ij->i", offset, t_normals)[:, None]
        beyond = np.linalg.norm(along, axis=1) > 2.0 * target.spacing[idx]
        rim = ~far & ~turned & (target.boundary[idx] | beyond)
    valid = ~(far | turned | rim)
    return closest, t_normals, valid, {"distance": int(far.sum()), "angle": int(turned.sum()),
                                       "boundary": int(rim.sum())}


def data_targets(points: np.ndarray, closest: np.ndarray, target_normals: np.ndarray,
                 point_to_point: float) -> np.ndarray:
    """(V, 3) data targets: the foot of each point on the tangent plane of its closest target point, blended with
    that point by ``point_to_point`` (0: point-to-plane, 1: point-to-point)."""
    offset = np.einsum("ij,ij->i", closest - points, target_normals)
    plane = points + target_normals * offset[:, None]
    return (1.0 - point_to_point) * plane + point_to_point * closest


def arap_rotations(rest: np.ndarray, current: np.ndarray, edges: np.ndarray,
                   weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(V, 3, 3) the rotation R_i that best maps each rest one-ring onto the current one:
    R_i = argmin Σ_j w_ij ‖(p_i − p_j) − R (r_i − r_j)‖² (:func:`nonrigid.meshops.one_ring_rotations`)."""
    return one_ring_rotations(rest, current, edges, weights)


def arap_rhs(rest: np.ndarray, rotations: np.ndarray, edges: np.ndarray,
             weights: Optional[np.ndarray] = None) -> np.ndarray:
    """(V, 3) b_i = ½ Σ_j w_ij (R_i + R_j)(r_i − r_j): the ARAP term's right-hand side for L p = b."""
    e_rest = rest[edges[:, 0]] - rest[edges[:, 1]]  # r_i − r_j for i = edges[:, 0]
    mean_rot = 0.5 * (rotations[edges[:, 0]] + rotations[edges[:, 1]])
    term = np.einsum("eij,ej->ei", mean_rot, e_rest)
    if weights is not None:
        term = term * np.asarray(weights, dtype=np.float64)[:, None]
    out = np.zeros_like(rest)
    for axis in range(3):
        out[:, axis] = (np.bincount(edges[:, 0], weights=term[:, axis], minlength=len(rest))
                        - np.bincount(edges[:, 1], weights=term[:, axis], minlength=len(rest)))
    return out


def stiffness_for_length(length: float, rest: np.ndarray, edges: np.ndarray,
                         weights: Optional[np.ndarray] = None) -> float:
    """α = V ℓ² / Σ_e w_e |r_i − r_j|²: the ARAP weight at which a correction varying over ``length`` costs as much
    in the ARAP term as a residual of its size costs in the data term (weights averaging 1 per vertex)."""
    sq_len = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1) ** 2
    sq = float((sq_len if weights is None else sq_len * weights).sum())
    return len(rest) * length ** 2 / max(sq, 1e-300)


def graph_aggregates(lap, size: int, seed: int = 0) -> np.ndarray:
    """(V,) int64 labels 0..K-1 of aggregates of about ``size`` vertices: the mesh graph's Voronoi regions (hop
    distance) around V / size vertices drawn at random, so that they follow the mesh's density and never join
    two connected components (a component without a drawn vertex is one aggregate)."""
    import scipy.sparse as sp
    from scipy.sparse import csgraph

    num = lap.shape[0]
    seeds = np.random.default_rng(seed).permutation(num)[: max(1, num // max(1, int(size)))]
    adjacency = (lap - sp.diags(lap.diagonal())).tocsr()
    adjacency.data[:] = 1.0
    _, _, sources = csgraph.dijkstra(adjacency, directed=False, indices=seeds, unweighted=True, min_only=True,
                                     return_predecessors=True)
    labels = np.asarray(sources, dtype=np.int64)
    missing = labels < 0
    if missing.any():
        _, component = csgraph.connected_components(adjacency, directed=False)
        labels[missing] = num + component[missing]
    return np.unique(labels, return_inverse=True)[1].reshape(-1)


def coarse_correction(matrix, labels: np.ndarray):
    """The coarse-space term of a two-level preconditioner: ``r -> P (Pᵀ A P)⁻¹ Pᵀ r`` with P (V, K) the
    piecewise-constant prolongation of the aggregates ``labels`` (the smooth modes conjugate gradients are slow
    on, solved exactly by a sparse LU of the K × K coarse matrix)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    num = int(labels.max()) + 1
    prolong = sp.csr_matrix((np.ones(len(labels)), (np.arange(len(labels)), labels)), shape=(len(labels), num))
    coarse = (prolong.T @ matrix @ prolong).tocsc()
    lu = spla.splu(coarse)
    restrict = prolong.T.tocsr()
    return lambda r: prolong @ lu.solve(restrict @ r)


def pcg(matrix, rhs: np.ndarray, x0: np.ndarray, diagonal: np.ndarray, tol: float = 1e-7,
        max_iter: int = 2000, coarse=None) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients for an SPD ``matrix`` (V, V) and several right-hand sides ``rhs``
    (V, C) at once, from ``x0`` (V, C); stops when every column's residual is below ``tol`` times its
    right-hand side's norm. The preconditioner is Jacobi (``diagonal`` (V,)) plus, when given, the additive
    coarse term ``coarse(r)`` (:func:`coarse_correction`). Returns (x, iterations)."""

    def dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # column-wise dot products, (C,)
        return np.einsum("ij,ij->j", a, b)

    x = np.array(x0, dtype=np.float64, copy=True)
    inv_diag = (1.0 / diagonal)[:, None]
    r = rhs - matrix @ x
    limit = (tol ** 2) * np.maximum(dots(rhs, rhs), 1e-300)
    if (dots(r, r) <= limit).all():
        return x, 0
    z = inv_diag * r if coarse is None else inv_diag * r + coarse(r)
    p = z.copy()
    rz = dots(r, z)
    for iteration in range(1, int(max_iter) + 1):
        ap = matrix @ p
        step = rz / np.maximum(dots(p, ap), 1e-300)
        x += step * p
        r -= step * ap
        if (dots(r, r) <= limit).all():
            return x, iteration
        np.multiply(inv_diag, r, out=z)
        if coarse is not None:
            z += coarse(r)
        rz_new = dots(r, z)
        p *= rz_new / np.maximum(rz, 1e-300)
        p += z
        rz = rz_new
    return x, int(max_iter)


def solve_step(lap, alpha: float, rest: np.ndarray, rotations: np.ndarray, edges: np.ndarray,
               data_weights: np.ndarray, targets: np.ndarray, prior_weights: np.ndarray, prior: np.ndarray,
               landmark_idx: Optional[np.ndarray], landmark_points: Optional[np.ndarray], landmark_weight,
               x0: np.ndarray, tol: float, max_iter: int,
               labels: Optional[np.ndarray] = None, edge_weights: Optional[np.ndarray] = None) -> tuple[np.ndarray, int]:
    """One global step: the positions p (V, 3) minimising the energy of the module docstring for fixed rotations.

    ``data_weights``, ``prior_weights``: (V,); ``targets``, ``prior``: (V, 3); landmarks: (K,) vertex indices
    (repeats allowed), (K, 3) positions, weights ``landmark_weight`` (a number or (K,)); ``labels`` (V,) aggregates for the two-level
    preconditioner (None: Jacobi only); ``edge_weights`` (E,) those of ``lap`` (None: 1). Returns (p,
    conjugate-gradient iterations).
    """
    import scipy.sparse as sp

    diag_extra = data_weights + prior_weights
    rhs = alpha * arap_rhs(rest, rotations, edges, edge_weights) + data_weights[:, None] * targets + prior_weights[:, None] * prior
    if landmark_idx is not None and len(landmark_idx):
        lm = np.zeros(len(rest))
        weight = np.broadcast_to(np.asarray(landmark_weight, dtype=np.float64), (len(landmark_idx),))
        np.add.at(lm, landmark_idx, weight)
        diag_extra = diag_extra + lm
        np.add.at(rhs, landmark_idx, weight[:, None] * landmark_points)
    matrix = (alpha * lap + sp.diags(diag_extra)).tocsr()
    diagonal = alpha * lap.diagonal() + diag_extra
    coarse = coarse_correction(matrix, labels) if labels is not None else None
    return pcg(matrix, rhs, x0, diagonal, tol, max_iter, coarse)


# ------------------------------------------------------------------------------------------------ the loop


def _landmark_patches(rest: np.ndarray, landmark_idx: np.ndarray, radius: float) -> tuple:
    """(members, owner, distance): the vertices within ``radius`` of each landmark vertex on the rest mesh, flat."""
    from scipy.spatial import cKDTree

    near = cKDTree(rest).query_ball_point(rest[landmark_idx], r=radius)
    members = np.concatenate([np.asarray(n, dtype=np.int64) for n in near])
    owner = np.concatenate([np.full(len(n), k, dtype=np.int64) for k, n in enumerate(near)])
    distance = np.linalg.norm(rest[members] - rest[landmark_idx[owner]], axis=1)
    return members, owner, distance


def _patch_weights(patches: tuple, length: float, weight: float) -> tuple:
    """(members, owner, weights) of one stiffness step: a Gaussian of σ = ℓ / 2 around each landmark, cut at 2ℓ and
    normalised so that each landmark weighs ``weight`` in all (at the soft steps that is its own vertex)."""
    members, owner, distance = patches
    gauss = np.where(distance <= 2.0 * length, np.exp(-0.5 * (distance / (0.5 * length)) ** 2), 0.0)
    total = np.bincount(owner, weights=gauss)
    keep = gauss > 1e-6
    return members[keep], owner[keep], (weight * gauss / total[owner])[keep]


def _edge_weights(rest: np.ndarray, edges: np.ndarray, kind: str) -> Optional[np.ndarray]:
    """(E,) ARAP edge weights: None for "uniform"; for "relative" (mean length / length)², capped at 100, so that the
    term penalises relative changes of edge vectors and small triangles are as stiff as large ones."""
    if kind == "uniform" or not len(edges):
        return None
    length = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
    mean = float(length.mean())
    return np.minimum((mean / np.maximum(length, 1e-300)) ** 2, 100.0)


def _new_folds(points: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray, frozen: np.ndarray) -> np.ndarray:
    """(V,) bool: the vertices, not yet ``frozen``, of the triangles that turned over (normal against
    ``reference_normals``, the fit's) and of the triangles around them."""
    turned = np.einsum("ij,ij->i", face_normals(points, faces, unit=False), reference_normals) < 0
    if not turned.any():
        return np.zeros(len(points), dtype=bool)
    near = np.zeros(len(points), dtype=bool)
    near[faces[turned].reshape(-1)] = True
    around = near[faces].any(axis=1)  # the one-ring of the folded triangles' corners
    out = np.zeros(len(points), dtype=bool)
    out[faces[around].reshape(-1)] = True
    return out & ~frozen


def refine_arap(rest: Optional[np.ndarray], warped: np.ndarray, faces: np.ndarray, target_points: np.ndarray,
                target_faces: Optional[np.ndarray] = None, landmark_idx: Optional[np.ndarray] = None,
                landmark_points: Optional[np.ndarray] = None,
                cfg: Optional[ArapConfig] = None) -> tuple[np.ndarray, dict]:
    """ARAP non-rigid ICP of ``warped`` onto the target (the module docstring's energy and schedule).

    Args:
        rest: (V, 3) the rest shape of the ARAP term (the source; scaled to the warped mesh's area), or None for
            the warped mesh itself.
        warped: (V, 3) the fitted deformation's vertices: the start, and where unmatched vertices stay.
        faces: (F, 3) the source's triangles.
        target_points: (M, 3) the target's vertices or points; target_faces: (T, 3) when it is a mesh.
        landmark_idx: (K,) vertex indices; landmark_points: (K, 3) where they should land.

    Returns:
        (refined vertices (V, 3) float64, diagnostics: per-step iterations, stiffness, matched share and
        drops, conjugate-gradient iterations, seconds).
    """
    cfg = cfg or ArapConfig()
    t0 = time.perf_counter()
    warped = np.asarray(warped, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    centre = warped.mean(axis=0)
    extent = float(np.linalg.norm(warped.max(axis=0) - warped.min(axis=0)))
    if not extent > 0:
        return warped.copy(), {"skipped": "the warped mesh has no extent"}
    norm = lambda x: (np.asarray(x, dtype=np.float64) - centre) / extent  # noqa: E731
    p0 = norm(warped)
    r = p0 if rest is None else norm(rest)
    rest_scale = 1.0
    if rest is not None:  # as large as the warped mesh: the fit may have scaled the source as a whole
        rest_area = float(vertex_areas(r, faces).sum())
        rest_scale = float(np.sqrt(vertex_areas(p0, faces).sum() / rest_area)) if rest_area > 0 else 1.0
        r = r * rest_scale
    tgt = target_surface(norm(target_points), target_faces, cfg.neighbours, cfg.boundary_ratio, cfg.denoise,
                         max(cfg.target_points_per_vertex * len(p0), cfg.min_target_points)
                         if cfg.target_points_per_vertex > 0 else None)
    tgt = _orient_target(tgt, p0, vertex_normals(p0, faces))
    edges = mesh_edges(faces)
    edge_weights = _edge_weights(r, edges, cfg.edge_weights)
    lap = laplacian(edges, len(p0), edge_weights)
    mean_edge = float(np.linalg.norm(r[edges[:, 0]] - r[edges[:, 1]], axis=1).mean()) if len(edges) else 0.0
    lm_idx = None if landmark_idx is None or not len(landmark_idx) else np.asarray(landmark_idx, dtype=np.int64)
    lm_pts = None if lm_idx is None else norm(landmark_points)
    patches = None if lm_idx is None else _landmark_patches(r, lm_idx, 2.0 * max(cfg.schedule))
    labels = graph_aggregates(lap, cfg.coarse_size) if cfg.coarse_size > 0 else None  # the preconditioner's

    p = p0.copy()
    reference_normals = face_normals(p0, faces, unit=False)  # a triangle turned over from these is a fold
    frozen = np.zeros(len(p0), dtype=bool)  # vertices of folds: no data term from then on, only the prior
    ever_matched = np.zeros(len(p0), dtype=bool)
    steps = []
    for length in cfg.schedule:
        ell = max(float(length), cfg.min_length_edges * mean_edge)
        alpha = stiffness_for_length(ell, r, edges, edge_weights)
        patch = None if patches is None else _patch_weights(patches, ell, cfg.landmark_weight)
        record = {"length": ell, "alpha": alpha, "iterations": 0, "cg_iterations": 0}
        for _ in range(cfg.iterations):
            normals = vertex_normals(p, faces)
            closest, t_normals, valid, dropped = match_and_gate(p, normals, tgt, cfg.max_distance, cfg.max_angle,
                                                                cfg.boundary)
            targets = data_targets(p, closest, t_normals, cfg.point_to_point)
            rotations = arap_rotations(r, p, edges, edge_weights)
            lm_vertices = lm_targets = lm_weights = None
            if patch is not None:  # each landmark's neighbourhood is moved by its landmark's remaining offset
                members, owner, lm_weights = patch
                lm_vertices = members
                lm_targets = p[members] + (lm_pts[owner] - p[lm_idx[owner]])
            cg_its = 0
            for _repair in range(cfg.fold_repairs + 1):
                use = valid & ~frozen
                # an unmatched vertex stays where it is: where the fit put it if it never had a match (the parts
                # a partial scan does not see), else where the refinement has brought it
                stay = np.where(ever_matched[:, None], p, p0)
                new_p, its = solve_step(lap, alpha, r, rotations, edges, use.astype(np.float64), targets,
                                        np.where(use, 0.0, cfg.prior_weight), stay, lm_vertices, lm_targets,
                                        lm_weights, p,
                                        cfg.cg_tolerance, cfg.cg_max_iterations, labels, edge_weights)
                cg_its += its
                folds = _new_folds(new_p, faces, reference_normals, frozen)
                if not folds.any():
                    break
                frozen |= folds
            ever_matched |= valid & ~frozen
            moved = float(np.linalg.norm(new_p - p, axis=1).max())
            p = new_p
            record["iterations"] += 1
            record["cg_iterations"] += cg_its
            record.update(matched=float((valid & ~frozen).mean()), dropped=dropped, moved=moved * extent,
                          frozen=int(frozen.sum()))
            if moved < cfg.tolerance:
                break
        steps.append(record)
    normals = vertex_normals(p, faces)
    dist, _ = tgt.tree.query(p, k=1, workers=worker_threads())
    _, _, valid, dropped = match_and_gate(p, normals, tgt, cfg.max_distance, cfg.max_angle, cfg.boundary)
    refined = p * extent + centre
    diagnostics = {
        "num_vertices": int(len(p)),
        "num_landmarks": 0 if lm_idx is None else int(len(lm_idx)),
        "target": tgt.kind,
        "extent": extent,
        "rest_scale": rest_scale,
        "steps": steps,
        "matched": float((valid & ~frozen).mean()),
        "dropped": dropped,
        "frozen": int(frozen.sum()),
        "folds_left": int((np.einsum("ij,ij->i", face_normals(p, faces, unit=False), reference_normals) < 0).sum()),
        "mean_closest_distance_matched": float(dist[valid].mean() * extent) if valid.any() else None,
        "mean_displacement": float(np.linalg.norm(refined - warped, axis=1).mean()),
        "max_displacement": float(np.linalg.norm(refined - warped, axis=1).max()),
        "seconds": time.perf_counter() - t0,
    }
    return refined, diagnostics


PROXY_BLEND_NEIGHBOURS = 8
"""Proxy vertices whose offsets :func:`refine_mesh` blends onto each vertex (modified Shepard weights,
:func:`nonrigid.flow.shepard_interpolate`). On the 1.35 M-vertex subdivided cactus through its 10 449-vertex proxy
the refined mesh had 39 folded triangles (NDP's own warp: 41) against 6 243 with the 4-nearest inverse-distance
blend used before, whose field jumps where the 4 nearest change; median surface distance 0.211 against 0.228 mm."""


def refine_mesh(rest: Optional[np.ndarray], warped: np.ndarray, faces: np.ndarray, target_points: np.ndarray,
                target_faces: Optional[np.ndarray] = None, landmark_idx: Optional[np.ndarray] = None,
                landmark_points: Optional[np.ndarray] = None,
                cfg: Optional[ArapConfig] = None) -> tuple[np.ndarray, dict]:
    """:func:`refine_arap` of every vertex, or, above ``cfg.max_vertices``, of a proxy mesh.

    The proxy (:func:`nonrigid.meshops.proxy_mesh` of the rest mesh, within ``cfg.proxy_tolerance``) has at its
    vertices the mean rest and warped positions of their clusters; a landmark moves its cluster so that its own vertex
    would land. The refined proxy's offsets (refined − warped) reach every vertex by modified Shepard weights over its
    :data:`PROXY_BLEND_NEIGHBOURS` nearest proxy vertices in the rest shape (the source; the warped mesh with
    ``rest: warped``), a field without the jumps of a k-nearest inverse-distance blend.
    Same arguments and returns as :func:`refine_arap`; the diagnostics then have ``proxy`` {vertices, faces,
    of_vertices, deviation, tries, seconds} and the displacement figures of every vertex.
    """
    from .flow import shepard_interpolate
    from .meshops import cluster_means, proxy_mesh

    cfg = cfg or ArapConfig()
    warped = np.asarray(warped, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if cfg.max_vertices <= 0 or len(warped) <= cfg.max_vertices:
        return refine_arap(rest, warped, faces, target_points, target_faces, landmark_idx, landmark_points, cfg)
    t0 = time.perf_counter()
    where = warped if rest is None else np.asarray(rest, dtype=np.float64)  # the space offsets are blended in
    labels, proxy_faces, chosen = proxy_mesh(where, faces, cfg.max_vertices, cfg.proxy_tolerance)
    count = int(labels.max()) + 1
    proxy_warped = cluster_means(labels, warped)
    proxy_rest = None if rest is None else cluster_means(labels, where)
    lm_idx = lm_pts = None
    if landmark_idx is not None and len(landmark_idx):
        lm_src = np.asarray(landmark_idx, dtype=np.int64)
        lm_idx = labels[lm_src]
        lm_pts = np.asarray(landmark_points, dtype=np.float64) - (warped[lm_src] - proxy_warped[lm_idx])
    build_seconds = time.perf_counter() - t0
    refined_proxy, diagnostics = refine_arap(proxy_rest, proxy_warped, proxy_faces, target_points, target_faces,
                                             lm_idx, lm_pts, cfg)
    t0 = time.perf_counter()
    anchors = proxy_warped if rest is None else proxy_rest
    offsets = shepard_interpolate(where, anchors, refined_proxy - proxy_warped, k=PROXY_BLEND_NEIGHBOURS)
    refined = warped + offsets
    displacement = np.linalg.norm(offsets, axis=1)
    diagnostics.update(
        proxy={"vertices": count, "faces": int(len(proxy_faces)), "of_vertices": int(len(warped)),
               "deviation": chosen["deviation"], "tries": chosen["tries"],
               "seconds": build_seconds + time.perf_counter() - t0},
        mean_displacement=float(displacement.mean()), max_displacement=float(displacement.max()),
        seconds=diagnostics["seconds"] + build_seconds + time.perf_counter() - t0)
    return refined, diagnostics


# ------------------------------------------------------------------------------------------------ deformation


class RefinedDeformation(Deformation):
    """A fitted deformation plus the refinement's offsets at the source vertices.

    ``warp(x) = inner.warp(x) + Σ_k w_k(x) offset_k`` over the ``k`` source vertices nearest to x (inverse-distance
    weights; a point on a source vertex takes that vertex's offset exactly, so the source mesh warps to the refined
    mesh). anchors: (V, 3) the source vertices, offsets: (V, 3) refined − inner.warp(anchors).
    """

    def __init__(self, inner: Optional[Deformation] = None, anchors: Optional[torch.Tensor] = None,
                 offsets: Optional[torch.Tensor] = None, k: int = 4, inner_class: str = "",
                 inner_kwargs: Optional[dict] = None, num_anchors: int = 0) -> None:
        super().__init__()
        if inner is None:  # rebuilt by load_deformation from init_kwargs, then the state dict fills it
            from .normalize import _build_inner

            inner = _build_inner(inner_class, inner_kwargs or {})
        self.inner = inner
        self.k = int(k)
        if anchors is None:
            anchors = torch.zeros(int(num_anchors), 3)
            offsets = torch.zeros(int(num_anchors), 3)
        self.register_buffer("anchors", anchors.detach().clone().float())
        self.register_buffer("offsets", offsets.detach().clone().float())
        self.diagnostics = dict(getattr(inner, "diagnostics", {}))

    def init_kwargs(self) -> dict:
        cls = type(self.inner)
        return {"k": self.k, "inner_class": f"{cls.__module__}:{cls.__qualname__}",
                "inner_kwargs": self.inner.init_kwargs(), "num_anchors": int(self.anchors.shape[0])}

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        from .flow import idw_interpolate

        base = self.inner.warp(points)
        anchors = self.anchors.to(points)
        offsets = idw_interpolate(points, anchors, self.offsets.to(points), k=self.k, radius=None, min_dist=1e-12)
        return base + offsets.to(base)
