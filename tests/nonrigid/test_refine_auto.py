"""``refine=auto``: a mesh source is refined, a large one through a proxy mesh."""

import json

import numpy as np
import trimesh

from nonrigid.cli import main


def _meshes(tmp_path):
    src = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    tgt = trimesh.Trimesh(np.asarray(src.vertices) * [1.1, 0.95, 1.0], src.faces, process=False)
    src.export(tmp_path / "a.ply")
    tgt.export(tmp_path / "b.ply")
    return tmp_path / "a.ply", tmp_path / "b.ply"


def _report(tmp_path, name):
    a, b = _meshes(tmp_path)
    out = tmp_path / name
    assert main(["run", "--source", str(a), "--target", str(b), "--matcher", "none", "--set", "backend.levels=2",
                 "--set", "backend.max_iters=20", "--out", str(out), "--quiet", "--no-preview"]) == 0
    return json.loads((out / "report.json").read_text())


def test_auto_refines_a_small_mesh(tmp_path):
    assert _report(tmp_path, "small")["diagnostics"]["refine"]["name"] == "arap"


def test_auto_refines_a_mesh_above_the_bound_through_a_proxy(tmp_path):
    a, b = _meshes(tmp_path)
    out = tmp_path / "large"
    assert main(["run", "--source", str(a), "--target", str(b), "--matcher", "none", "--set", "backend.levels=2",
                 "--set", "backend.max_iters=20", "--set", "refine.max_vertices=60", "--out", str(out), "--quiet",
                 "--no-preview"]) == 0
    refine = json.loads((out / "report.json").read_text())["diagnostics"]["refine"]
    assert refine["name"] == "arap" and refine["proxy"]["of_vertices"] == 162
    assert 0 < refine["proxy"]["vertices"] <= 60 and refine["num_vertices"] == refine["proxy"]["vertices"]
