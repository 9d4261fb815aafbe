"""Hostile files, degenerate geometry, non-finite stages, and two commands on one --out.

Each case was a failure before: exit 0 with part of a mesh gone, ``internal error`` (exit 1), a raw
Python warning with a source line, or two evals writing 8 rows for 4 pairs.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from nonrigid.cli import main
from nonrigid.errors import NumericalError
from nonrigid.evaluation import read_results, run_eval
from nonrigid.fsutil import folder_lock
from nonrigid.io import read_geometry
from nonrigid.pointfiles import write_pcd
from nonrigid.pipeline import Pipeline, resolve_config
from tests.helpers import REPO, make_pair_npz, run_cli, sphere_points

FAST = ["--matcher", "none", "--backend", "identity", "--no-preview"]


def one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


def cloud(tmp_path: Path, name: str, points: np.ndarray) -> Path:
    np.save(tmp_path / name, points)
    return tmp_path / name


@pytest.fixture
def target(tmp_path) -> Path:
    return cloud(tmp_path, "tgt.npy", sphere_points(200, np.random.default_rng(1)))


# -------------------------------------------------------------------------------------------- the five cases


def test_truncated_binary_cactus_is_exit_2(tmp_path, testdata, target):
    mesh = trimesh.load(testdata / "cactus" / "cactus5.ply", process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    code, _, stderr = run_cli("run", "--source", tmp_path / "half.ply", "--target", target, "--out", tmp_path / "o", *FAST)
    assert code == 2 and "half.ply: truncated" in one_error_line(stderr)


def test_coordinates_of_1e30_are_exit_2_not_an_internal_error(tmp_path, target):
    points = sphere_points(200, np.random.default_rng(0))
    points[5] = 1e30
    src = cloud(tmp_path, "big.npy", points)
    # the default pipeline (diffpcr + ndp) ended in "internal error: IndexError" here
    code, _, stderr = run_cli("run", "--source", src, "--target", target, "--out", tmp_path / "o", "--no-preview")
    assert code == 2 and "big.npy: coordinates reach 1e+30" in one_error_line(stderr)


class _Sentinel:
    """Unpickling this would create a file: proof that no code ran."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def _not_deformations(tmp_path: Path) -> dict:
    files = {}
    files["plain pickle"] = tmp_path / "any.pt"
    files["plain pickle"].write_bytes(pickle.dumps({"a": 1, "b": [1, 2]}))
    files["code pickle"] = tmp_path / "code.pt"
    files["code pickle"].write_bytes(pickle.dumps(_Sentinel(tmp_path / "ran")))
    files["other checkpoint"] = tmp_path / "model.pt"
    torch.save({"model": torch.nn.Linear(3, 3).state_dict(), "epoch": 3}, files["other checkpoint"])
    files["foreign class"] = tmp_path / "foreign.pt"
    torch.save({"class": "subprocess:Popen", "state_dict": {}}, files["foreign class"])
    files["wrong tensors"] = tmp_path / "wrong.pt"
    torch.save({"class": "nonrigid.deformations:RigidDeformation", "state_dict": {"rot": torch.zeros(7)}},
               files["wrong tensors"])
    files["wrong arguments"] = tmp_path / "args.pt"
    torch.save({"class": "nonrigid.deformations:IDWDeformation", "state_dict": {}, "init_kwargs": {"bogus": 1}},
               files["wrong arguments"])
    files["truncated"] = tmp_path / "cut.pt"
    torch.save({"class": "x", "state_dict": {"w": torch.zeros(100)}}, files["truncated"])
    files["truncated"].write_bytes(files["truncated"].read_bytes()[:300])
    return files


@pytest.mark.parametrize("case", ["plain pickle", "code pickle", "other checkpoint", "foreign class",
                                  "wrong tensors", "wrong arguments", "truncated"])
def test_warp_with_a_file_that_is_not_a_deformation_is_exit_2(tmp_path, target, case, capsys):
    path = _not_deformations(tmp_path)[case]
    code = main(["warp", "--deformation", str(path), "--input", str(target), "--output", str(tmp_path / "w.npy")])
    line = one_error_line(capsys.readouterr().err)
    assert code == 2 and line.startswith(f"error: {path}: "), line
    assert not (tmp_path / "ran").exists() and not (tmp_path / "w.npy").exists()


def test_warp_cli_with_a_pickle_is_exit_2(tmp_path, target):
    path = _not_deformations(tmp_path)["plain pickle"]
    code, _, stderr = run_cli("warp", "--deformation", path, "--input", target, "--output", tmp_path / "w.npy")
    assert code == 2 and "any.pt: not a saved deformation" in one_error_line(stderr)  # was UnpicklingError, 1


def _degenerate(kind: str) -> np.ndarray:
    rng = np.random.default_rng(0)
    if kind == "identical":
        return np.tile([[0.1, 0.2, 0.3]], (100, 1))
    if kind == "within 1e-30":
        return 1e-30 * rng.normal(size=(100, 3))
    t = rng.uniform(-1, 1, size=(200, 1))
    if kind == "collinear":
        return t * np.array([[0.3, 0.2, 0.1]]) + 0.5
    points = rng.normal(size=(200, 3))
    points[:, 2] = 0.25  # planar
    return points


@pytest.mark.parametrize("kind", ["identical", "within 1e-30"])
def test_coincident_points_are_refused(tmp_path, target, kind, capsys):
    src = cloud(tmp_path, "deg.npy", _degenerate(kind))
    code = main(["run", "--source", str(src), "--target", str(target), "--out", str(tmp_path / "o"), *FAST])
    assert code == 2 and "no deformation is defined" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("kind", ["collinear", "planar"])
def test_flat_clouds_register_with_a_warning_in_output_and_report(tmp_path, target, kind, capsys):
    src = cloud(tmp_path, "deg.npy", _degenerate(kind))
    out = tmp_path / "o"
    assert main(["run", "--source", str(src), "--target", str(target), "--out", str(out), *FAST]) == 0
    err = capsys.readouterr().err
    assert f"warning: {src}: points are {kind}" in err and "UserWarning" not in err, err
    warnings = json.loads((out / "report.json").read_text())["diagnostics"]["warnings"]
    assert any(f"points are {kind}" in w for w in warnings), warnings


def test_planar_source_through_the_default_pipeline(tmp_path, target):
    src = cloud(tmp_path, "plane.npy", _degenerate("planar"))
    code, _, stderr = run_cli("run", "--source", src, "--target", target, "--out", tmp_path / "o", "--no-preview",
                              "--set", "backend.levels=2", "--set", "backend.max_iters=20")  # diffpcr + ndp, short
    assert code == 0, stderr
    assert "points are planar" in stderr and "Traceback" not in stderr


def test_dropped_nan_points_are_one_line_and_in_the_report(tmp_path, target):
    points = sphere_points(200, np.random.default_rng(0))
    points[:3] = np.nan
    src = cloud(tmp_path, "somenan.npy", points)
    out = tmp_path / "o"
    code, _, stderr = run_cli("run", "--source", src, "--target", target, "--out", out, *FAST)
    assert code == 0, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert lines == [f"warning: {src}: dropped 3 of 200 points with NaN or infinite coordinates"], stderr
    report = json.loads((out / "report.json").read_text())
    assert report["diagnostics"]["warnings"] == [lines[0][len("warning: "):]]


def test_complex_arrays_are_refused(tmp_path, target, capsys):
    src = cloud(tmp_path, "c.npy", sphere_points(100, np.random.default_rng(0)) + 1j)
    assert main(["run", "--source", str(src), "--target", str(target), "--out", str(tmp_path / "o"), *FAST]) == 2
    assert "complex" in one_error_line(capsys.readouterr().err)
    good = dict(np.load(make_pair_npz(tmp_path / "p.npz", n=100)))
    np.savez(tmp_path / "cpair.npz", **dict(good, s_pc=good["s_pc"].astype(np.complex64)))
    assert main(["run", "--pair", str(tmp_path / "cpair.npz"), "--out", str(tmp_path / "o2"), *FAST]) == 2
    assert "'s_pc' holds complex numbers" in one_error_line(capsys.readouterr().err)


# ---------------------------------------------------------------------------------------- one --out, two commands


@pytest.fixture
def pairs(tmp_path) -> Path:
    root = tmp_path / "data"
    for k in range(4):
        make_pair_npz(root / "seq" / f"cam1_000{k}_cam2_001{k}.npz", n=150, seed=k)
    return root


EVAL_FAST = ["--matcher", "gt", "--backend", "rigid", "--quiet"]


def test_second_eval_on_a_locked_out_is_exit_2(tmp_path, pairs, capsys):
    out = tmp_path / "eval"
    out.mkdir()
    with folder_lock(out, "eval"):  # an eval in progress
        code = main(["eval", "--data", str(pairs), "--out", str(out), *EVAL_FAST])
    line = one_error_line(capsys.readouterr().err)
    assert code == 2 and f"{out}: another eval is writing into this folder (eval, pid " in line, line
    assert not (out / "results.jsonl").exists()
    assert main(["eval", "--data", str(pairs), "--out", str(out), *EVAL_FAST]) == 0  # the lock died with its holder
    assert len(read_results(out / "results.jsonl")) == 4


def test_two_evals_started_together_write_each_pair_once(tmp_path, pairs):
    out = tmp_path / "eval"
    cmd = [sys.executable, str(REPO / "run_pipeline.py"), "eval", "--data", str(pairs), "--out", str(out), *EVAL_FAST]
    procs = [subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    # either the second was refused while the first ran, or it started after and found every pair done
    assert codes in ([0, 2], [0, 0]), results
    for code, err in results:
        if code == 2:
            assert "another eval is writing into this folder" in one_error_line(err)
    rows = read_results(out / "results.jsonl")
    assert sorted(r["pair"] for r in rows) == sorted({r["pair"] for r in rows}) and len(rows) == 4  # was 8
    assert json.loads((out / "summary.json").read_text())["pairs"] == 4


def test_rerun_into_a_folder_replaces_the_earlier_run_whole(tmp_path, target):
    out = tmp_path / "o"
    with_gt = make_pair_npz(tmp_path / "p.npz", n=150)
    assert main(["run", "--pair", str(with_gt), "--out", str(out), *FAST, "--quiet"]) == 0
    assert (out / "metrics.json").exists()
    src = cloud(tmp_path, "src.npy", sphere_points(150, np.random.default_rng(3)))
    assert main(["run", "--source", str(src), "--target", str(target), "--out", str(out), *FAST, "--quiet"]) == 0
    # before: the first run's metrics.json stayed beside the second run's files
    assert not (out / "metrics.json").exists()
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["source"] == str(src)
    assert {Path(p).parent for p in report["outputs"].values()} == {out}
    assert sorted(p.name for p in out.iterdir()) == sorted([*(Path(p).name for p in report["outputs"].values()),
                                                            "report.json"])
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name or ".old-" in p.name]


def test_run_refuses_a_folder_with_other_files(tmp_path, target, pairs, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    src = cloud(tmp_path, "src.npy", sphere_points(150, np.random.default_rng(3)))
    assert main(["run", "--source", str(src), "--target", str(target), "--out", str(mine), *FAST]) == 2
    assert "not an earlier run's outputs (thesis.tex)" in one_error_line(capsys.readouterr().err)
    assert (mine / "thesis.tex").read_text() == "precious" and sorted(p.name for p in mine.iterdir()) == [
        ".lock", "thesis.tex"]
    evaluated = tmp_path / "eval"
    assert main(["eval", "--data", str(pairs), "--out", str(evaluated), *EVAL_FAST]) == 0
    capsys.readouterr()
    assert main(["run", "--source", str(src), "--target", str(target), "--out", str(evaluated), *FAST]) == 2
    assert "results.jsonl" in one_error_line(capsys.readouterr().err)
    (tmp_path / "o").mkdir()
    with folder_lock(tmp_path / "o", "run"):  # a run in progress
        assert main(["run", "--source", str(src), "--target", str(target), "--out", str(tmp_path / "o"), *FAST]) == 2
    assert "another run is writing" in one_error_line(capsys.readouterr().err)


def test_run_refuses_the_current_folder_as_out(tmp_path, target, monkeypatch, capsys):
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    src = cloud(tmp_path, "src.npy", sphere_points(150, np.random.default_rng(3)))
    for out in (".", str(tmp_path)):
        assert main(["run", "--source", str(src), "--target", str(target), "--out", out, *FAST]) == 2
        assert "is the current folder" in one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in here.iterdir()) == []


# ------------------------------------------------------------------------------------------ non-finite stages


def _nan_matcher(monkeypatch, poison_name: str) -> None:
    from nonrigid.matchers import GroundTruthMatcher

    original = GroundTruthMatcher.match

    def match(self, pair):
        corr = original(self, pair)
        if pair.name == poison_name:
            corr.confidence[0] = float("nan")
        return corr

    monkeypatch.setattr(GroundTruthMatcher, "match", match)


def test_eval_records_a_non_finite_matcher_as_a_failed_row_and_goes_on(tmp_path, pairs, monkeypatch):
    poisoned = "seq/cam1_0001_cam2_0011.npz"
    _nan_matcher(monkeypatch, poisoned)
    config = resolve_config(matcher="gt", backend="rigid")
    summary = run_eval(str(pairs), config, tmp_path / "eval", progress=False)
    rows = {r["pair"]: r for r in read_results(tmp_path / "eval" / "results.jsonl")}
    assert poisoned in rows, sorted(rows)
    assert rows[poisoned]["status"] == "error" and rows[poisoned]["stage"] == "match"
    assert "non-finite confidence" in rows[poisoned]["error"]
    assert summary["pairs"] == 4 and summary["failed"] == 1


def test_non_finite_ndp_loss_stops_the_pair_in_stage_deform(tmp_path, monkeypatch):
    from ndp import losses

    monkeypatch.setattr(losses.ChamferTarget, "__call__", lambda self, *a, **k: torch.tensor(float("nan")))
    config = resolve_config(matcher="none", backend="ndp", overrides=["backend.levels=2", "backend.max_iters=3"])
    pipeline = Pipeline(config)
    pair = pipeline.load(pair=str(make_pair_npz(tmp_path / "p.npz", n=150)))
    with pytest.raises(NumericalError, match="stage 'deform': NDP loss became non-finite") as info:
        pipeline.run(pair)
    assert info.value.stage == "deform"


def test_non_finite_warped_points_stop_the_pair_in_stage_interpolate(tmp_path, monkeypatch, capsys):
    from nonrigid.deformations import IdentityDeformation

    monkeypatch.setattr(IdentityDeformation, "warp", lambda self, points: points * float("nan"))
    pair = make_pair_npz(tmp_path / "p.npz", n=150)
    assert main(["run", "--pair", str(pair), "--out", str(tmp_path / "o"), *FAST]) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "stage 'interpolate'" in line and "internal error" not in line, line
    assert not (tmp_path / "o" / "report.json").exists()


# ------------------------------------------------------------------------------------------ Open3D missing


def test_open3d_that_cannot_load_is_one_line_naming_the_system_packages(monkeypatch, tmp_path, capsys):
    import builtins

    real_import = builtins.__import__

    def no_libusb(name, *args, **kwargs):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_libusb)
    assert main(["synth", "--out", str(tmp_path / "s"), "--n", "1", "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "error: open3d: cannot be loaded (libusb-1.0.so.0" in line and "apt-get install libusb-1.0-0" in line
    # reading and writing clouds does not need it
    write_pcd(tmp_path / "c.pcd", sphere_points(50, np.random.default_rng(0)))
    assert read_geometry(tmp_path / "c.pcd").points.shape == (50, 3)
