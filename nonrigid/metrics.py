"""Evaluation metrics of the Diff-PCR / NDP / Lepard protocols.

Units follow the Diff-PCR paper's tables: EPE in metres, every other metric in percent (0–100).
Every function returns plain Python floats (or dicts of them), ready for JSON.

- Scene flow (4DMatch-F, NDP protocol): :func:`flow_metrics`, :func:`registration_metrics`.
- Matcher quality (4DMatch, Lepard protocol): :func:`inlier_ratio`, :func:`coarse_gt_target`,
  :func:`nfmr`.
- Rigid benchmarks (3DMatch, Predator protocol): :func:`inlier_ratio_rigid`,
  :func:`feature_match_recall`, :func:`rmse_criterion`, :func:`registration_recall`.
- Reports: :func:`chamfer_l1`, :func:`mean_over_pairs` (the one mean over pairs: ``eval``'s summary.json
  and :func:`aggregate` both use it).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Optional

import numpy as np
import torch

from .flow import idw_interpolate
from .ops.knn import knn
from .ops.se3 import matrix_to_quaternion

__all__ = [
    "flow_metrics",
    "registration_metrics",
    "inlier_ratio",
    "coarse_gt_target",
    "nfmr",
    "inlier_ratio_rigid",
    "feature_match_recall",
    "rmse_criterion",
    "registration_recall",
    "chamfer_l1",
    "mean_over_pairs",
    "aggregate",
]

FlowMetrics = dict  # {"EPE": metres, "AccS": %, "AccR": %, "Outlier": %}


def _as_tensor(x: Any) -> torch.Tensor:
    """Tensors pass through; numpy arrays and lists become tensors (integers as float64)."""
    t = torch.as_tensor(x)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def _check_points(x: torch.Tensor, name: str, fn: str) -> None:
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"{fn} expects {name} (N, 3), got {tuple(x.shape)}")


# --------------------------------------------------------------------------------------- scene flow
def flow_metrics(
    pred_flow: torch.Tensor,
    gt_flow: torch.Tensor,
    mask: Optional[torch.Tensor] = None,
    strict: float = 0.025,
    relaxed: float = 0.05,
    outlier: float = 0.3,
) -> Optional[FlowMetrics]:
    """End-point error and accuracies of a predicted scene flow (NDP's evaluation).

    Per point e = ‖f − f_gt‖ and rel = e / (‖f_gt‖ + 1e-20), then means over the (masked) points:
    EPE = mean e (metres); AccS = % with (e < strict) **or** (rel < strict); AccR = % with
    (e < relaxed) or (rel < relaxed); Outlier = % with rel > outlier (relative only).

    Args:
        pred_flow: (N, 3) float predicted displacement of each source point.
        gt_flow: (N, 3) float ground-truth displacement (R(s + s2t_flow) + t − s for 4DMatch).
        mask: (N,) bool subset to score, or None for all points.
        strict, relaxed, outlier: thresholds (metres for e, unitless for rel).

    Returns:
        {"EPE", "AccS", "AccR", "Outlier"} as floats, or None when no point is selected.
    """
    pred = _as_tensor(pred_flow)
    gt = _as_tensor(gt_flow)
    if pred.ndim != 2 or pred.shape[-1] != 3 or pred.shape != gt.shape:
        raise ValueError(
            f"flow_metrics expects pred_flow and gt_flow of one shape (N, 3), got {tuple(pred.shape)} "
            f"and {tuple(gt.shape)}"
        )
    pred, gt = pred.to(torch.float64), gt.to(device=pred.device, dtype=torch.float64)
    if mask is not None:
        mask = torch.as_tensor(mask, device=pred.device)
        if mask.shape != pred.shape[:1] or mask.dtype != torch.bool:
            raise ValueError(
                f"flow_metrics expects mask (N,) = ({pred.shape[0]},) bool, got {tuple(mask.shape)} {mask.dtype}"
            )
        pred, gt = pred[mask], gt[mask]
    if pred.shape[0] == 0:
        return None
    err = (pred - gt).norm(dim=-1)  # (N,)
    rel = err / (gt.norm(dim=-1) + 1e-20)
    return {
        "EPE": float(err.mean()),
        "AccS": 100.0 * float(((err < strict) | (rel < strict)).double().mean()),
        "AccR": 100.0 * float(((err < relaxed) | (rel < relaxed)).double().mean()),
        "Outlier": 100.0 * float((rel > outlier).double().mean()),
    }


def registration_metrics(
    pred_flow: torch.Tensor,
    gt_flow: torch.Tensor,
    vis_mask: Optional[torch.Tensor] = None,
    **thresholds: float,
) -> dict:
    """:func:`flow_metrics` on the full set and on the visible / occluded subsets.

    Args:
        pred_flow, gt_flow: (N, 3) float.
        vis_mask: (N,) bool, True for source points listed in the pair's ``correspondences``
            (4DMatch); None when unknown.
        **thresholds: ``strict``, ``relaxed``, ``outlier`` passed to :func:`flow_metrics`.

    Returns:
        {"full": metrics or None, "vis": metrics or None, "occ": metrics or None}; a subset is None
        when it is empty or ``vis_mask`` is None (to be skipped, not averaged as NaN).
    """
    out = {"full": flow_metrics(pred_flow, gt_flow, None, **thresholds), "vis": None, "occ": None}
    if vis_mask is not None:
        vis_mask = torch.as_tensor(vis_mask)
        out["vis"] = flow_metrics(pred_flow, gt_flow, vis_mask, **thresholds)
        out["occ"] = flow_metrics(pred_flow, gt_flow, ~vis_mask, **thresholds)
    return out


# -------------------------------------------------------------------------------- matcher (4DMatch)
def inlier_ratio(
    src_pts: torch.Tensor,
    tgt_pts: torch.Tensor,
    gt_tgt_of_src: torch.Tensor,
    thresh: float = 0.04,
) -> float:
    """IR (%) of putative matches ``src_pts[i] <-> tgt_pts[i]``.

    A match is an inlier when ‖gt_tgt_of_src[i] − tgt_pts[i]‖ < thresh, where gt_tgt_of_src is
    where the source point truly lands, R(p + f(p)) + t (see :func:`coarse_gt_target`).

    Args:
        src_pts, tgt_pts, gt_tgt_of_src: (K, 3) float (``src_pts`` is only checked for shape).
        thresh: metres.

    Returns:
        Percentage; 0.0 when K < 3 (the reference's rule).
    """
    src = _as_tensor(src_pts)
    tgt = _as_tensor(tgt_pts)
    gt = _as_tensor(gt_tgt_of_src)
    for name, x in (("src_pts", src), ("tgt_pts", tgt), ("gt_tgt_of_src", gt)):
        _check_points(x, name, "inlier_ratio")
    if not src.shape == tgt.shape == gt.shape:
        raise ValueError(
            f"inlier_ratio expects three (K, 3) arrays, got {tuple(src.shape)}, {tuple(tgt.shape)}, {tuple(gt.shape)}"
        )
    if src.shape[0] < 3:
        return 0.0
    err = (gt.to(torch.float64) - tgt.to(device=gt.device, dtype=torch.float64)).norm(dim=-1)
    return 100.0 * float((err < thresh).double().mean())


def coarse_gt_target(
    points: torch.Tensor,
    src: torch.Tensor,
    s2t_flow: torch.Tensor,
    rot: torch.Tensor,
    trans: torch.Tensor,
) -> torch.Tensor:
    """Where arbitrary source-frame points land in the target: R(p + f(p)) + t.

    f(p) is the dense ``s2t_flow`` interpolated by IDW over the 3 nearest dense source points
    (1/d weights, no radius), as Lepard's coarse ground-truth flow.

    Args:
        points: (K, 3) float points in the source frame (coarse nodes, matched points).
        src: (N, 3) float dense source points; s2t_flow: (N, 3) their non-rigid flow.
        rot: (3, 3); trans: (3,) or (3, 1): the rigid part, 4DMatch convention.

    Returns:
        (K, 3) in the target frame.
    """
    points, src, s2t_flow = _as_tensor(points), _as_tensor(src), _as_tensor(s2t_flow)
    rot, trans = _as_tensor(rot), _as_tensor(trans)
    for name, x in (("points", points), ("src", src), ("s2t_flow", s2t_flow)):
        _check_points(x, name, "coarse_gt_target")
    if s2t_flow.shape != src.shape:
        raise ValueError(f"coarse_gt_target expects s2t_flow like src {tuple(src.shape)}, got {tuple(s2t_flow.shape)}")
    if rot.shape != (3, 3) or trans.numel() != 3:
        raise ValueError(
            f"coarse_gt_target expects rot (3, 3) and trans (3,), got {tuple(rot.shape)} and {tuple(trans.shape)}"
        )
    flow = idw_interpolate(points, src.to(points), s2t_flow.to(points), k=3, radius=None)
    rot = rot.to(points)
    return (points + flow) @ rot.T + trans.reshape(3).to(points)


def nfmr(
    anchor_src: torch.Tensor,
    anchor_tgt: torch.Tensor,
    query: torch.Tensor,
    query_gt_target: torch.Tensor,
    thresh: float = 0.04,
    k: int = 3,
    radius: float = 0.1,
) -> float:
    """Non-rigid feature-matching recall (%): how well the matches, as anchors of an IDW motion
    field, move the query points onto their true targets.

    The anchors' motions m = anchor_tgt − anchor_src are blended at each query u with
    :func:`~nonrigid.flow.idw_interpolate` (k nearest anchors, ``radius`` rule); success when
    ‖u + Γ(u) − query_gt_target‖ < thresh.

    Args:
        anchor_src, anchor_tgt: (K, 3) float matched source / target points.
        query: (P, 3) float source points to test (4DMatch: ``s_pc[metric_index]``).
        query_gt_target: (P, 3) float their true positions in the target, R(u + s2t_flow[u]) + t.
        thresh: metres; k, radius: the IDW settings of the reference.

    Returns:
        Percentage over the queries; 0.0 when K = 0 or P = 0.
    """
    anchor_src, anchor_tgt = _as_tensor(anchor_src), _as_tensor(anchor_tgt)
    query, query_gt_target = _as_tensor(query), _as_tensor(query_gt_target)
    named = {"anchor_src": anchor_src, "anchor_tgt": anchor_tgt, "query": query, "query_gt_target": query_gt_target}
    for name, x in named.items():
        _check_points(x, name, "nfmr")
    if anchor_src.shape != anchor_tgt.shape or query.shape != query_gt_target.shape:
        raise ValueError(
            "nfmr expects anchor_src/anchor_tgt (K, 3) and query/query_gt_target (P, 3) pairs, got "
            + ", ".join(str(tuple(x.shape)) for x in named.values())
        )
    if anchor_src.shape[0] == 0 or query.shape[0] == 0:
        return 0.0
    anchor_src, anchor_tgt = anchor_src.to(query), anchor_tgt.to(query)
    motion = anchor_tgt - anchor_src  # (K, 3)
    blended = idw_interpolate(query, anchor_src, motion, k=k, radius=radius)  # (P, 3)
    err = (query + blended - query_gt_target.to(query)).to(torch.float64).norm(dim=-1)
    return 100.0 * float((err < thresh).double().mean())


# ---------------------------------------------------------------------------------- rigid (3DMatch)
def inlier_ratio_rigid(
    src_pts: torch.Tensor,
    tgt_pts: torch.Tensor,
    T_tgt_src: torch.Tensor,
    thresh: float = 0.1,
) -> float:
    """IR (%) of matches ``src_pts[i] <-> tgt_pts[i]`` under a rigid ground truth:
    inlier when ‖T_tgt_src · src_i − tgt_i‖ < thresh (3DMatch: 0.1 m). 0.0 when K = 0.

    src_pts, tgt_pts: (K, 3) float; T_tgt_src: (4, 4).
    """
    src = _as_tensor(src_pts).to(torch.float64)
    tgt = _as_tensor(tgt_pts).to(device=src.device, dtype=torch.float64)
    pose = _as_tensor(T_tgt_src).to(device=src.device, dtype=torch.float64)
    _check_points(src, "src_pts", "inlier_ratio_rigid")
    if src.shape != tgt.shape or pose.shape != (4, 4):
        raise ValueError(
            f"inlier_ratio_rigid expects (K, 3), (K, 3), (4, 4), got {tuple(src.shape)}, {tuple(tgt.shape)}, "
            f"{tuple(pose.shape)}"
        )
    if src.shape[0] == 0:
        return 0.0
    moved = src @ pose[:3, :3].T + pose[:3, 3]
    return 100.0 * float(((moved - tgt).norm(dim=-1) < thresh).double().mean())


def feature_match_recall(inlier_ratios: Sequence[float], thresh: float = 5.0) -> float:
    """FMR (%): share of pairs whose inlier ratio (in %) exceeds ``thresh`` (%). 0.0 for no pairs."""
    ratios = np.asarray(list(inlier_ratios), dtype=np.float64)
    if ratios.size == 0:
        return 0.0
    return 100.0 * float(np.mean(ratios > thresh))


def rmse_criterion(T_pred: torch.Tensor, T_gt: torch.Tensor, info: torch.Tensor) -> float:
    """3DMatch's approximate RMSE (metres) of a predicted pose against the ground truth.

    ΔT = T_gt⁻¹ · T_pred; e = [t_Δ, q_xyz] with q = (w, x, y, z) the unit quaternion of R_Δ, w ≥ 0;
    rmse = sqrt(eᵀ Σ e / Σ₀₀), Σ the pair's 6×6 information matrix (``gt.info``). The inverse is a
    general 4×4 inverse as in the reference, since stored poses are orthonormal only to ~1e-3.

    T_pred, T_gt: (4, 4) T_tgt_src; info: (6, 6). Computed in float64.
    """
    pred = _as_tensor(T_pred).to(torch.float64)
    gt = _as_tensor(T_gt).to(device=pred.device, dtype=torch.float64)
    sigma = _as_tensor(info).to(device=pred.device, dtype=torch.float64)
    if pred.shape != (4, 4) or gt.shape != (4, 4) or sigma.shape != (6, 6):
        raise ValueError(
            f"rmse_criterion expects (4, 4), (4, 4), (6, 6), got {tuple(pred.shape)}, {tuple(gt.shape)}, "
            f"{tuple(sigma.shape)}"
        )
    delta = torch.linalg.inv(gt) @ pred
    quat = matrix_to_quaternion(delta[:3, :3])
    err = torch.cat([delta[:3, 3], quat[1:]])  # (6,)
    value = float(err @ sigma @ err / sigma[0, 0])
    return math.sqrt(max(value, 0.0))


def registration_recall(rmses: Sequence[float], thresh: float = 0.2) -> float:
    """RR (%): share of pairs with rmse ≤ thresh (metres; 3DMatch: 0.2). 0.0 for no pairs."""
    values = np.asarray(list(rmses), dtype=np.float64)
    if values.size == 0:
        return 0.0
    return 100.0 * float(np.mean(values <= thresh))


# ------------------------------------------------------------------------------------------ reports
def chamfer_l1(a: torch.Tensor, b: torch.Tensor) -> float:
    """Symmetric L1 chamfer distance (metres): mean_a min_b ‖a − b‖ + mean_b min_a ‖b − a‖.

    The sum of the two directional means, as NDP's chamfer loss. a: (N, 3), b: (M, 3), N, M ≥ 1.
    """
    a, b = _as_tensor(a), _as_tensor(b)
    _check_points(a, "a", "chamfer_l1")
    _check_points(b, "b", "chamfer_l1")
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError(f"chamfer_l1 needs non-empty clouds, got {tuple(a.shape)} and {tuple(b.shape)}")
    b = b.to(a)
    a_to_b = knn(a, b, k=1).sq_dists[:, 0].to(torch.float64).sqrt().mean()
    b_to_a = knn(b, a, k=1).sq_dists[:, 0].to(torch.float64).sqrt().mean()
    return float(a_to_b + b_to_a)


def _is_number(v: Any) -> bool:
    if isinstance(v, (bool, int, float, np.number, np.bool_)):
        return True
    return isinstance(v, (torch.Tensor, np.ndarray)) and v.ndim == 0


def _is_missing(v: Any) -> bool:
    return v is None or (_is_number(v) and math.isnan(float(v)))


def mean_over_pairs(values: Iterable[Any]) -> tuple[Optional[float], int]:
    """The mean over pairs of one per-pair value, and how many pairs it skipped.

    The single rule every mean over pairs follows (``eval``'s summary.json and :func:`aggregate`):
    None and NaN mean "no value for this pair" (an empty subset, a metric that does not apply) and
    are skipped and counted, never averaged in; the others are averaged. Booleans count as 0 / 1.

    values: one entry per pair: Python, numpy or 0-d torch numbers, or None.

    Returns:
        (mean as a float, or None when no pair has a value; number of pairs skipped).

    Raises:
        TypeError: an entry is neither a number nor None.
    """
    present: list[float] = []
    skipped = 0
    for value in values:
        if _is_missing(value):
            skipped += 1
        elif _is_number(value):
            present.append(float(value))
        else:
            raise TypeError(f"mean_over_pairs expects numbers or None per pair, got {type(value).__name__}")
    return (float(np.mean(present)) if present else None), skipped


def aggregate(rows: Sequence[Mapping]) -> dict:
    """Mean over pairs of every numeric key, recursing into nested dicts (subsets).

    A key whose value is None, NaN or absent in some rows is averaged over the other rows, and
    ``"<key>_skipped"`` records how many rows were left out (e.g. ``"occ_skipped"`` for pairs with
    an empty occluded subset). A key that is missing everywhere comes out as None. Keys whose values
    are not numbers or dicts (names, lists) are dropped. Booleans average to a fraction. The mean is
    :func:`mean_over_pairs`, the same one ``eval``'s summary.json uses.

    rows: per-pair dicts such as ``{"full": {...}, "vis": {...}, "occ": None, "IR": 81.2}``.
    """
    keys: list = []
    for row in rows:
        for key in row:
            if key not in keys:
                keys.append(key)
    out: dict = {}
    for key in keys:
        values = [row.get(key) for row in rows]
        present = [v for v in values if not _is_missing(v)]
        skipped = len(values) - len(present)
        if not present:
            out[key] = None
        elif all(isinstance(v, Mapping) for v in present):
            out[key] = aggregate(present)
        elif all(_is_number(v) for v in present):
            out[key], skipped = mean_over_pairs(values)
        else:
            continue
        if skipped:
            out[f"{key}_skipped"] = skipped
    return out
