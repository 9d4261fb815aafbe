"""Mesh geometry and the mesh-quality report against closed-form values."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nonrigid.meshops import (boundary_vertices, closest_point_on_triangles, edge_distortion, flipped_faces,
                              folded_faces, mesh_edges, mesh_quality, surface_distance, vertex_areas, vertex_normals)


def _cube():
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def test_cube_scaled_by_two_has_edge_distortion_exactly_one():
    verts, faces = _cube()
    report = mesh_quality(verts, 2.0 * verts, faces, 2.0 * verts, faces)
    assert report["edge_distortion"] == {"p50": 1.0, "p90": 1.0, "p99": 1.0}
    assert report["surface_distance"]["max"] == 0.0 and report["surface_distance"]["to"] == "surface"
    assert report["flipped_faces"] == 0 and report["folded_faces"] == 0 and report["num_faces"] == 12
    assert report["landmark_error"] is None and report["num_landmarks"] == 0


def test_one_flipped_face_is_counted_once():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    warped = verts.copy()
    warped[3] = [-0.5, -0.5, 0.0]  # vertex 3 crosses edge 1-2: the second triangle turns over
    flipped = flipped_faces(verts, warped, faces)
    assert flipped.tolist() == [False, True]
    assert mesh_quality(verts, warped, faces, verts, faces)["flipped_faces"] == 1


def test_folds_in_a_flat_grid_are_the_triangles_of_negative_signed_area():
    n = 7
    x, y = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    verts = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    warped = verts.copy()
    warped[idx[3, 3]] += [1.6, 0.9, 0.0]  # the centre vertex pushed across its neighbours
    e1, e2 = warped[faces[:, 1]] - warped[faces[:, 0]], warped[faces[:, 2]] - warped[faces[:, 0]]
    negative = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0  # closed form: signed area in the plane
    assert 0 < negative.sum() < 6
    assert flipped_faces(verts, warped, faces).tolist() == negative.tolist()
    assert folded_faces(verts, warped, faces).tolist() == negative.tolist()
    report = mesh_quality(verts, warped, faces, verts, faces)
    assert report["flipped_faces"] == report["folded_faces"] == int(negative.sum())


def test_a_turn_of_the_whole_mesh_is_no_flip():
    verts, faces = _cube()
    turn = trimesh.transformations.rotation_matrix(np.pi, [0, 1, 0])[:3, :3]  # 180 degrees
    turned = verts @ turn.T
    # the plain definition counts the pose: the x and z sides turn their normals round, the y sides do not
    assert flipped_faces(verts, turned, faces).sum() == 8
    assert flipped_faces(verts, turned, faces, remove_rotation=True).sum() == 0
    assert folded_faces(verts, turned, faces).sum() == 0
    assert mesh_quality(verts, turned, faces, turned, faces)["flipped_faces"] == 0


def test_edge_distortion_of_a_stretch():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    stretched = verts * np.array([1.5, 1.0, 1.0])  # x edge 1.5 long, y edge unchanged, diagonal sqrt(3.25)
    values = np.sort(edge_distortion(verts, stretched, mesh_edges(np.array([[0, 1, 2]]))))
    np.testing.assert_allclose(values, np.sort([0.5, 0.0, np.sqrt(3.25) / np.sqrt(2.0) - 1.0]))


def test_surface_distance_to_a_mesh_and_to_points():
    verts, faces = _cube()  # the cube [-0.5, 0.5]^3
    points = np.array([[0.0, 0.0, 0.8], [0.1, 0.2, 0.5], [0.9, 0.9, 0.0], [0.0, 0.0, 0.0]])
    expected = [0.3, 0.0, np.hypot(0.4, 0.4), 0.5]
    np.testing.assert_allclose(surface_distance(points, verts, faces), expected, atol=1e-12)
    # to points: the nearest corner
    corner = np.array([[0.5, 0.5, 0.5]])
    np.testing.assert_allclose(surface_distance(corner + [0, 0, 0.25], verts), [0.25])


def test_closest_point_on_triangles_against_a_dense_sampling():
    rng = np.random.default_rng(0)
    a, b, c, p = (rng.normal(size=(200, 3)) for _ in range(4))
    closest = closest_point_on_triangles(p, a, b, c)
    dist = np.linalg.norm(closest - p, axis=1)
    u, v = np.meshgrid(np.linspace(0, 1, 120), np.linspace(0, 1, 120))
    inside = (u + v) <= 1
    u, v = u[inside], v[inside]
    for i in range(len(p)):
        samples = a[i] + np.outer(u, b[i] - a[i]) + np.outer(v, c[i] - a[i])
        sampled = np.linalg.norm(samples - p[i], axis=1).min()
        assert dist[i] <= sampled + 1e-12  # never farther than a point of the triangle
        assert sampled - dist[i] < 0.05  # and on the triangle (within the sampling's resolution)


def test_landmark_error_and_normals_areas_boundary():
    verts, faces = _cube()
    warped = verts + np.array([0.0, 0.0, 0.1])
    report = mesh_quality(verts, warped, faces, verts, faces, np.array([0, 1]), verts[[0, 1]])
    assert report["landmark_error"] == pytest.approx(0.1) and report["num_landmarks"] == 2
    assert vertex_areas(verts, faces).sum() == pytest.approx(6.0)
    normals = vertex_normals(verts, faces)
    np.testing.assert_allclose(np.einsum("ij,ij->i", normals, verts) > 0, True)  # outward
    assert not boundary_vertices(faces, len(verts)).any()
    open_faces = faces[2:]  # one side removed: its four corners are the border
    assert boundary_vertices(open_faces, len(verts)).sum() == 4


def _bumpy_sphere(subdivisions: int = 3):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    verts = np.asarray(sphere.vertices) * (1.0 + 0.1 * np.sin(5 * np.asarray(sphere.vertices)[:, :1]))
    return verts, np.asarray(sphere.faces, dtype=np.int64)


def test_surface_distance_equals_brute_force_over_every_triangle():
    verts, faces = _bumpy_sphere()
    rng = np.random.default_rng(0)
    points = verts[rng.choice(len(verts), 200)] + rng.normal(scale=0.05, size=(200, 3))
    brute = np.array([np.linalg.norm(closest_point_on_triangles(np.repeat(p[None], len(faces), 0), verts[faces[:, 0]],
                                                               verts[faces[:, 1]], verts[faces[:, 2]]) - p,
                                     axis=1).min() for p in points])
    np.testing.assert_allclose(surface_distance(points, verts, faces), brute, atol=1e-12)


def test_unique_edges_and_rotations_against_slow_twins(monkeypatch):
    import torch

    import nonrigid.meshops as meshops

    verts, faces = _bumpy_sphere()
    pairs = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(pairs, axis=0, return_counts=True)
    edges, got_counts = meshops._unique_edges(faces)
    assert np.array_equal(edges, unique) and np.array_equal(got_counts, counts)
    # one-ring rotations: the sparse incidence sum against a per-vertex loop, then the closest rotation by SVD
    rng = np.random.default_rng(1)
    warped = verts + rng.normal(scale=0.02, size=verts.shape)
    weights = rng.uniform(0.5, 2.0, len(edges))
    got = meshops.one_ring_rotations(verts, warped, edges, weights)
    for v in range(0, len(verts), 37):
        cov = np.zeros((3, 3))
        for (i, j), w in zip(edges, weights):
            if v in (i, j):
                cov += w * np.outer(warped[i] - warped[j], verts[i] - verts[j])
        u, _, vt = np.linalg.svd(cov)
        rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
        np.testing.assert_allclose(got[v], rot, atol=1e-10)
    # the threaded batch equals the single call
    mats = rng.normal(size=(1000, 3, 3))
    single = meshops.closest_rotations(mats)
    monkeypatch.setattr(meshops, "ROTATION_CHUNK", 64)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    np.testing.assert_array_equal(meshops.closest_rotations(mats), single)
    assert np.allclose(np.linalg.det(single), 1.0)


def test_cluster_mesh_keeps_orientation_and_the_two_sides_of_a_thin_sheet():
    from nonrigid.meshops import cluster_mesh, face_normals

    verts, faces = _bumpy_sphere(4)
    labels, proxy_faces = cluster_mesh(verts, faces, 600)
    count = labels.max() + 1
    assert count <= 600 and set(np.unique(labels)) == set(range(count))
    assert (proxy_faces[:, 0] != proxy_faces[:, 1]).all() and (proxy_faces[:, 1] != proxy_faces[:, 2]).all()
    centres = np.stack([np.bincount(labels, weights=verts[:, a]) for a in range(3)], 1) / np.bincount(labels)[:, None]
    normals = face_normals(centres, proxy_faces)
    outward = np.einsum("ij,ij->i", normals, centres[proxy_faces].mean(1))
    assert (outward > 0).mean() > 0.97  # the proxy of a sphere faces outwards like the sphere
    # a sheet 1 mm thick (two parallel grids, opposite normals): no cluster holds vertices of both sides
    n = 20
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    top = np.c_[u.ravel(), v.ravel(), np.full(n * n, 0.001)]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    sheet = np.concatenate([top, top * [1, 1, 0]])
    sheet_faces = np.concatenate([tri, tri[:, ::-1] + n * n])  # the bottom faces down
    labels, _ = cluster_mesh(sheet, sheet_faces, 100)
    assert not set(labels[: n * n]) & set(labels[n * n:])


def test_cluster_means_against_a_loop():
    from nonrigid.meshops import cluster_means

    rng = np.random.default_rng(3)
    labels = rng.permutation(np.arange(50) % 7)
    values = rng.normal(size=(50, 3))
    want = np.stack([values[labels == k].mean(axis=0) for k in range(7)])
    np.testing.assert_allclose(cluster_means(labels, values), want, atol=1e-12)
    np.testing.assert_allclose(cluster_means(labels, values[:, 0]), want[:, 0], atol=1e-12)


def test_proxy_mesh_is_the_first_clustering_within_the_tolerance():
    """proxy_mesh: the deviation it reports is the mean vertex-to-proxy surface distance over the diagonal; a proxy
    within the tolerance at the first (quarter) try is kept, else it grows until it is within it, and a tolerance
    no proxy reaches ends at max_vertices."""
    from nonrigid.meshops import PROXY_SAMPLE, cluster_means, cluster_mesh, proxy_mesh

    box = trimesh.creation.box(extents=(1.0, 0.6, 0.3))
    for _ in range(4):  # 1 538 vertices
        box = box.subdivide()
    verts, faces = np.asarray(box.vertices), np.asarray(box.faces)
    assert len(verts) < PROXY_SAMPLE
    labels, proxy_faces, info = proxy_mesh(verts, faces, 1200, tolerance=1e-2)
    assert [t["asked"] for t in info["tries"]] == [300] and info["deviation"] <= 1e-2
    again_labels, again_faces = cluster_mesh(verts, faces, 300)
    np.testing.assert_array_equal(labels, again_labels)
    diagonal = np.linalg.norm(verts.max(0) - verts.min(0))
    direct = surface_distance(verts, cluster_means(labels, verts), again_faces).mean() / diagonal
    assert info["deviation"] == pytest.approx(direct, rel=1e-12)  # every vertex is measured below PROXY_SAMPLE

    sphere = trimesh.creation.icosphere(subdivisions=5)  # 10 242 vertices
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    _, _, coarse = proxy_mesh(verts, faces, 8000, tolerance=1.0)
    assert len(coarse["tries"]) == 1 and coarse["tries"][0]["asked"] == 2000
    _, _, fine = proxy_mesh(verts, faces, 8000, tolerance=0.3 * coarse["deviation"])
    assert len(fine["tries"]) >= 2 and fine["deviation"] <= 0.3 * coarse["deviation"]
    assert all(a["asked"] < b["asked"] for a, b in zip(fine["tries"], fine["tries"][1:]))
    _, _, capped = proxy_mesh(verts, faces, 3000, tolerance=1e-9)
    assert capped["tries"][-1]["asked"] == 3000 and capped["deviation"] > 1e-9
    _, _, direct_cap = proxy_mesh(verts, faces, 3000, tolerance=0.0)
    assert [t["asked"] for t in direct_cap["tries"]] == [3000]


def test_jacobi_closest_rotations_against_the_svd_on_hard_cases():
    """The elementwise Jacobi path against LAPACK's SVD: generic, flat (rank 2), nearly flat, rank 1 and zero
    (the SVD fallback), reflections, and scales from 1e-8 to 1e8; every result a proper rotation."""
    from nonrigid.meshops import _closest_rotations, _closest_rotations_svd

    rng = np.random.default_rng(5)
    generic = rng.normal(size=(500, 3, 3))
    flat = rng.normal(size=(100, 3, 3))
    flat[:, 2, :] = 0.0  # a planar one-ring: no third direction
    nearly = rng.normal(size=(100, 3, 3)) * np.array([1.0, 1.0, 1e-9])
    rank1 = np.einsum("ni,nj->nij", rng.normal(size=(20, 3)), rng.normal(size=(20, 3)))
    orthogonal = np.linalg.qr(rng.normal(size=(50, 3, 3)))[0]  # half of them reflections
    scaled = rng.normal(size=(100, 3, 3)) * np.repeat([1e-8, 1e8], 50)[:, None, None]
    mats = np.concatenate([generic, flat, nearly, rank1, np.zeros((2, 3, 3)), orthogonal, scaled])
    got, want = _closest_rotations(mats), _closest_rotations_svd(mats)
    # where σ2 ≈ σ3 the closest rotation is ill-conditioned; compare the objective tr(Rᵀ M) there too
    np.testing.assert_allclose(np.einsum("nij,nij->n", got, mats), np.einsum("nij,nij->n", want, mats),
                               rtol=1e-10, atol=1e-300)
    sv = np.linalg.svd(mats, compute_uv=False)
    separated = (sv[:, 1] - sv[:, 2]) > 1e-3 * sv[:, 0]
    np.testing.assert_allclose(got[separated], want[separated], atol=1e-9)
    np.testing.assert_allclose(np.einsum("nki,nkj->nij", got, got), np.broadcast_to(np.eye(3), got.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-12)
