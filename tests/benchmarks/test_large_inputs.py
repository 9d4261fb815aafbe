"""bench --only large: identical subdivision keeps index ground truth; one measured run reads its report."""

import numpy as np
import pytest
import trimesh

from benchmarks.large_inputs import measure_run, run_command, subdivide_pair
from nonrigid.bench import _all_benchmarks
from tests.helpers import write_mesh_pair


def test_subdivided_meshes_keep_vertex_for_vertex_correspondence():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    moved = verts * np.array([1.0, 1.2, 0.8]) + 0.1  # an affine motion: midpoints map to midpoints
    va, vb, sub_faces = subdivide_pair(verts, moved, faces, levels=2)
    assert len(va) == len(vb) > 4 * len(verts)
    np.testing.assert_array_equal(va[: len(verts)], verts)  # the original vertices come first, in order
    np.testing.assert_allclose(vb, va * np.array([1.0, 1.2, 0.8]) + 0.1, atol=1e-12)  # vertex i <-> vertex i
    assert sub_faces.max() == len(va) - 1
    with pytest.raises(ValueError):
        subdivide_pair(verts, moved[:-1], faces)


def test_large_is_an_on_request_benchmark():
    fn = _all_benchmarks()["large"]
    assert getattr(fn, "on_request", False)


def test_measure_run_reads_wall_rss_and_report(tmp_path):
    a, b = write_mesh_pair(tmp_path, subdivisions=2, amplitude=0.02)
    config = tmp_path / "c.yaml"
    config.write_text("matcher: {name: none}\nbackend: {name: identity}\nexport: {preview: false}\n")
    out = tmp_path / "out"
    row = measure_run(run_command(a, b, out, config), out)
    assert row["wall_s"] > 0 and row["peak_rss_mb"] > 10 and row["num_points"] == len(trimesh.load(a, process=False).vertices)
    assert row["EPE"] > 0
    assert 0.5 < row["total_over_wall"] <= 1.0 + 1e-6  # the report's total covers the process, start to report
    faces = len(trimesh.load(a, process=False).faces)
    assert row["mesh_quality"]["num_faces"] == faces and row["mesh_quality"]["flipped_faces"] >= 0
    assert row["refine"]["name"] == "arap" and row["refine"]["proxy"] is None  # a small mesh is refined whole
    assert row["fit"] is None  # no correspondences: no choice between fits
