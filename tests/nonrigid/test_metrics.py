"""Metrics: hand-computed cases for each one, and the 3DMatch protocol on real fragment pairs."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from nonrigid.metrics import (
    aggregate,
    chamfer_l1,
    coarse_gt_target,
    feature_match_recall,
    flow_metrics,
    inlier_ratio,
    inlier_ratio_rigid,
    mean_over_pairs,
    nfmr,
    registration_metrics,
    registration_recall,
    rmse_criterion,
)
from nonrigid.ops import axis_angle_to_matrix, make_transform, ransac_rigid
from tests.helpers import open3d_or_skip

F64 = torch.float64


def approx(x, rel=1e-9, abs=1e-12):
    return pytest.approx(x, rel=rel, abs=abs)


# Four points, worked out by hand (e = ‖f − f_gt‖, rel = e / ‖f_gt‖):
#   1: gt (1, 0, 0),    pred (1.02, 0, 0)    e = 0.02  rel = 0.02  -> S yes, R yes, outlier no
#   2: gt (0.01, 0, 0), pred (0.04, 0, 0)    e = 0.03  rel = 3     -> S no,  R yes (e), outlier yes
#   3: gt (4, 0, 0),    pred (4, 0.08, 0)    e = 0.08  rel = 0.02  -> S yes (rel only), R yes (rel), no
#   4: gt (0, 0.5, 0),  pred (0, 0.7, 0)     e = 0.2   rel = 0.4   -> S no,  R no,  outlier yes
GT_FLOW = torch.tensor([[1.0, 0, 0], [0.01, 0, 0], [4.0, 0, 0], [0, 0.5, 0]], dtype=F64)
PRED_FLOW = torch.tensor([[1.02, 0, 0], [0.04, 0, 0], [4.0, 0.08, 0], [0, 0.7, 0]], dtype=F64)


def test_flow_metrics_hand_case_with_or_semantics():
    m = flow_metrics(PRED_FLOW, GT_FLOW)
    assert m["EPE"] == approx((0.02 + 0.03 + 0.08 + 0.2) / 4)  # 0.0825 m
    assert m["AccS"] == approx(50.0)  # points 1, 3; AND semantics would give 25 (point 1 only)
    assert m["AccR"] == approx(75.0)  # points 1, 2, 3; AND would give 25
    assert m["Outlier"] == approx(50.0)  # points 2, 4: relative only (point 2 has e = 3 cm)


def test_flow_metrics_thresholds_dtype_and_numpy():
    m = flow_metrics(PRED_FLOW.float(), GT_FLOW.float(), strict=0.01, relaxed=0.1, outlier=0.5)
    # strict 0.01: nobody (point 1/3 rel = 0.02); relaxed 0.1: 1, 2, 3; rel > 0.5: point 2 only.
    assert m["AccS"] == approx(0.0) and m["AccR"] == approx(75.0) and m["Outlier"] == approx(25.0)
    assert flow_metrics(PRED_FLOW.numpy(), GT_FLOW.numpy()) == flow_metrics(PRED_FLOW, GT_FLOW)


def test_flow_metrics_zero_prediction_and_zero_gt():
    gt = torch.tensor([[0.01, 0, 0], [0.3, 0.4, 0], [0, 0, 0]], dtype=F64)
    m = flow_metrics(torch.zeros_like(gt), gt)
    # e = ‖f_gt‖: rel = 1 for the moving points (outliers), rel = 0 for the static one.
    assert m["EPE"] == approx((0.01 + 0.5 + 0) / 3)
    assert m["AccS"] == approx(200 / 3) and m["Outlier"] == approx(200 / 3)


def test_flow_metrics_mask_and_empty():
    m = flow_metrics(PRED_FLOW, GT_FLOW, torch.tensor([False, True, False, True]))
    assert m == {"EPE": approx(0.115), "AccS": approx(0.0), "AccR": approx(50.0), "Outlier": approx(100.0)}
    assert flow_metrics(PRED_FLOW, GT_FLOW, torch.zeros(4, dtype=torch.bool)) is None
    assert flow_metrics(torch.zeros(0, 3), torch.zeros(0, 3)) is None
    with pytest.raises(ValueError, match=r"\(4, 3\) and \(3, 3\)"):
        flow_metrics(PRED_FLOW, GT_FLOW[:3])
    with pytest.raises(ValueError, match="mask"):
        flow_metrics(PRED_FLOW, GT_FLOW, torch.ones(4))


def test_registration_metrics_subsets():
    out = registration_metrics(PRED_FLOW, GT_FLOW, torch.tensor([True, True, False, False]))
    assert out["full"] == flow_metrics(PRED_FLOW, GT_FLOW)
    assert out["vis"] == {"EPE": approx(0.025), "AccS": approx(50.0), "AccR": approx(100.0), "Outlier": approx(50.0)}
    assert out["occ"] == {"EPE": approx(0.14), "AccS": approx(50.0), "AccR": approx(50.0), "Outlier": approx(50.0)}
    all_vis = registration_metrics(PRED_FLOW, GT_FLOW, torch.ones(4, dtype=torch.bool))
    assert all_vis["occ"] is None and all_vis["vis"] == all_vis["full"]
    none = registration_metrics(PRED_FLOW, GT_FLOW)
    assert none["vis"] is None and none["occ"] is None
    strict = registration_metrics(PRED_FLOW, GT_FLOW, None, strict=0.01)
    assert strict["full"]["AccS"] == approx(0.0)


def test_inlier_ratio_hand_case_and_fewer_than_three():
    tgt = torch.zeros(4, 3, dtype=F64)
    gt_target = torch.tensor([[0.01, 0, 0], [0, 0.039, 0], [0, 0, 0.041], [0.5, 0, 0]], dtype=F64)
    src = torch.rand(4, 3, dtype=F64)
    assert inlier_ratio(src, tgt, gt_target) == approx(50.0)  # 0.01 and 0.039 are below 0.04 m
    assert inlier_ratio(src, tgt, gt_target, thresh=0.1) == approx(75.0)
    assert inlier_ratio(src[:2], tgt[:2], gt_target[:2]) == 0.0  # both inliers, but K < 3 scores 0
    assert inlier_ratio(src[:0], tgt[:0], gt_target[:0]) == 0.0


def test_coarse_gt_target_hand_cases():
    rot = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=F64))  # (x, y) -> (−y, x)
    trans = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    dense = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [9.0, 9, 9]], dtype=F64)
    flow = torch.tensor([[0.3, 0, 0], [0, 0.6, 0], [0, 0, 0.9], [50.0, 50, 50]], dtype=F64)
    # The origin is 1 m from the first three dense points: equal weights, f = (0.1, 0.2, 0.3), no radius.
    out = coarse_gt_target(torch.zeros(1, 3, dtype=F64), dense, flow, rot, trans)
    assert torch.allclose(out, torch.tensor([[-0.2, 0.1, 1.3]], dtype=F64), atol=1e-12)
    # A coarse node on a dense point takes that point's flow; (3, 1) translations are accepted.
    out = coarse_gt_target(dense[:1], dense, flow, rot, trans[:, None])
    assert torch.allclose(out, torch.tensor([[0.0, 1.3, 1.0]], dtype=F64), atol=1e-9)


def test_nfmr_hand_case():
    anchor_src = torch.tensor([[0.0, 0, 0], [0.02, 0, 0], [0.5, 0, 0]], dtype=F64)
    motion = torch.tensor([[0.0, 0, 0], [0.06, 0, 0], [9.0, 9, 9]], dtype=F64)
    anchor_tgt = anchor_src + motion
    query = torch.tensor([[0.01, 0, 0], [0.01, 0, 0], [5.0, 5, 5]], dtype=F64)
    # q1, q2 midway between anchors 1 and 2 (0.01 m each, the third is beyond 0.1 m and weighs
    # 1e-10 relative): Γ = (0.03, 0, 0). q3: all three far -> equal weights -> Γ = (3.02, 3, 3).
    gamma = torch.tensor([[0.03, 0, 0], [0.03, 0, 0], [3.02, 3, 3]], dtype=F64)
    offsets = torch.tensor([[0, 0.035, 0], [0, 0.045, 0], [0.0, 0, 0]], dtype=F64)  # success, fail, success
    value = nfmr(anchor_src, anchor_tgt, query, query + gamma + offsets)
    assert value == approx(200 / 3, rel=1e-7)
    assert nfmr(anchor_src, anchor_tgt, query, query + gamma + offsets, thresh=0.05) == approx(100.0)


def test_nfmr_with_few_or_no_anchors():
    query = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]], dtype=F64)
    one_src = torch.tensor([[0.5, 0, 0]], dtype=F64)
    one_tgt = one_src + torch.tensor([0.2, 0, 0], dtype=F64)
    # One anchor: its motion everywhere.
    target = query + torch.tensor([[0.2, 0, 0], [0.3, 0, 0]], dtype=F64)
    assert nfmr(one_src, one_tgt, query, target) == approx(50.0)
    assert nfmr(one_src[:0], one_tgt[:0], query, target) == 0.0
    assert nfmr(one_src, one_tgt, query[:0], target[:0]) == 0.0


def test_inlier_ratio_rigid_hand_case():
    pose = make_transform(torch.eye(3, dtype=F64), torch.tensor([1.0, 0, 0], dtype=F64))
    src = torch.tensor([[0.0, 0, 0], [1.0, 1, 1], [2.0, 0, 0]], dtype=F64)
    tgt = torch.tensor([[1.0, 0, 0.05], [2.0, 1, 1.2], [3.0, 0, 0.099]], dtype=F64)
    assert inlier_ratio_rigid(src, tgt, pose) == approx(200 / 3)
    assert inlier_ratio_rigid(src, tgt, torch.eye(4, dtype=F64)) == 0.0
    assert inlier_ratio_rigid(src[:0], tgt[:0], pose) == 0.0


def test_recalls_hand_cases():
    assert feature_match_recall([10.0, 5.0, 4.9, 60.0]) == approx(50.0)  # strictly above 5 %
    assert feature_match_recall([]) == 0.0
    assert registration_recall([0.1, 0.2, 0.21, 0.0]) == approx(75.0)  # at most 0.2 m
    assert registration_recall(np.array([0.5])) == 0.0


def test_rmse_criterion_hand_cases():
    eye = torch.eye(4, dtype=F64)
    info = torch.diag(torch.tensor([1.0, 4.0, 1.0, 1.0, 1.0, 1.0], dtype=F64))
    shift = make_transform(torch.eye(3, dtype=F64), torch.tensor([0.3, 0.4, 0.0], dtype=F64))
    assert rmse_criterion(shift, eye, info) == approx(math.sqrt(0.09 + 4 * 0.16))
    # The error is taken in the source frame: T_pred = T_gt · shift gives the same ΔT = shift.
    quarter_turn = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=F64))
    rot_gt = make_transform(quarter_turn, torch.zeros(3, dtype=F64))
    assert rmse_criterion(rot_gt @ shift, rot_gt, info) == approx(math.sqrt(0.73))
    # shift · T_gt instead moves by Rᵀ(0.3, 0.4, 0) = (0.4, −0.3, 0) in the source frame.
    assert rmse_criterion(shift @ rot_gt, rot_gt, info) == approx(math.sqrt(0.16 + 4 * 0.09))
    # Rotation of ±60° about z: q_z = ±sin 30° = ±0.5; with a cross term Σ₀₅ = 0.2 and t_x = 0.1
    # eᵀΣe = 0.01 ± 2·0.2·0.1·0.5 + 4·0.25 (the sign of q matters: active convention, w ≥ 0).
    info = torch.eye(6, dtype=F64)
    info[5, 5] = 4.0
    info[0, 5] = info[5, 0] = 0.2
    for sign, expected in ((1.0, 1.03), (-1.0, 0.99)):
        rot = axis_angle_to_matrix(torch.tensor([0.0, 0.0, sign * math.pi / 3], dtype=F64))
        pred = make_transform(rot, torch.tensor([0.1, 0.0, 0.0], dtype=F64))
        assert rmse_criterion(pred, eye, info) == approx(math.sqrt(expected))
    assert rmse_criterion(eye, eye, info) == 0.0
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        rmse_criterion(torch.eye(3), eye, info)


def test_chamfer_hand_case():
    a = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]], dtype=F64)
    b = torch.tensor([[0.0, 0, 0.1]], dtype=F64)
    assert chamfer_l1(a, b) == approx((0.1 + math.sqrt(1.01)) / 2 + 0.1)
    assert chamfer_l1(a, a) == 0.0
    with pytest.raises(ValueError, match="non-empty"):
        chamfer_l1(a, b[:0])


def test_aggregate_means_nested_subsets_and_counts_skips():
    rows = [
        {"name": "a", "full": {"EPE": 0.1, "AccS": 50.0}, "occ": None, "IR": 80.0, "converged": True},
        {"name": "b", "full": {"EPE": 0.3, "AccS": 70.0}, "occ": {"EPE": 0.5}, "IR": None, "converged": False},
        {"name": "c", "full": {"EPE": 0.2, "AccS": 60.0}, "occ": {"EPE": 0.7}, "IR": np.float32(90.0)},
    ]
    out = aggregate(rows)
    assert out["full"] == {"EPE": approx(0.2), "AccS": approx(60.0)}
    assert out["occ"] == {"EPE": approx(0.6)} and out["occ_skipped"] == 1
    assert out["IR"] == approx(85.0) and out["IR_skipped"] == 1
    assert out["converged"] == approx(0.5) and out["converged_skipped"] == 1  # absent counts as skipped
    assert "name" not in out and "full_skipped" not in out
    assert aggregate([{"occ": None}, {"occ": None}]) == {"occ": None, "occ_skipped": 2}
    assert aggregate([{"x": float("nan")}, {"x": 2.0}]) == {"x": 2.0, "x_skipped": 1}
    assert aggregate([]) == {}


def test_one_mean_over_pairs_serves_aggregate_and_the_eval_summary():
    """None and NaN are skipped and counted the same way by both callers (summary.json used to turn NaN into NaN)."""
    from nonrigid.evaluation import summarize

    values = [1.0, None, float("nan"), np.float32(3.0), torch.tensor(5.0)]
    assert mean_over_pairs(values) == (approx(3.0), 2)
    assert mean_over_pairs([True, False]) == (0.5, 0)
    assert mean_over_pairs([None, float("nan")]) == (None, 2) and mean_over_pairs([]) == (None, 0)
    with pytest.raises(TypeError, match="numbers or None"):
        mean_over_pairs([1.0, "a"])
    assert aggregate([{"EPE": v} for v in values]) == {"EPE": approx(3.0), "EPE_skipped": 2}
    rows = [{"pair": str(k), "status": "ok", "EPE": v, "IR": v} for k, v in enumerate(values)]
    summary = summarize(rows, "gt", "ndp", {})
    assert summary["EPE"] == approx(3.0) and summary["EPE_skipped"] == 2
    assert summary["IR"] == approx(3.0)


def test_metrics_on_exact_registration_are_perfect():
    # Composition check: the rows of a perfect prediction aggregate to the perfect numbers.
    rows = [registration_metrics(GT_FLOW, GT_FLOW, torch.tensor([True, False, True, False]))] * 3
    out = aggregate(rows)
    for subset in ("full", "vis", "occ"):
        assert out[subset] == {"EPE": 0.0, "AccS": 100.0, "AccR": 100.0, "Outlier": 0.0}


# ------------------------------------------------------------------------------ real 3DMatch pairs
def _pairs(testdata: Path) -> list[Path]:
    files = sorted((testdata / "3dmatch_pairs").glob("*.npz"))
    if not files:
        pytest.skip("no 3DMatch pairs in the test data")
    return files


def _load(path: Path):
    d = np.load(path)
    return (
        torch.from_numpy(d["src"]).double(),
        torch.from_numpy(d["tgt"]).double(),
        torch.from_numpy(d["T_tgt_src"]).double(),
        torch.from_numpy(d["gt_info"]).double(),
        str(d["benchmark"]),
    )


def _right_perturb(T_gt, rot=None, trans=None):
    """T_gt · P: the perturbation acts in the source frame, so ΔT = P exactly."""
    rot = torch.eye(3, dtype=F64) if rot is None else rot
    trans = torch.zeros(3, dtype=F64) if trans is None else trans
    return T_gt @ make_transform(rot, trans)


def test_rr_on_real_pairs_ground_truth_and_perturbations(testdata):
    rmses_gt, rmses_shift, rmses_rot20 = [], [], []
    for path in _pairs(testdata):
        _, _, T_gt, info, benchmark = _load(path)
        rmses_gt.append(rmse_criterion(T_gt, T_gt, info))
        assert rmses_gt[-1] < 1e-6, path.name
        # 0.5 m anywhere: Σ_tt = Σ₀₀·I in these files, so the rmse is 0.5 m exactly.
        for axis in torch.eye(3, dtype=F64):
            value = rmse_criterion(_right_perturb(T_gt, trans=0.5 * axis), T_gt, info)
            assert value == approx(0.5, rel=1e-4), (path.name, value)
            rmses_shift.append(value)
        # Pure rotation ΔT of angle θ about u: e = [0, sin(θ/2)·u], rmse = sin(θ/2)·sqrt(uᵀΣ_rr u / Σ₀₀).
        ux = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
        for deg in (10.0, 20.0):
            th = math.radians(deg)
            value = rmse_criterion(_right_perturb(T_gt, rot=axis_angle_to_matrix(ux * th)), T_gt, info)
            assert value == approx(math.sin(th / 2) * math.sqrt(float(info[3, 3] / info[0, 0])), rel=1e-9)
            if deg == 10.0 and benchmark == "3DMatch":
                assert value > 0.2, (path.name, value)  # 10° about the camera x axis fails
            if deg == 20.0:
                rmses_rot20.append(value)
        # A small error (1°, 2 cm) still counts as a success.
        one_degree = axis_angle_to_matrix(ux * math.radians(1.0))
        small = _right_perturb(T_gt, rot=one_degree, trans=torch.tensor([0.02, 0, 0], dtype=F64))
        assert rmse_criterion(small, T_gt, info) < 0.2
    assert registration_recall(rmses_gt) == 100.0
    assert registration_recall(rmses_shift) == 0.0
    assert registration_recall(rmses_rot20) == 0.0


def test_rmse_criterion_matches_an_independent_quaternion(testdata):
    # scipy's Rotation gives (x, y, z, w) for the same (active) rotation: reorder, make w ≥ 0.
    # The stored poses are orthonormal to ~6e-5 only and scipy projects onto SO(3) first while the
    # quaternion here reads the matrix as it is, hence a relative tolerance of 1e-5, not 1e-12.
    from scipy.spatial.transform import Rotation

    gen = torch.Generator().manual_seed(0)
    for path in _pairs(testdata):
        _, _, T_gt, info, _ = _load(path)
        v = 0.3 * torch.randn(3, generator=gen, dtype=F64)
        pred = make_transform(axis_angle_to_matrix(v), 0.2 * torch.randn(3, generator=gen, dtype=F64)) @ T_gt
        delta = np.linalg.inv(T_gt.numpy()) @ pred.numpy()
        x, y, z, w = Rotation.from_matrix(delta[:3, :3]).as_quat()
        q = np.array([x, y, z]) * (1.0 if w >= 0 else -1.0)
        err = np.concatenate([delta[:3, 3], q])
        expected = math.sqrt(float(err @ info.numpy() @ err / info[0, 0]))
        assert rmse_criterion(pred, T_gt, info) == approx(expected, rel=1e-5)


@functools.lru_cache(maxsize=None)
def _fpfh_matches(path: Path):
    """Mutual nearest neighbours in FPFH space on 5 cm voxels: a matcher that never sees the pose."""
    o3d = open3d_or_skip()
    from scipy.spatial import cKDTree

    d = np.load(path)

    def describe(points):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        cloud = cloud.voxel_down_sample(0.05)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
        feats = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100)
        )
        return np.asarray(cloud.points), np.asarray(feats.data).T

    src, f_src = describe(d["src"])
    tgt, f_tgt = describe(d["tgt"])
    _, s2t = cKDTree(f_tgt).query(f_src)
    _, t2s = cKDTree(f_src).query(f_tgt)
    keep = np.nonzero(t2s[s2t] == np.arange(len(src)))[0]
    return torch.from_numpy(src[keep]), torch.from_numpy(tgt[s2t[keep]])


def test_3dmatch_protocol_end_to_end_with_fpfh_and_ransac(testdata):
    irs, rmses = [], []
    for path in _pairs(testdata):
        src, tgt, T_gt, info, _ = _load(path)
        m_src, m_tgt = _fpfh_matches(path)
        ir_gt = inlier_ratio_rigid(m_src, m_tgt, T_gt)
        ir_identity = inlier_ratio_rigid(m_src, m_tgt, torch.eye(4, dtype=F64))
        assert ir_gt > ir_identity + 3.0, (path.name, ir_gt, ir_identity)
        irs.append(ir_gt)
        fit = ransac_rigid(m_src, m_tgt, inlier_thresh=0.075, max_iters=50000, seed=0)
        rmses.append(rmse_criterion(make_transform(fit.rot, fit.trans), T_gt, info))
    # Measured: IR 10.4 / 6.1 / 6.8 %, rmse 0.046 / 0.063 / 0.065 m (RANSAC on FPFH matches).
    assert feature_match_recall(irs) == 100.0, irs
    assert registration_recall(rmses) == 100.0, rmses
