"""Every command end to end in a temporary folder, and every bad input as exit code 2."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nonrigid.cli import main
from nonrigid.fsutil import LOCK_NAME
from tests.helpers import make_pair_npz, run_cli, write_mesh_pair


@pytest.fixture
def meshes(tmp_path):
    return write_mesh_pair(tmp_path)


def test_run_meshes_writes_every_artefact(tmp_path, meshes):
    out = tmp_path / "out"
    code = main(["run", "--source", str(meshes[0]), "--target", str(meshes[1]), "--backend", "identity",
                 "--out", str(out), "--quiet"])
    assert code == 0
    names = {p.name for p in out.iterdir()}
    assert {"warped_source.ply", "flow.npy", "correspondences.npz", "deformation.pt", "report.json",
            "metrics.json"} <= names
    assert not [n for n in names if n.endswith(".tmp") or n.startswith(".")]
    warped = trimesh.load(out / "warped_source.ply", process=False)
    src = trimesh.load(meshes[0], process=False)
    np.testing.assert_array_equal(warped.faces, src.faces)
    report = json.loads((out / "report.json").read_text())
    assert {"config", "versions", "seed", "timings_s", "diagnostics"} <= set(report)
    assert set(report["timings_s"]) >= {"match", "deform", "interpolate", "evaluate", "export"}
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["EPE"] > 0  # identity: EPE = mean true displacement


def test_run_pair_with_gt_and_warp_command(tmp_path):
    pair = make_pair_npz(tmp_path / "p.npz", n=300)
    out = tmp_path / "o"
    code, stdout, stderr = run_cli("run", "--pair", pair, "--matcher", "gt", "--backend", "rigid", "--out", out,
                                   "--no-preview")
    assert code == 0, stderr
    assert "EPE" in stdout
    np.save(tmp_path / "pts.npy", np.random.default_rng(0).normal(size=(40, 3)))
    code, _, stderr = run_cli("warp", "--deformation", out / "deformation.pt", "--input", tmp_path / "pts.npy",
                              "--output", tmp_path / "w.npy")
    assert code == 0, stderr
    assert np.load(tmp_path / "w.npy").shape == (40, 3)


def _bad_inputs(tmp_path: Path) -> dict:
    good = make_pair_npz(tmp_path / "good.npz", n=100)
    data = dict(np.load(good))
    (tmp_path / "empty.ply").write_bytes(b"")
    (tmp_path / "novert.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    pts = np.random.default_rng(0).normal(size=(100, 3))
    pts[:90] = np.nan
    np.save(tmp_path / "nan.npy", pts)
    np.save(tmp_path / "few.npy", np.zeros((5, 3)))
    np.save(tmp_path / "ok.npy", np.random.default_rng(0).normal(size=(50, 3)))
    np.savez(tmp_path / "nokey.npz", **{k: v for k, v in data.items() if k != "rot"})
    np.savez(tmp_path / "badflow.npz", **dict(data, s2t_flow=data["s2t_flow"][:10]))
    (tmp_path / "cloud.abc").write_text("0 0 0\n")
    (tmp_path / "emptydir").mkdir()
    (tmp_path / "afile").write_text("x")
    ok = tmp_path / "ok.npy"
    return {
        "missing file": (["run", "--source", tmp_path / "nope.ply", "--target", ok], "nope.ply: file not found"),
        "empty file": (["run", "--source", tmp_path / "empty.ply", "--target", ok], "empty.ply: file is empty"),
        "mesh without vertices": (["run", "--source", tmp_path / "novert.ply", "--target", ok], "novert.ply"),
        "nan coordinates": (["run", "--source", tmp_path / "nan.npy", "--target", ok], "NaN or infinite"),
        "npz missing key": (["run", "--pair", tmp_path / "nokey.npz"], "missing required key 'rot'"),
        "flow not matching": (["run", "--pair", tmp_path / "badflow.npz"], "s2t_flow has shape"),
        "unknown extension": (["run", "--source", tmp_path / "cloud.abc", "--target", ok], "unknown extension"),
        "too few points": (["run", "--source", tmp_path / "few.npy", "--target", ok], "at least 10"),
        "eval without pairs": (["eval", "--data", tmp_path / "emptydir"], "contains no 4DMatch .npz pairs"),
        "unwritable output": (["run", "--pair", good, "--out", tmp_path / "afile" / "sub"], "cannot be written"),
        "unknown matcher": (["run", "--pair", good, "--matcher", "nope"], "unknown matcher"),
        "bad --set": (["run", "--pair", good, "--set", "io.max_points=many"], "io.max_points"),
        "missing deformation": (["warp", "--deformation", tmp_path / "no.pt", "--input", ok], "no.pt"),
    }


@pytest.mark.parametrize("case", [
    "missing file", "empty file", "mesh without vertices", "nan coordinates", "npz missing key", "flow not matching",
    "unknown extension", "too few points", "eval without pairs", "unwritable output", "unknown matcher", "bad --set",
    "missing deformation"])
def test_bad_input_exit_code_2(tmp_path, case):
    args, expected = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out_bad"
    if "--out" not in args:
        args = [*args, "--out", out]
    code, stdout, stderr = run_cli(*args, "--backend", "identity") if args[0] == "run" else run_cli(*args)
    assert code == 2, (code, stderr)
    lines = [line for line in stderr.splitlines() if line.strip() and not line.startswith("Warning")]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert "Traceback" not in stderr
    # nothing half-written: no output files at all for a failed run
    assert not out.exists() or not [p for p in out.iterdir() if not p.name.startswith(".")]


def test_debug_shows_the_traceback_and_keeps_exit_code_2(tmp_path):
    """--debug adds the traceback; bad input is still bad input (exit 2), ending with the usual one line."""
    code, _, stderr = run_cli("run", "--source", tmp_path / "nope.ply", "--target", tmp_path / "x.ply", "--debug")
    assert code == 2, (code, stderr)
    assert "Traceback (most recent call last)" in stderr and "InputError" in stderr
    assert stderr.strip().splitlines()[-1] == f"error: {tmp_path / 'nope.ply'}: file not found"


@pytest.mark.parametrize("args, expected", [
    (["run", "--bogus"], "unrecognized arguments: --bogus"),
    (["run", "--pair", "p.npz", "--seed", "x"], "argument --seed: invalid int value: 'x'"),
    (["eval"], "the following arguments are required: --data"),
])
def test_bad_usage_is_exit_code_2_naming_the_option(args, expected):
    """argparse's usage lines, then one error line naming the option (no traceback)."""
    code, _, stderr = run_cli(*args)
    assert code == 2, (code, stderr)
    lines = stderr.strip().splitlines()
    assert "error: " in lines[-1] and expected in lines[-1], lines[-1]
    assert "Traceback" not in stderr and lines[0].startswith("usage: nonrigid")


@pytest.mark.parametrize("error, line", [
    (RuntimeError("boom\nsecond line"), "internal error: RuntimeError: boom (rerun with --debug for the traceback)"),
    (None, "error: stage 'deform': warped points are NaN (a numerical failure; rerun with --debug for the traceback)"),
])
def test_internal_failure_is_exit_code_1_with_one_line(monkeypatch, capsys, error, line):
    import nonrigid.cli as cli
    from nonrigid.errors import NumericalError

    def broken(args):
        raise error if error is not None else NumericalError("deform", "warped points are NaN")

    monkeypatch.setattr(cli, "cmd_run", broken)
    assert main(["run", "--pair", "p.npz", "--quiet"]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [line]


def test_failed_rerun_keeps_previous_outputs(tmp_path):
    pair = make_pair_npz(tmp_path / "p.npz", n=200)
    out = tmp_path / "o"
    assert main(["run", "--pair", str(pair), "--backend", "identity", "--out", str(out), "--quiet",
                 "--no-preview"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = tmp_path / "bad.npz"
    np.savez(bad, s_pc=np.zeros((20, 3)))
    assert main(["run", "--pair", str(bad), "--backend", "identity", "--out", str(out), "--quiet"]) == 2
    # every file as it was; only the (empty, hidden) lock file of the failed run is new
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK_NAME} == before


def test_main_without_argv_returns_to_the_calling_program(tmp_path):
    """Only the console script ends the process after a run; a program calling main() keeps running."""
    import subprocess
    import sys

    from nonrigid.demo import demo_pair_path

    code = ("import sys; from nonrigid.cli import main; sys.argv = ['nonrigid', 'run', '--pair', sys.argv[1], "
            "'--matcher', 'gt', '--backend', 'rigid', '--out', sys.argv[2], '--quiet', '--no-preview']; "
            "print('returned', main())")
    proc = subprocess.run([sys.executable, "-c", code, str(demo_pair_path()), str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "returned 0" in proc.stdout, proc.stderr
