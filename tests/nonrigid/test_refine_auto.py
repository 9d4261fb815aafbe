"""``refine=auto``: a mesh source is refined unless it is larger than the stage's bound."""

import json

import numpy as np
import trimesh

import nonrigid.pipeline as pipeline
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


def test_auto_skips_a_mesh_above_the_bound_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "AUTO_REFINE_MAX_VERTICES", 100)
    report = _report(tmp_path, "large")
    assert report["diagnostics"]["refine"]["name"] == "none"
    assert any("mesh refinement skipped" in w for w in report["diagnostics"]["warnings"])
