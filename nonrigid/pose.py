"""The rigid-initialisation stage: a global pose before the non-rigid fit, from geometry alone.

The learned matcher and NDP expect the two clouds roughly in the same pose (the matcher is trained
within ±20°). A user's scan may arrive in any orientation and shifted by its own size, so before
matching, several rigid hypotheses ``target ≈ R · source + t`` are built without labels:

1. the identity;
2. FPFH features (Open3D) on voxel-downsampled clouds, mutual nearest neighbours in feature space,
   and RANSAC over those matches (``nonrigid.ops.ransac_rigid``, seeded, so the same seed gives the same
   pose);
3. the principal axes: centroid and PCA frame of each cloud, the four proper sign choices;

each refined by point-to-point ICP with a trimmed (closest 80 %) set, and scored by the fraction of
downsampled source points within ``2 · voxel`` of the target after the motion. The best one is used
only when it is clearly a different pose: if it lies within ``near_angle_deg`` and ``near_shift`` of
the identity, or does not beat the identity's score by ``margin``, the pair is left exactly as it came
(so a pair already in pose gives bit-identical results with the stage on). The pipeline then moves
the *target* into the source's frame (nonrigid/normalize.py), so the matcher and the back-end work in
the source's frame, and maps every output back.

``rigid_init.method``: ``auto`` (the default for two geometry files), ``none`` (the default for 4DMatch
.npz pairs, whose protocol starts from the given poses; ``auto`` may be asked for), ``fpfh`` (always use
the best hypothesis other than the identity).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .errors import InputError

__all__ = ["RigidInitConfig", "rigid_init", "voxel_size_for"]


@dataclass
class RigidInitConfig:
    method: str = "default"
    """auto | none | fpfh | default (= auto for two geometry files, none for a 4DMatch .npz pair)."""
    voxel_fraction: float = 0.025
    """Voxel of the downsampled clouds as a fraction of the source's largest side."""
    max_points: int = 5000
    """Cap on each downsampled cloud (the voxel grows until it holds)."""
    ransac_iters: int = 20000
    """Upper bound on RANSAC hypotheses over the FPFH matches."""
    icp_iters: int = 40
    """Point-to-point ICP iterations per hypothesis."""
    margin: float = 0.1
    """A hypothesis replaces the identity only when its score beats the identity's by this fraction."""
    near_angle_deg: float = 20.0
    """A best hypothesis within this rotation angle of the identity ..."""
    near_shift: float = 0.2
    """... and this translation (fraction of the largest side) keeps the pair as it is."""


def voxel_size_for(points: torch.Tensor, fraction: float) -> float:
    side = float((points.max(0).values - points.min(0).values).max())
    return max(side * fraction, 1e-9)


def _downsample(points: np.ndarray, voxel: float, cap: int):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    down = cloud.voxel_down_sample(voxel)
    while len(down.points) > cap:
        voxel *= 1.25
        down = cloud.voxel_down_sample(voxel)
    return down, voxel


def _fpfh(cloud, voxel: float) -> np.ndarray:
    import open3d as o3d

    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))
    return np.asarray(feat.data).T.copy()  # (N, 33)


def _mutual_feature_matches(fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """(K, 2) index pairs that are each other's nearest neighbour in feature space."""
    from scipy.spatial import cKDTree

    ab = cKDTree(fb).query(fa, k=1)[1]
    ba = cKDTree(fa).query(fb, k=1)[1]
    keep = ba[ab] == np.arange(len(fa))
    return np.stack([np.nonzero(keep)[0], ab[keep]], 1)


def _score(src: np.ndarray, tree, rot: np.ndarray, trans: np.ndarray, radius: float) -> tuple[float, float]:
    """(fraction of src within ``radius`` of the target after the motion, mean trimmed distance)."""
    dist = tree.query(src @ rot.T + trans, k=1)[0]
    near = dist < radius
    return float(near.mean()), float(np.sort(dist)[: max(1, int(0.8 * len(dist)))].mean())


def _icp(src: np.ndarray, tgt: np.ndarray, tree, rot: np.ndarray, trans: np.ndarray, iters: int,
         max_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point ICP from (rot, trans): the closest 80 % of pairs within ``max_dist``."""
    for _ in range(iters):
        moved = src @ rot.T + trans
        dist, idx = tree.query(moved, k=1)
        keep = dist <= min(max_dist, np.quantile(dist, 0.8))
        if keep.sum() < 3:
            break
        a, b = src[keep], tgt[idx[keep]]
        ca, cb = a.mean(0), b.mean(0)
        u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        new_rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        new_trans = cb - ca @ new_rot.T
        done = np.abs(new_rot - rot).max() < 1e-6 and np.abs(new_trans - trans).max() < 1e-6 * max_dist
        rot, trans = new_rot, new_trans
        if done:
            break
    return rot, trans


def _pca_hypotheses(src: np.ndarray, tgt: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Align centroids and principal axes (largest to largest), the four proper sign choices."""
    def frame(x):
        c = x.mean(0)
        w, v = np.linalg.eigh(np.cov((x - c).T))
        return c, v[:, np.argsort(w)[::-1]]

    cs, vs = frame(src)
    ct, vt = frame(tgt)
    out = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        flip = np.diag([sx, sy, 1.0])
        rot = vt @ flip @ vs.T
        if np.linalg.det(rot) < 0:
            rot = vt @ np.diag([sx, sy, -1.0]) @ vs.T
        out.append((rot, ct - cs @ rot.T))
    return out


def _angle_deg(rot: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(rot) - 1.0) / 2.0))))


def rigid_init(src: torch.Tensor, tgt: torch.Tensor, cfg: RigidInitConfig, seed: int = 0,
               method: Optional[str] = None) -> tuple[Optional[tuple[torch.Tensor, torch.Tensor]], dict]:
    """``((R (3, 3), t (3,)) or None, diagnostics)``: None keeps the pair as it is (see the module docstring).

    ``method`` overrides ``cfg.method`` (the pipeline resolves ``default`` by input kind).
    """
    from scipy.spatial import cKDTree

    from .ops.ransac import ransac_rigid

    method = cfg.method if method is None else method
    if method not in ("auto", "none", "fpfh"):
        raise InputError("--set rigid_init.method", f"expected auto, none, fpfh or default, got {method!r}")
    diag: dict = {"method": method, "chosen": "identity", "applied": False}
    if method == "none":
        return None, diag
    t0 = time.perf_counter()
    src_np, tgt_np = src.detach().cpu().double().numpy(), tgt.detach().cpu().double().numpy()
    voxel = voxel_size_for(src.detach().cpu(), cfg.voxel_fraction)
    src_down, voxel = _downsample(src_np, voxel, cfg.max_points)
    tgt_down, _ = _downsample(tgt_np, voxel, cfg.max_points)
    a, b = np.asarray(src_down.points), np.asarray(tgt_down.points)
    tree = cKDTree(b)
    radius = 2.0 * voxel
    hypotheses: list[tuple[str, np.ndarray, np.ndarray]] = [("identity", np.eye(3), np.zeros(3))]
    matches = _mutual_feature_matches(_fpfh(src_down, voxel), _fpfh(tgt_down, voxel))
    if len(matches) >= 3:
        fit = ransac_rigid(torch.as_tensor(a[matches[:, 0]]), torch.as_tensor(b[matches[:, 1]]),
                           inlier_thresh=1.5 * voxel, max_iters=cfg.ransac_iters, seed=seed)
        hypotheses.append(("fpfh_ransac", fit.rot.numpy(), fit.trans.numpy()))
    hypotheses += [(f"pca_{i}", r, t) for i, (r, t) in enumerate(_pca_hypotheses(a, b))]
    identity_score = _score(a, tree, np.eye(3), np.zeros(3), radius)
    rows, best = [], None
    for name, rot, trans in hypotheses:
        rot, trans = _icp(a, b, tree, rot, trans, cfg.icp_iters, max_dist=4.0 * radius)
        frac, dist = _score(a, tree, rot, trans, radius)
        row = {"name": name, "score": frac, "trimmed_distance": dist, "angle_deg": _angle_deg(rot),
               "shift": float(np.linalg.norm(trans + a.mean(0) @ rot.T - a.mean(0)))}
        rows.append(row)
        if best is None or (frac, -dist) > (best[0]["score"], -best[0]["trimmed_distance"]):
            best = (row, rot, trans)
    side = float((a.max(0) - a.min(0)).max())
    row, rot, trans = best
    near = row["angle_deg"] <= cfg.near_angle_deg and row["shift"] <= cfg.near_shift * side
    clear = row["score"] >= identity_score[0] + cfg.margin
    diag.update({"voxel": voxel, "num_points": [len(a), len(b)], "feature_matches": int(len(matches)),
                 "identity_score": identity_score[0], "hypotheses": rows, "best": row["name"]})
    if method == "fpfh" or (not near and clear):
        diag.update({"chosen": row["name"], "applied": True, "rot": rot.tolist(), "trans": trans.tolist(),
                     "angle_deg": row["angle_deg"]})
        result = (torch.as_tensor(rot, dtype=src.dtype), torch.as_tensor(trans, dtype=src.dtype))
    else:
        diag["kept_because"] = "near the identity" if near else f"does not beat the identity by {cfg.margin}"
        result = None
    diag["seconds"] = time.perf_counter() - t0
    return result, diag
