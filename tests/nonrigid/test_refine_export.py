"""Textured and coloured meshes survive the refinement: UVs, vertex colours, faces and vertex order in .obj .ply .glb."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from nonrigid.cli import main


def _load(path):
    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        (loaded,) = loaded.geometry.values()
    return loaded


@pytest.fixture
def meshes(tmp_path):
    """A shuffled icosphere source (so a writer that sorts vertices is caught) with UVs or vertex colours, and an
    ellipsoid target it is refined onto."""
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    perm = rng.permutation(len(sphere.vertices))
    verts = np.asarray(sphere.vertices)[perm]
    faces = np.argsort(perm)[np.asarray(sphere.faces)]
    uv = rng.random((len(verts), 2))
    colours = rng.integers(0, 256, (len(verts), 4), dtype=np.uint8)
    colours[:, 3] = 255
    textured = trimesh.Trimesh(verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
    coloured = trimesh.Trimesh(verts, faces, vertex_colors=colours, process=False)
    target = trimesh.creation.icosphere(subdivisions=4)
    target.vertices = np.asarray(target.vertices) * [1.06, 1.0, 0.95]
    paths = {"uv": tmp_path / "textured.ply", "colours": tmp_path / "coloured.ply", "target": tmp_path / "target.ply"}
    textured.export(paths["uv"])
    coloured.export(paths["colours"])
    target.export(paths["target"])
    return paths, verts, faces, uv, colours


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
@pytest.mark.parametrize("kind", ["uv", "colours"])
def test_refined_mesh_keeps_attributes_and_vertex_order(tmp_path, meshes, ext, kind):
    paths, verts, faces, uv, colours = meshes
    out = tmp_path / f"out_{kind}{ext.replace('.', '_')}"
    code = main(["run", "--source", str(paths[kind]), "--target", str(paths["target"]), "--matcher", "none",
                 "--backend", "identity", "--set", "rigid_init.method=none", "--out-mesh", f"warped{ext}",
                 "--no-preview", "--quiet", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["diagnostics"]["refine"]["name"] == "arap"
    flow = np.load(out / "flow.npy")
    assert np.linalg.norm(flow, axis=1).mean() > 0.01  # the refinement moved the sphere onto the ellipsoid
    back = _load(out / f"warped{ext}")
    np.testing.assert_allclose(back.vertices, verts + flow, atol=2e-6)  # vertex i is still vertex i
    np.testing.assert_array_equal(back.faces, faces)
    if kind == "uv":
        np.testing.assert_allclose(back.visual.uv, uv, atol=1e-6)
    else:
        np.testing.assert_array_equal(back.visual.vertex_colors, colours)
