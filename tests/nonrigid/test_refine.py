"""The refine stage: analytic cases, its pieces, the saved deformation and its place in the pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
import trimesh

import nonrigid
from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.meshops import edge_distortion, flipped_faces, folded_faces, mesh_edges
from nonrigid.refine import (ArapConfig, RefinedDeformation, graph_aggregates, laplacian, pcg, refine_arap,
                             target_surface)
from nonrigid.types import load_deformation


def _grid(n: int, half: float) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid on [-half, half]^2 in the plane z = 0: (vertices, faces)."""
    u, v = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    verts = np.c_[u.ravel(), v.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]
    return verts, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _bend(flat: np.ndarray, radius: float) -> np.ndarray:
    """The plane z = 0 rolled (isometrically) onto the cylinder of ``radius`` about the line x = 0, z = radius."""
    u = flat[:, 0]
    return np.c_[radius * np.sin(u / radius), flat[:, 1], radius * (1.0 - np.cos(u / radius))]


def test_a_plane_bent_to_a_cylinder_lies_on_it_and_keeps_its_edge_lengths():
    flat, faces = _grid(41, 1.0)
    start = _bend(flat, 5.0)  # a fit that bent the plane too little: up to 6.5 cm off a 2 m sheet
    target_flat, target_faces = _grid(81, 1.3)  # the target reaches beyond the sheet: no border correspondences
    target = _bend(target_flat, 3.0)
    refined, info = refine_arap(flat, start, faces, target, target_faces)
    radial = np.abs(np.hypot(refined[:, 0], refined[:, 2] - 3.0) - 3.0)
    extent = np.linalg.norm(start.max(0) - start.min(0))
    assert radial.max() < 1e-3 * extent, radial.max()
    assert radial.mean() < 2e-4 * extent
    # rolling a sheet onto a cylinder is an isometry: the rest shape (the flat source) keeps its edge lengths
    distortion = edge_distortion(flat, refined, mesh_edges(faces))
    assert np.percentile(distortion, 50) < 0.01 and np.percentile(distortion, 99) < 0.03
    assert flipped_faces(start, refined, faces).sum() == 0 and folded_faces(flat, refined, faces).sum() == 0
    assert info["matched"] == 1.0 and info["frozen"] == 0


def _ellipsoid_distance(points: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """First-order distance to the ellipsoid sum((x / a)^2) = 1: |F| / |grad F|."""
    f = ((points / axes) ** 2).sum(1) - 1.0
    grad = np.linalg.norm(2.0 * points / axes ** 2, axis=1)
    return np.abs(f) / grad


def test_a_sphere_refined_onto_an_ellipsoid_scan():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    axes = np.array([1.08, 1.0, 0.94])
    scan = np.asarray(trimesh.creation.icosphere(subdivisions=6).vertices) * axes  # a cloud: no faces
    refined, info = refine_arap(verts, verts, faces, scan)
    dist = _ellipsoid_distance(refined, axes)
    extent = np.linalg.norm(verts.max(0) - verts.min(0))
    assert dist.mean() < 2e-4 * extent and dist.max() < 1e-3 * extent, (dist.mean(), dist.max())
    assert info["target"] == "cloud" and info["matched"] > 0.99
    assert folded_faces(verts, refined, faces).sum() == 0


def test_the_unseen_half_of_a_partial_scan_stays_where_the_fit_put_it():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    fit = verts * 1.03  # the fit left the mesh 3 % too large
    dense = np.asarray(trimesh.creation.icosphere(subdivisions=6).vertices)
    scan = dense[dense[:, 2] > 0.2]  # one view: the cap above z = 0.2
    refined, info = refine_arap(verts, fit, faces, scan)
    radius = np.linalg.norm(refined, axis=1)
    seen, unseen = verts[:, 2] > 0.35, verts[:, 2] < -0.3
    assert np.abs(radius[seen] - 1.0).max() < 2e-3  # on the scan
    moved = np.linalg.norm(refined - fit, axis=1)
    assert moved[unseen].max() < 0.005 and moved[seen].min() > 0.02  # the far side was not dragged onto the scan
    assert info["dropped"]["distance"] + info["dropped"]["angle"] + info["dropped"]["boundary"] > 0


def test_landmarks_are_held_without_folds():
    flat, faces = _grid(41, 1.0)
    target_flat, target_faces = _grid(81, 1.3)
    target = _bend(target_flat, 3.0)
    start = _bend(flat, 3.0)
    vertex = 20 * 41 + 20  # the centre; its target slides 4 cm along the surface
    goal = _bend(flat[[vertex]] + [0.04, 0.0, 0.0], 3.0)
    refined, info = refine_arap(flat, start, faces, target, target_faces, np.array([vertex]), goal)
    assert np.linalg.norm(refined[vertex] - goal[0]) < 2e-3
    assert folded_faces(flat, refined, faces).sum() == 0 and info["num_landmarks"] == 1
    # the neighbourhood followed: not a spike at one vertex
    ring = np.linalg.norm(flat - flat[vertex], axis=1) < 0.11  # the vertex and its 20 nearest
    assert (np.linalg.norm(refined - start, axis=1)[ring] > 0.01).mean() > 0.8


def test_pcg_and_the_coarse_preconditioner_solve_the_system():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    edges = mesh_edges(np.asarray(sphere.faces))
    lap = laplacian(edges, len(sphere.vertices))
    weights = np.where(np.asarray(sphere.vertices)[:, 2] > 0, 1.0, 0.01)
    matrix = (50.0 * lap + sp.diags(weights)).tocsr()
    rhs = np.random.default_rng(0).normal(size=(len(weights), 3))
    exact = spla.spsolve(matrix.tocsc(), rhs)
    diagonal = 50.0 * lap.diagonal() + weights
    plain, plain_its = pcg(matrix, rhs, np.zeros_like(rhs), diagonal, 1e-10, 5000)
    from nonrigid.refine import coarse_correction

    coarse = coarse_correction(matrix, graph_aggregates(lap, 8))
    fast, fast_its = pcg(matrix, rhs, np.zeros_like(rhs), diagonal, 1e-10, 5000, coarse)
    np.testing.assert_allclose(plain, exact, atol=1e-7)
    np.testing.assert_allclose(fast, exact, atol=1e-7)
    assert fast_its < plain_its


def test_aggregates_never_join_two_components():
    a, b = trimesh.creation.icosphere(subdivisions=2), trimesh.creation.icosphere(subdivisions=2)
    faces = np.concatenate([a.faces, b.faces + len(a.vertices)])
    lap = laplacian(mesh_edges(faces), 2 * len(a.vertices))
    labels = graph_aggregates(lap, 8)
    half = len(a.vertices)
    assert not set(labels[:half]) & set(labels[half:])
    assert 2 * half / 16 < labels.max() + 1 < 2 * half / 4


def test_target_surface_of_a_mesh_and_of_a_cloud():
    flat, faces = _grid(11, 1.0)
    mesh = target_surface(flat, faces)
    assert mesh.kind == "mesh" and len(mesh.points) == len(flat) + len(faces)
    np.testing.assert_allclose(np.abs(mesh.normals[:, 2]), 1.0)
    assert mesh.boundary[: len(flat)].sum() == 40  # the border vertices of the 11 x 11 grid
    rng = np.random.default_rng(0)
    square = np.c_[rng.uniform(-1, 1, size=(4000, 2)), 0.002 * rng.normal(size=4000)]  # a noisy scan, spacing 3 cm
    cloud = target_surface(square)
    assert cloud.kind == "cloud"
    assert np.abs(cloud.normals[:, 2]).min() > 0.95
    assert np.abs(cloud.points[:, 2]).mean() < 0.5 * np.abs(square[:, 2]).mean()  # denoised onto local planes
    margin = 1.0 - np.abs(square[:, :2]).max(1)
    # the rim flags hold a part of the outermost band and nothing inside; the test below catches the rest
    assert cloud.boundary[margin < 0.01].mean() > 0.25 and cloud.boundary[margin > 0.1].mean() < 0.002
    # a vertex beyond the edge is not matched to the rim, one above the scan is
    from nonrigid.refine import match_and_gate

    probes = np.array([[1.2, 0.0, 0.0], [0.0, 0.0, 0.05]])
    up = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    _, _, valid, _ = match_and_gate(probes, up, cloud._replace(normals=np.abs(cloud.normals)), 0.5, 60.0)
    assert valid.tolist() == [False, True]


def test_bad_refine_options_are_input_errors():
    with pytest.raises(InputError, match="rest: expected warped or source"):
        ArapConfig(rest="elsewhere")
    with pytest.raises(InputError, match="schedule"):
        ArapConfig(schedule=[])
    from nonrigid.pipeline import Pipeline, resolve_config

    with pytest.raises(InputError, match="unknown option"):
        Pipeline(resolve_config(overrides=["refine.stiffness=3"], matcher="none"))
    with pytest.raises(InputError, match="--refine: unknown refiner 'nricp2'"):
        Pipeline(resolve_config(refine="nricp2", matcher="none"))


# ------------------------------------------------------------------------------------------------ pipeline

FAST = {"backend": "identity", "matcher": "none", "pruner": "none", "rigid_init__method": "none"}


@pytest.fixture
def sphere_pair():
    src = trimesh.creation.icosphere(subdivisions=3)
    tgt = trimesh.creation.icosphere(subdivisions=3)
    tgt.vertices = np.asarray(tgt.vertices) * [1.06, 1.0, 0.95]
    return src, tgt


def test_the_pipeline_refines_a_mesh_and_warp_reproduces_it(tmp_path, sphere_pair):
    src, tgt = sphere_pair
    reg = nonrigid.register(src, tgt, **FAST)
    assert reg.diagnostics["refine"]["name"] == "arap" and reg.timings["refine"] > 0
    quality = reg.diagnostics["mesh_quality"]
    assert quality["surface_distance"]["to"] == "surface" and quality["surface_distance"]["mean"] < 2e-3
    assert reg.metrics["mesh_quality"] == quality  # same topology: index ground truth, so metrics exist
    assert reg.metrics["EPE"] < 0.01  # the identity back-end alone leaves 0.03
    warped = reg.warp(np.asarray(src.vertices, dtype=np.float32))
    np.testing.assert_allclose(warped, reg.warped_source, atol=1e-6)
    written = reg.save(tmp_path / "out", preview=False)
    report = json.loads(open(written["report"]).read())
    assert report["diagnostics"]["mesh_quality"]["num_faces"] == len(src.faces)
    assert "refine" in report["timings_s"] and report["diagnostics"]["refine"]["name"] == "arap"
    metrics = json.loads(open(written["metrics"]).read())
    assert metrics["mesh_quality"]["flipped_faces"] == 0
    loaded = load_deformation(written["deformation"])
    assert isinstance(loaded, RefinedDeformation)
    with torch.no_grad():
        again = loaded.warp(torch.as_tensor(np.asarray(src.vertices), dtype=torch.float32)).numpy()
    np.testing.assert_allclose(again, reg.warped_source, atol=1e-6)
    # points off the vertices get the offsets of the nearest vertices: close to the refined surface
    mid = np.asarray(src.vertices)[src.faces].mean(1).astype(np.float32)
    with torch.no_grad():
        moved = loaded.warp(torch.as_tensor(mid)).numpy()
    from nonrigid.meshops import surface_distance

    assert surface_distance(moved, np.asarray(tgt.vertices), np.asarray(tgt.faces)).mean() < 0.01


def test_refine_none_and_clouds_keep_the_back_ends_result(sphere_pair):
    src, tgt = sphere_pair
    plain = nonrigid.register(src, tgt, refine="none", **FAST)
    np.testing.assert_array_equal(plain.flow, 0.0)
    assert plain.diagnostics["refine"] == {"name": "none"} and "refine" not in plain.timings
    assert plain.diagnostics["mesh_quality"]["surface_distance"]["mean"] > 0.005
    cloud = nonrigid.register(np.asarray(src.vertices), np.asarray(tgt.vertices), **FAST)  # auto: none
    assert cloud.diagnostics["refine"] == {"name": "none"} and "mesh_quality" not in cloud.diagnostics
    with pytest.warns(UserWarning, match="refine arap: skipped"):
        forced = nonrigid.register(np.asarray(src.vertices), np.asarray(tgt.vertices), refine="arap", **FAST)
    np.testing.assert_array_equal(forced.flow, 0.0)


def test_run_refine_flag_and_options(tmp_path, sphere_pair):
    src, tgt = sphere_pair
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    src.export(a)
    tgt.export(b)
    out = tmp_path / "run"
    code = main(["run", "--source", str(a), "--target", str(b), "--matcher", "none", "--backend", "identity",
                 "--refine", "arap", "--set", "refine.iterations=2", "--set", "rigid_init.method=none",
                 "--no-preview", "--quiet", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["refine"] == {"name": "arap", "iterations": 2}
    assert all(step["iterations"] <= 2 for step in report["diagnostics"]["refine"]["steps"])
    code = main(["run", "--source", str(a), "--target", str(b), "--matcher", "none", "--refine", "bogus",
                 "--quiet", "--out", str(tmp_path / "bad")])
    assert code == 2


def test_refined_deformation_in_millimetres_saves_loads_and_reproduces(tmp_path, sphere_pair):
    src, tgt = sphere_pair
    src_mm, tgt_mm = src.copy(), tgt.copy()
    src_mm.vertices = np.asarray(src.vertices) * 1000.0
    tgt_mm.vertices = np.asarray(tgt.vertices) * 1000.0
    reg = nonrigid.register(src_mm, tgt_mm, units="mm", **FAST)
    metres = nonrigid.register(src, tgt, **FAST)
    np.testing.assert_allclose(reg.warped_source / 1000.0, metres.warped_source, atol=1e-5)  # the same refinement
    assert reg.diagnostics["mesh_quality"]["surface_distance"]["mean"] == pytest.approx(
        metres.diagnostics["mesh_quality"]["surface_distance"]["mean"], rel=1e-3)  # in metres both
    written = reg.save(tmp_path / "mm", preview=False)
    src_mm.export(tmp_path / "source_mm.ply")
    code = main(["warp", "--deformation", written["deformation"], "--input", str(tmp_path / "source_mm.ply"),
                 "--output", str(tmp_path / "again.ply"), "--quiet"])
    assert code == 0  # nonrigid warp of the source gives the refined mesh
    again = np.asarray(trimesh.load(tmp_path / "again.ply", process=False).vertices)
    np.testing.assert_allclose(again, reg.warped_source, atol=1e-3)  # within a micrometre, in millimetres


def test_a_large_sphere_is_refined_through_a_proxy_onto_the_ellipsoid():
    """refine_mesh above max_vertices: the proxy's offsets reach every vertex, which then lies near the surface."""
    from nonrigid.refine import refine_mesh

    sphere = trimesh.creation.icosphere(subdivisions=5)  # 10 242 vertices
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    axes = np.array([1.08, 1.0, 0.94])
    scan = trimesh.Trimesh(np.asarray(trimesh.creation.icosphere(subdivisions=6).vertices) * axes,
                           trimesh.creation.icosphere(subdivisions=6).faces, process=False)
    cfg = ArapConfig(max_vertices=2000)
    refined, info = refine_mesh(verts, verts, faces, np.asarray(scan.vertices), np.asarray(scan.faces), cfg=cfg)
    assert info["proxy"]["of_vertices"] == len(verts) and 500 < info["proxy"]["vertices"] <= 2000
    assert info["num_vertices"] == info["proxy"]["vertices"]
    before, after = _ellipsoid_distance(verts, axes), _ellipsoid_distance(refined, axes)
    extent = np.linalg.norm(verts.max(0) - verts.min(0))
    # every vertex moved by the interpolated offsets: 10x nearer than the start, within 2e-3 of the extent
    assert after.mean() < 0.1 * before.mean() and after.mean() < 2e-3 * extent, (before.mean(), after.mean())
    from nonrigid.meshops import folded_faces

    assert folded_faces(verts, refined, faces).sum() == 0  # the blended offsets fold no triangle
    # at or below the bound it is refine_arap itself
    exact, exact_info = refine_mesh(verts, verts, faces, np.asarray(scan.vertices), np.asarray(scan.faces),
                                    cfg=ArapConfig(max_vertices=len(verts)))
    assert "proxy" not in exact_info


def test_a_proxy_landmark_moves_its_own_vertex():
    from nonrigid.refine import refine_mesh

    sphere = trimesh.creation.icosphere(subdivisions=5)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    target = verts * 1.05
    vertex = int(np.argmax(verts[:, 2]))
    goal = target[vertex] + [0.03, 0.0, 0.0]
    refined, _ = refine_mesh(verts, verts, faces, target, faces, np.array([vertex]), goal[None],
                             cfg=ArapConfig(max_vertices=1500))
    assert np.linalg.norm(refined[vertex] - goal) < 0.5 * np.linalg.norm(verts[vertex] - goal)


def test_a_target_subset_keeps_the_whole_meshes_normals_and_border():
    """target_surface(max_points): the chosen vertices' normals and border flags are those of the whole mesh."""
    from nonrigid.meshops import boundary_vertices, vertex_normals

    verts, faces = _grid(30, 1.0)
    verts = verts + np.c_[np.zeros((len(verts), 2)), 0.1 * np.sin(3 * verts[:, 0])]
    full_normals, full_border = vertex_normals(verts, faces), boundary_vertices(faces, len(verts))
    sub = target_surface(verts, faces, max_points=300)
    assert sub.kind == "mesh" and len(sub.points) == 300
    index = {tuple(p): i for i, p in enumerate(verts)}
    rows = np.array([index[tuple(p)] for p in sub.points])  # vertices only: no centroids in a subset
    np.testing.assert_allclose(sub.normals, full_normals[rows], atol=1e-12)
    assert np.array_equal(sub.boundary, full_border[rows])
    assert len(target_surface(verts, faces).points) > len(verts)  # without a bound: vertices and centroids
    cloud = target_surface(verts, max_points=200)
    assert cloud.kind == "cloud" and len(cloud.points) == 200
