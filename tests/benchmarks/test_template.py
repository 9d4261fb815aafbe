"""The template-fitting benchmark's pieces (the benchmark itself is ``nonrigid bench --only template``)."""

import numpy as np
import trimesh

import nonrigid
from benchmarks.template import bench_template, farthest_point_indices, scan_of, unrefined


def test_it_runs_only_on_request():
    from nonrigid.bench import _all_benchmarks

    assert _all_benchmarks()["template"] is bench_template and bench_template.on_request


def test_farthest_points_are_spread_and_scans_see_one_side():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    idx = farthest_point_indices(np.asarray(sphere.vertices), 6)
    assert len(set(idx.tolist())) == 6
    chosen = np.asarray(sphere.vertices)[idx]
    gaps = np.linalg.norm(chosen[:, None] - chosen[None], axis=2) + 10 * np.eye(6)
    assert gaps.min() > 1.0  # six points on a unit sphere, at least a radius apart
    full = scan_of(sphere, count=4000, noise=0.0)
    assert full.shape == (4000, 3) and np.abs(np.linalg.norm(full, axis=1) - 1).max() < 0.01
    half = scan_of(sphere, count=4000, noise=0.0, view=np.array([1.0, 0.0, 0.0]))
    assert 1500 < len(half) < 2000 and half[:, 0].min() > -0.05


def test_unrefined_is_the_back_ends_result(tmp_path):
    src = trimesh.creation.icosphere(subdivisions=3)
    tgt = src.copy()
    tgt.vertices = np.asarray(tgt.vertices) * [1.05, 1.0, 0.96]
    fast = {"matcher": "none", "backend": "identity", "rigid_init__method": "none"}
    refined = nonrigid.register(src, tgt, **fast)
    np.testing.assert_allclose(unrefined(refined), np.asarray(src.vertices), atol=1e-6)  # identity back-end
    assert np.abs(refined.flow).max() > 0.01
    mm = src.copy()
    mm.vertices = np.asarray(src.vertices) * 1000.0
    tgt_mm = tgt.copy()
    tgt_mm.vertices = np.asarray(tgt.vertices) * 1000.0
    framed = nonrigid.register(mm, tgt_mm, units="mm", **fast)  # a FramedDeformation around the refined one
    np.testing.assert_allclose(unrefined(framed), np.asarray(mm.vertices), atol=1e-3)


def test_shape_transfer_figures_are_written_or_say_why(tmp_path):
    from benchmarks.template import SHAPE_TRANSFER_FIGURES, _shape_transfer_figures

    src = trimesh.creation.icosphere(subdivisions=2)
    tgt = trimesh.Trimesh(np.asarray(src.vertices) * [1.1, 1.0, 0.9], src.faces, process=False)
    warped = {"ndp": np.asarray(src.vertices) * 1.05, "ndp+refine": np.asarray(tgt.vertices)}
    quality = {"ndp": {"surface_mean_m": 0.05}, "ndp+refine": {"surface_mean_m": 0.0}}
    out = _shape_transfer_figures(tmp_path, src, tgt, warped, quality)
    if "skipped" in out:  # no off-screen OpenGL on this machine: one line why, no file
        assert "off-screen" in out["skipped"] and not list(tmp_path.iterdir())
        return
    assert out == SHAPE_TRANSFER_FIGURES
    for name in out.values():
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
