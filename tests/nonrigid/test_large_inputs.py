"""Large inputs: report.json accounts for the wall time, progress bars obey --quiet, and the stages whose cost
grew with the input (chamfer diagnostics, interpolation, the preview) work on bounded pieces."""

import json
import time

import numpy as np
import pytest
import torch
import trimesh

from nonrigid import progress
from nonrigid.cli import main
from nonrigid.metrics import chamfer_l1
from nonrigid.pipeline import chamfer_diagnostics, warp_points
from tests.helpers import write_mesh_pair

STAGES = {"startup", "setup", "load", "match", "prune", "deform", "interpolate", "evaluate", "diagnostics",
          "export", "preview"}


@pytest.fixture
def meshes(tmp_path):
    return write_mesh_pair(tmp_path)


def _run_args(meshes, out, *extra):
    return ["run", "--source", str(meshes[0]), "--target", str(meshes[1]), "--out", str(out), "--matcher", "gt",
            "--set", "backend.levels=2", "--set", "backend.max_iters=20", *extra]


def test_report_timings_add_up_to_the_wall_time(tmp_path, meshes):
    out = tmp_path / "out"
    t0 = time.perf_counter()
    assert main(_run_args(meshes, out, "--quiet")) == 0
    wall = time.perf_counter() - t0
    timings = json.loads((out / "report.json").read_text())["timings_s"]
    assert STAGES <= set(timings), sorted(STAGES - set(timings))
    stages = sum(v for k, v in timings.items() if k not in ("total", "unaccounted"))
    assert timings["startup"] == 0.0  # main() called with arguments: nothing before it is this command's
    assert abs(timings["total"] - stages - timings["unaccounted"]) < 1e-6
    assert abs(stages - timings["total"]) <= 0.1 * timings["total"], timings
    assert abs(timings["total"] - wall) <= 0.1 * wall, (timings["total"], wall)


def test_quiet_prints_no_progress_bars(tmp_path, meshes, monkeypatch, capfd):
    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # every bar would be drawn at once
    assert main(_run_args(meshes, tmp_path / "loud", "--no-preview")) == 0
    loud = capfd.readouterr()
    assert "deform (NDP levels)" in loud.err and "load" in loud.err  # the bars exist and go to stderr
    assert "NDP levels" not in loud.out
    assert main(_run_args(meshes, tmp_path / "quiet", "--no-preview", "--quiet")) == 0
    quiet = capfd.readouterr()
    assert quiet.out == "" and quiet.err == ""


def test_bars_are_off_outside_an_enabled_block(capfd, monkeypatch):
    monkeypatch.setattr(progress, "DELAY_S", 0.0)
    for _ in progress.bar(range(3), desc="hidden"):
        pass
    with progress.enabled():
        for _ in progress.bar(range(3), desc="shown"):
            pass
    err = capfd.readouterr().err
    assert "shown" in err and "hidden" not in err


def test_process_seconds_is_the_age_of_this_process():
    age = progress.process_seconds()
    assert age is None or 0.0 < age < 24 * 3600


def test_chamfer_diagnostics_subsample_large_clouds():
    gen = torch.Generator().manual_seed(0)
    src = torch.rand(3000, 3, generator=gen)
    tgt = src + 0.01 * torch.randn(3000, 3, generator=gen)
    warped = tgt + 0.001
    full = chamfer_diagnostics(src, warped, tgt, seed=0)  # below the cap: every point, the exact values
    assert full["chamfer_before"] == pytest.approx(float(chamfer_l1(src, tgt)))
    assert full["chamfer_after"] == pytest.approx(float(chamfer_l1(warped, tgt)))
    sub = chamfer_diagnostics(src, warped, tgt, seed=0, num_points=1000)
    assert sub == chamfer_diagnostics(src, warped, tgt, seed=0, num_points=1000)  # seeded: the same subset
    assert sub != chamfer_diagnostics(src, warped, tgt, seed=1, num_points=1000)
    # an estimate of the same quantity: a 1000-point subset of a 3000-point cloud is sparser, so larger
    assert full["chamfer_before"] < sub["chamfer_before"] < 3 * full["chamfer_before"]


class _Recording(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = []

    def warp(self, points):
        self.calls.append(points.shape[0])
        return points * 2 + 1


def test_warp_points_in_chunks_equals_one_call():
    points = torch.rand(1000, 3)
    deformation = _Recording()
    out = warp_points(deformation, points, chunk=300)
    assert deformation.calls == [300, 300, 300, 100]
    torch.testing.assert_close(out, points * 2 + 1)


def test_preview_decimates_large_meshes_and_clouds():
    from nonrigid.viz import _decimate, _preview_data

    mesh = trimesh.creation.icosphere(subdivisions=5)  # 10 242 vertices
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    reduce, kept = _decimate(verts, faces, 2000)
    drawn = reduce(verts)
    assert len(drawn) <= 2000 and kept.max() < len(drawn) and kept.min() >= 0
    assert (kept[:, 0] != kept[:, 1]).all() and (kept[:, 1] != kept[:, 2]).all()
    np.testing.assert_allclose(np.linalg.norm(drawn, axis=1), 1.0, atol=0.05)  # cell means stay on the sphere
    np.testing.assert_allclose(reduce(np.full(len(verts), 7.0)), 7.0)
    errors = np.linspace(0.0, 0.05, len(verts))
    data = _preview_data(verts, verts, verts + 0.01, faces, faces, errors, (1600, 600), (0, 50), max_points=2000)
    assert data.src.shape == data.warped.shape and len(data.src) <= 2000
    assert data.error_all_mm is not None and len(data.error_all_mm) == len(verts)  # stats over every point
    assert "drawn reduced" in data.note
    cloud = _preview_data(verts, verts, verts, None, None, None, (1600, 600), (0, 50), max_points=1000)
    assert len(cloud.src) == len(cloud.tgt) == 1000
    small = _preview_data(verts, verts, verts, faces, faces, errors, (1600, 600), (0, 50), max_points=None)
    assert len(small.src) == len(verts) and small.note == ""
