"""Units and pose: the normalise and rigid-init stages (nonrigid/normalize.py, nonrigid/pose.py)."""

import json
import math
import warnings

import numpy as np
import pytest
import torch

from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.normalize import FramedDeformation, NormalizeConfig, move_target, resolve_units, scale_pair
from nonrigid.ops.se3 import axis_angle_to_matrix
from nonrigid.pose import RigidInitConfig, rigid_init
from nonrigid.types import PointCloudPair, load_deformation


def _units(side, **cfg):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = resolve_units(side, NormalizeConfig(**cfg))
    return out, [str(w.message) for w in caught]


@pytest.mark.parametrize("side, units", [(0.75, "m"), (7.5, "m"), (0.06, "m"), (750.0, "mm"), (75.0, "cm"),
                                         (1500.0, "mm"), (150.0, "cm"), (30.0, "cm")])
def test_auto_units_follow_the_documented_rule(side, units):
    out, caught = _units(side)
    assert out["units"] == units
    assert out["scale"] == {"m": 1.0, "cm": 0.01, "mm": 0.001}[units]
    assert out["guessed"] == (units != "m")
    assert any("assumed" in c for c in caught) == (units != "m")


def test_given_units_win_and_far_sizes_warn():
    out, caught = _units(750.0, units="m")
    assert out["units"] == "m" and out["scale"] == 1.0 and any("far from" in c for c in caught)
    out, caught = _units(0.75, units="mm")
    assert out["scale"] == 0.001 and any("far from" in c for c in caught)
    with pytest.warns(UserWarning, match="far from"):  # 4DMatch: metres, whatever the size says
        assert resolve_units(750.0, NormalizeConfig(), metric_file=True)["units"] == "m"
    out, _ = _units(0.25, extent=1.0)
    assert out["scale"] == pytest.approx(4.0)
    with pytest.raises(InputError, match="units"):
        resolve_units(1.0, NormalizeConfig(units="inch"))


def _pair(seed=0, n=300):
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=g)
    flow = 0.05 * torch.sin(3 * src)
    rot = axis_angle_to_matrix(torch.tensor([0.1, -0.2, 0.3]))
    trans = torch.tensor([0.2, 0.0, -0.1])
    tgt = (src + flow) @ rot.T + trans
    return PointCloudPair(src=src, tgt=tgt, gt_s2t_flow=flow, gt_rot=rot, gt_trans=trans, name="p")


def test_scale_and_move_keep_the_ground_truth_consistent():
    pair = _pair()
    scaled = scale_pair(pair, 0.001)
    assert torch.allclose(scaled.gt_flow, pair.gt_flow * 0.001, atol=1e-9)
    rot = axis_angle_to_matrix(torch.tensor([2.0, 0.5, -1.0]))
    trans = torch.tensor([1.0, -2.0, 0.5])
    moved = move_target(pair, rot, trans)
    # the moved target is where the ground truth now sends the source
    assert torch.allclose(pair.src + moved.gt_flow, moved.tgt, atol=1e-5)
    assert torch.allclose((moved.tgt @ rot.T) + trans, pair.tgt, atol=1e-5)


def test_framed_deformation_is_the_formula_and_survives_save_load(tmp_path):
    from nonrigid.deformations import RigidDeformation

    inner = RigidDeformation(axis_angle_to_matrix(torch.tensor([0.0, 0.3, 0.0])), torch.tensor([0.1, 0.2, 0.3]))
    rot, trans = axis_angle_to_matrix(torch.tensor([1.0, 0.0, 0.5])), torch.tensor([0.5, -0.5, 2.0])
    framed = FramedDeformation(inner, 0.001, rot, trans)
    x = torch.rand(50, 3) * 1000
    expected = (inner.warp(x * 0.001) @ rot.T + trans) / 0.001
    assert torch.allclose(framed.warp(x), expected, rtol=1e-5, atol=1e-3)
    framed.save(tmp_path / "d.pt")
    again = load_deformation(tmp_path / "d.pt")
    assert isinstance(again, FramedDeformation) and torch.equal(again.warp(x), framed.warp(x))


def _cloud(n=1500, seed=0):
    """An asymmetric object ~0.8 m across: three lobes of different size on a bent stem."""
    rng = np.random.default_rng(seed)
    parts = []
    for centre, radius, count in (((0, 0, 0), 0.25, n // 2), ((0.45, 0.1, 0), 0.12, n // 4), ((0, 0.4, 0.2), 0.08, n // 4)):
        d = rng.normal(size=(count, 3))
        parts.append(np.asarray(centre) + radius * d / np.linalg.norm(d, axis=1, keepdims=True))
    return torch.as_tensor(np.concatenate(parts), dtype=torch.float32)


@pytest.mark.parametrize("axis, degrees", [((1, 0, 0), 180), ((0, 1, 0), 90), ((1, 2, 3), 135)])
def test_rigid_init_recovers_a_large_rotation_and_shift(axis, degrees):
    src = _cloud()
    a = torch.tensor(axis, dtype=torch.float32)
    rot = axis_angle_to_matrix(a / a.norm() * math.radians(degrees))
    trans = torch.tensor([0.4, -0.2, 0.3])
    pose, diag = rigid_init(src, src @ rot.T + trans, RigidInitConfig(method="auto"), seed=0)
    assert pose is not None and diag["applied"], diag
    est_rot, est_trans = pose
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(est_rot.T @ rot)) - 1) / 2))))
    assert angle < 3.0, (angle, diag["chosen"])
    assert torch.allclose(src @ est_rot.T + est_trans, src @ rot.T + trans, atol=0.02)


def test_rigid_init_keeps_a_pair_that_is_already_in_pose():
    src = _cloud()
    tgt = src + 0.02 * torch.sin(4 * src)  # small non-rigid change, same pose
    pose, diag = rigid_init(src, tgt, RigidInitConfig(method="auto"), seed=0)
    assert pose is None and not diag["applied"] and diag["kept_because"]
    assert rigid_init(src, tgt, RigidInitConfig(method="none"))[0] is None


def _write_cloud_pair(tmp_path, factor=1.0, rot=None, shift=None):
    src = _cloud(800, seed=3).numpy().astype(np.float64)
    tgt = src + 0.03 * np.sin(3 * src)
    if rot is not None:
        tgt = tgt @ rot.T + shift
    paths = []
    for name, pts in (("a.xyz", src * factor), ("b.xyz", tgt * factor)):
        np.savetxt(tmp_path / name, pts)
        paths.append(tmp_path / name)
    return paths


def _run(tmp_path, name, src, tgt, *extra, matcher="gt"):
    out = tmp_path / name
    assert main(["run", "--source", str(src), "--target", str(tgt), "--matcher", matcher, "--set", "io.gt=index",
                 "--set", "backend.levels=3", "--set", "backend.max_iters=40", "--out", str(out), "--quiet",
                 "--no-preview", *extra]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_millimetre_files_give_the_metre_result_in_millimetres(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "mm").mkdir()
    out_m, rep_m = _run(tmp_path, "run_m", *_write_cloud_pair(tmp_path / "m"))
    out_mm, rep_mm = _run(tmp_path, "run_mm", *_write_cloud_pair(tmp_path / "mm", factor=1000.0))
    assert rep_mm["diagnostics"]["normalize"]["units"] == "mm"
    assert rep_mm["metrics"]["EPE"] == pytest.approx(rep_m["metrics"]["EPE"], rel=0.05)  # metres, both
    flow_m, flow_mm = np.load(out_m / "flow.npy"), np.load(out_mm / "flow.npy")
    assert np.allclose(flow_mm, 1000.0 * flow_m, atol=0.05 * 1000 * np.abs(flow_m).max())  # outputs in mm
    warped = load_deformation(out_mm / "deformation.pt")
    pts = torch.as_tensor(np.loadtxt(tmp_path / "mm" / "a.xyz"), dtype=torch.float32)
    with torch.no_grad():
        again = warped.warp(pts).numpy() - pts.numpy()
    assert np.allclose(again, flow_mm, atol=1e-2)  # the saved deformation maps mm to mm too


def test_rotated_target_is_registered_in_the_users_frame(tmp_path):
    """Chamfer-only NDP (no matches to pull it round): the rigid init makes a half turn harmless."""
    (tmp_path / "plain").mkdir()
    (tmp_path / "turned").mkdir()
    _, plain = _run(tmp_path, "run_plain", *_write_cloud_pair(tmp_path / "plain"), matcher="none")
    rot = axis_angle_to_matrix(torch.tensor([math.pi, 0.0, 0.0])).double().numpy()
    turned_files = _write_cloud_pair(tmp_path / "turned", rot=rot, shift=np.array([0.4, 0.0, 0.0]))
    out, turned = _run(tmp_path, "run_turned", *turned_files, matcher="none")
    assert plain["diagnostics"]["rigid_init"]["applied"] is False
    assert turned["diagnostics"]["rigid_init"]["applied"] is True
    assert turned["metrics"]["EPE"] <= 1.5 * plain["metrics"]["EPE"] + 1e-3, (turned["metrics"], plain["metrics"])
    flow = np.load(out / "flow.npy")  # in the user's frame: the warped source sits on the turned target
    src, tgt = (np.loadtxt(p) for p in turned_files)
    assert np.abs(src + flow - tgt).mean() < 2 * turned["metrics"]["EPE"] + 1e-3
    _, none = _run(tmp_path, "run_none", *turned_files, "--set", "rigid_init.method=none", matcher="none")
    assert none["metrics"]["EPE"] > 3 * turned["metrics"]["EPE"]  # without the stage it fails


def test_units_flag_says_what_the_files_are_in(tmp_path):
    (tmp_path / "m").mkdir()
    src, tgt = _write_cloud_pair(tmp_path / "m")
    _, auto = _run(tmp_path, "auto", src, tgt)
    _, given = _run(tmp_path, "given", src, tgt, "--units", "cm")
    assert auto["diagnostics"]["normalize"]["units"] == "m" and given["diagnostics"]["normalize"]["units"] == "cm"
    assert given["diagnostics"]["normalize"]["scale"] == 0.01
    with pytest.raises(SystemExit) as exited:  # argparse: a usage error
        main(["run", "--source", str(src), "--target", str(tgt), "--units", "inch", "--quiet"])
    assert exited.value.code == 2
