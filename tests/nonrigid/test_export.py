"""Writers of nonrigid.export: round trips per format, order preservation, atomicity, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from nonrigid.errors import InputError
from nonrigid.export import write_correspondences, write_flow, write_geometry
from nonrigid.pointfiles import read_pcd
from nonrigid.types import Correspondences, MeshData

F32 = dict(rtol=0, atol=2e-6)  # what a float32 round trip of coordinates of size ~3 allows


def _load(path: Path):
    """trimesh.load without processing; a one-geometry Scene (glb) becomes its geometry."""
    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.geometry.values())
        assert len(geoms) == 1, f"{path}: {len(geoms)} geometries"
        loaded = geoms[0]
    return loaded


def _assert_close(got, want, what, **tol):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    diff = np.abs(got - want)
    if diff.size and not np.allclose(got, want, **tol):
        where = np.unravel_index(np.argmax(diff), diff.shape)
        raise AssertionError(f"{what}: largest difference {diff.max():.3g} at {where}")


@pytest.fixture()
def uv_mesh():
    """A shuffled icosphere (42 + 1 vertices) with made-up UVs and a seam vertex.

    The vertex order is a random permutation (so an exporter that sorts is caught), and the last
    vertex duplicates vertex 0's position with another UV (so one that merges is caught).
    """
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=1)
    perm = rng.permutation(len(sphere.vertices))
    verts = np.asarray(sphere.vertices)[perm]
    faces = np.argsort(perm)[np.asarray(sphere.faces)]
    seam = len(verts)
    verts = np.vstack([verts, verts[:1]])
    face_of_0 = int(np.nonzero((faces == 0).any(axis=1))[0][0])
    faces[face_of_0][faces[face_of_0] == 0] = seam
    uv = rng.random((len(verts), 2))
    # Stored normals are deliberately wrong: the writers must recompute them.
    normals = np.tile([1.0, 0.0, 0.0], (len(verts), 1))
    warp = lambda v: 2.0 * v + np.array([0.5, -1.0, 3.0])  # noqa: E731 - a sphere stays a sphere
    return verts, faces.astype(np.int64), uv, normals, warp


def _radial_normals_ok(verts, normals, centre):
    radial = (verts - centre) / np.linalg.norm(verts - centre, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    cos = np.sum(radial * normals, axis=1)
    # On an icosphere the vertex normal is within ~20 degrees of the radial direction whichever
    # weighting is used; the stored (1, 0, 0) normals would give cos down to -1.
    assert cos.min() > 0.9, f"normal deviates from radial: min cos {cos.min():.3f} at vertex {cos.argmin()}"


@pytest.mark.parametrize("ext", [".ply", ".obj", ".glb"])
def test_mesh_round_trip_keeps_vertex_order_faces_and_uv(tmp_path, uv_mesh, ext):
    verts, faces, uv, normals, warp = uv_mesh
    warped = warp(verts)
    out = write_geometry(tmp_path / f"warped{ext}", warped, MeshData(faces=faces, uv=uv, vertex_normals=normals))
    assert out == tmp_path / f"warped{ext}"
    back = _load(out)
    _assert_close(back.vertices, warped, f"{ext} vertices", **F32)
    assert np.array_equal(back.faces, faces), f"{ext}: faces changed"
    _assert_close(back.visual.uv, uv, f"{ext} uv", rtol=0, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"warped{ext}"], "side or temporary files left"


def test_ply_is_binary_with_recomputed_normals(tmp_path, uv_mesh):
    verts, faces, uv, normals, warp = uv_mesh
    out = write_geometry(tmp_path / "m.ply", warp(verts), MeshData(faces=faces, uv=uv, vertex_normals=normals))
    header = out.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian" in header and "element face 80" in header
    raw = _load(out).metadata["_ply_raw"]["vertex"]["data"]
    written = np.stack([raw["nx"], raw["ny"], raw["nz"]], axis=1).astype(np.float64)
    _radial_normals_ok(warp(verts), written, centre=warp(np.zeros(3)))


def test_obj_normals_recomputed_and_indices_shared(tmp_path, uv_mesh):
    verts, faces, uv, normals, warp = uv_mesh
    out = write_geometry(tmp_path / "m.obj", warp(verts), MeshData(faces=faces, uv=uv, vertex_normals=normals))
    lines = out.read_text().splitlines()
    vn = np.array([[float(x) for x in ln.split()[1:]] for ln in lines if ln.startswith("vn ")])
    _radial_normals_ok(warp(verts), vn, centre=warp(np.zeros(3)))
    assert sum(ln.startswith("vt ") for ln in lines) == len(verts)
    first_face = next(ln for ln in lines if ln.startswith("f "))
    a, b, c = (corner.split("/") for corner in first_face.split()[1:])
    assert a[0] == a[1] == a[2] and b[0] == b[1] == b[2] and c[0] == c[1] == c[2], first_face
    assert [int(x[0]) - 1 for x in (a, b, c)] == faces[0].tolist()


def test_obj_without_uv_and_off_keep_order(tmp_path, uv_mesh):
    verts, faces, _, _, warp = uv_mesh
    for ext in (".obj", ".off"):
        out = write_geometry(tmp_path / f"m{ext}", warp(verts), MeshData(faces=faces))
        back = _load(out)
        _assert_close(back.vertices, warp(verts), f"{ext} vertices", **F32)
        assert np.array_equal(back.faces, faces), f"{ext}: faces changed"


def test_stl_keeps_triangles_but_not_vertex_order(tmp_path, uv_mesh):
    verts, faces, uv, _, warp = uv_mesh
    out = write_geometry(tmp_path / "m.stl", warp(verts), MeshData(faces=faces, uv=uv))
    back = _load(out)
    # Documented loss: a triangle soup, three corners per face, no shared vertices, no UVs.
    assert back.vertices.shape == (3 * len(faces), 3)
    _assert_close(back.vertices[back.faces], warp(verts)[faces], "stl triangles", **F32)


def test_vertex_colours_survive_ply(tmp_path, uv_mesh):
    verts, faces, _, _, warp = uv_mesh
    colors = np.random.default_rng(1).integers(0, 256, (len(verts), 4), dtype=np.uint8)
    colors[:, 3] = 255
    source = trimesh.Trimesh(verts, faces, vertex_colors=colors, process=False)
    out = write_geometry(tmp_path / "c.ply", warp(verts), MeshData(faces=faces, trimesh=source))
    assert np.array_equal(_load(out).visual.vertex_colors, colors)


def test_obj_texture_image_written_beside_it(tmp_path, uv_mesh):
    from PIL import Image

    verts, faces, uv, _, warp = uv_mesh
    pixels = np.random.default_rng(2).integers(0, 256, (8, 16, 3), dtype=np.uint8)
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(pixels))
    source = trimesh.Trimesh(
        verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False
    )
    out = write_geometry(tmp_path / "tex.obj", warp(verts), MeshData(faces=faces, uv=uv, trimesh=source))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tex.mtl", "tex.obj", "tex_texture.png"]
    back = _load(out)
    assert np.array_equal(np.asarray(back.visual.material.image.convert("RGB")), pixels)
    assert np.array_equal(back.faces, faces)


def test_uniform_placeholder_texture_writes_no_side_files(tmp_path, uv_mesh):
    verts, faces, uv, _, _ = uv_mesh
    # trimesh's own placeholder for a mesh with UVs and no image (as when loading a PLY with s, t).
    source = trimesh.Trimesh(verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
    write_geometry(tmp_path / "plain.obj", verts, MeshData(faces=faces, uv=uv, trimesh=source))
    assert [p.name for p in tmp_path.iterdir()] == ["plain.obj"]


@pytest.mark.parametrize("ext", [".ply", ".obj", ".glb", ".xyz", ".pcd", ".npy"])
def test_point_round_trip(tmp_path, ext):
    points = np.random.default_rng(3).normal(size=(200, 3)) * 0.3 + 1.0
    out = write_geometry(tmp_path / f"p{ext}", points, None)
    if ext == ".npy":
        back = np.load(out)
        assert back.dtype == np.float32
    elif ext == ".xyz":
        back = np.loadtxt(out)
    elif ext == ".pcd":
        back = read_pcd(out)
    else:
        loaded = _load(out)
        assert isinstance(loaded, trimesh.PointCloud), type(loaded)
        back = loaded.vertices
    _assert_close(back, points, f"{ext} points", **F32)
    if ext == ".ply":
        header = out.read_bytes().split(b"end_header")[0].decode()
        assert "binary_little_endian" in header and "element face" not in header


def test_mesh_to_points_format_keeps_vertices_only(tmp_path, uv_mesh):
    verts, faces, uv, _, _ = uv_mesh
    out = write_geometry(tmp_path / "v.npy", torch.tensor(verts, requires_grad=True), MeshData(faces=faces, uv=uv))
    _assert_close(np.load(out), verts, "npy vertices", **F32)


def test_real_textured_mesh_round_trip(tmp_path, testdata):
    source = trimesh.load(testdata / "ndp_shape_transfer" / "AlienSoldier.ply", process=False)
    uv = np.asarray(source.visual.uv)
    assert uv.shape == (len(source.vertices), 2)
    mesh = MeshData(faces=np.asarray(source.faces, np.int64), uv=uv, trimesh=source)
    warped = np.asarray(source.vertices) * 1.05 + np.array([0.1, 0.0, -0.2])
    for ext in (".ply", ".obj"):
        back = _load(write_geometry(tmp_path / f"alien{ext}", warped, mesh))
        _assert_close(back.vertices, warped, f"{ext} vertices", **F32)
        assert np.array_equal(back.faces, mesh.faces), f"{ext}: faces changed"
        _assert_close(back.visual.uv, uv, f"{ext} uv", rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("name", ["out.abc", "out", "out.ply.gz"])
def test_unknown_extension_is_input_error(tmp_path, name):
    with pytest.raises(InputError, match="unsupported output extension") as info:
        write_geometry(tmp_path / name, np.zeros((4, 3)), None)
    assert info.value.path == str(tmp_path / name)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("ext", [".off", ".stl"])
def test_mesh_only_formats_refuse_points(tmp_path, ext):
    with pytest.raises(InputError, match="meshes only"):
        write_geometry(tmp_path / f"p{ext}", np.zeros((4, 3)), None)
    assert list(tmp_path.iterdir()) == []


def test_bad_shapes_are_value_errors(tmp_path, uv_mesh):
    verts, faces, uv, _, _ = uv_mesh
    with pytest.raises(ValueError, match=r"vertices must be \(N, 3\), got \(5, 2\)"):
        write_geometry(tmp_path / "a.ply", np.zeros((5, 2)), None)
    with pytest.raises(ValueError, match="mesh.faces index vertices"):
        write_geometry(tmp_path / "a.ply", verts[:10], MeshData(faces=faces))
    with pytest.raises(ValueError, match=r"mesh.uv must be \(V, 2\)"):
        write_geometry(tmp_path / "a.ply", verts, MeshData(faces=faces, uv=uv[:-1]))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------- atomicity


def _fail_after_partial_write():
    """A fake writer (destination first, like np.savetxt) that writes garbage there, then fails."""

    def fake(*args, **kwargs):
        dest = args[0]
        if hasattr(dest, "write"):
            dest.write("half a file")
        else:
            Path(dest).write_text("half a file")
        raise OSError("disk full (simulated)")

    return fake


def test_failed_writers_leave_existing_file_untouched(tmp_path, monkeypatch, uv_mesh):
    from trimesh.exchange import ply

    from nonrigid import export

    verts, faces, uv, _, _ = uv_mesh
    originals = {}
    for name in ("m.ply", "p.xyz", "p.pcd", "m.obj"):
        (tmp_path / name).write_text(f"previous {name}")
        originals[name] = f"previous {name}"

    def broken_ply(*args, **kwargs):
        raise OSError("exporter crashed (simulated)")

    monkeypatch.setattr(ply, "export_ply", broken_ply)
    with pytest.raises(OSError, match="simulated"):
        write_geometry(tmp_path / "m.ply", verts, MeshData(faces=faces, uv=uv))

    monkeypatch.setattr(np, "savetxt", _fail_after_partial_write())
    with pytest.raises(OSError, match="simulated"):
        write_geometry(tmp_path / "p.xyz", verts, None)
    with pytest.raises(OSError, match="simulated"):
        write_geometry(tmp_path / "m.obj", verts, MeshData(faces=faces, uv=uv))

    def broken_pcd(path, points):
        Path(path).write_text("junk")
        raise OSError("pcd writer crashed (simulated)")

    monkeypatch.setattr(export, "write_pcd", broken_pcd)
    with pytest.raises(OSError, match="simulated"):
        write_geometry(tmp_path / "p.pcd", verts, None)

    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == originals, "a file was damaged or left behind"


def test_failed_writer_leaves_no_new_file(tmp_path, monkeypatch):
    def broken_save(*args, **kwargs):
        args[0].write(b"\x93NUMPY partial")
        raise OSError("simulated")

    monkeypatch.setattr(np, "save", broken_save)
    with pytest.raises(OSError):
        write_flow(tmp_path / "flow.npy", np.zeros((3, 3)))
    with pytest.raises(OSError):
        write_geometry(tmp_path / "p.npy", np.zeros((3, 3)), None)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------- flow, correspondences


def test_write_flow_round_trip(tmp_path):
    flow = torch.randn(17, 3, dtype=torch.float64)
    out = write_flow(tmp_path / "sub" / "flow.npy", flow)
    back = np.load(out)
    assert back.dtype == np.float32 and back.shape == (17, 3)
    np.testing.assert_allclose(back, flow.numpy(), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match=r"flow must be \(N, 3\), got \(17,\)"):
        write_flow(tmp_path / "f.npy", np.zeros(17))
    with pytest.raises(InputError, match="expected .npy"):
        write_flow(tmp_path / "f.txt", np.zeros((2, 3)))


def _corr(k: int, **meta) -> Correspondences:
    gen = torch.Generator().manual_seed(k)
    return Correspondences(
        src_idx=torch.randint(0, 100, (k,), generator=gen),
        tgt_idx=torch.randint(0, 90, (k,), generator=gen),
        src_points=torch.randn(k, 3, generator=gen),
        tgt_points=torch.randn(k, 3, generator=gen),
        confidence=torch.rand(k, generator=gen),
        meta=meta,
    )


def test_write_correspondences_lepard_layout(tmp_path):
    ir_mask = np.array([True, False, True, True, False])
    corr = _corr(5, matcher="diffpcr", threshold=0.2, ir_mask=ir_mask, steps=[10, 5])
    out = write_correspondences(tmp_path / "correspondences.npz", corr, pair="bear/cam1_0000_cam2_0010", seed=7)
    with np.load(out, allow_pickle=False) as data:
        assert data["src_pcd"].shape == (1, 5, 3) and data["src_pcd"].dtype == np.float32
        assert data["tgt_pcd"].shape == (1, 5, 3)
        assert data["match"].dtype == np.int64
        assert data["match"].tolist() == [[0, k, k] for k in range(5)]
        # The Lepard landmark recipe gives back the correspondence points.
        np.testing.assert_allclose(data["src_pcd"][0][data["match"][:, 1]], corr.src_points.numpy())
        np.testing.assert_allclose(data["tgt_pcd"][0][data["match"][:, 2]], corr.tgt_points.numpy())
        np.testing.assert_allclose(data["conf"], corr.confidence.numpy())
        assert data["src_idx"].tolist() == corr.src_idx.tolist() and data["src_idx"].dtype == np.int64
        assert data["tgt_idx"].tolist() == corr.tgt_idx.tolist()
        assert str(data["pair"]) == "bear/cam1_0000_cam2_0010" and str(data["matcher"]) == "diffpcr"
        assert float(data["threshold"]) == 0.2 and int(data["seed"]) == 7
        assert data["ir_mask"].tolist() == ir_mask.tolist()
        assert str(data["steps"]) == "[10, 5]"


def test_written_correspondences_read_back_by_lepard_reader(tmp_path):
    from nonrigid.io import read_lepard_matches

    corr = _corr(6)
    back = read_lepard_matches(write_correspondences(tmp_path / "c.npz", corr))
    torch.testing.assert_close(back.src_points, corr.src_points)
    torch.testing.assert_close(back.tgt_points, corr.tgt_points)
    torch.testing.assert_close(back.confidence, corr.confidence)


def test_write_correspondences_empty_and_errors(tmp_path):
    out = write_correspondences(tmp_path / "e.npz", Correspondences.empty(torch.zeros(1, 3)), pair="p")
    with np.load(out) as data:
        assert data["src_pcd"].shape == (1, 0, 3) and data["match"].shape == (0, 3)
    with pytest.raises(ValueError, match="collide"):
        write_correspondences(tmp_path / "x.npz", _corr(2), conf=1.0)
    with pytest.raises(InputError, match="expected .npz"):
        write_correspondences(tmp_path / "x.npy", _corr(2))
    assert [p.name for p in tmp_path.iterdir()] == ["e.npz"]
