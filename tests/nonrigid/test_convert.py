"""Converters: depth PNGs (+ optional scene-flow EXR, Lepard matches) and mesh pairs -> 4DMatch .npz."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from nonrigid.convert import (
    EXR_FLOW_CHANNELS,
    EXR_FLOW_FLIP,
    convert_depth,
    convert_meshes,
    read_depth_png,
    read_extrinsics,
    read_flow_exr,
    read_intrinsics,
)
from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz, read_lepard_matches
from nonrigid.synth import render as R
from tests.helpers import open3d_or_skip


@pytest.fixture(scope="module")
def moose(testdata):
    root = testdata / "moose_4dmatch_depth"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    return root


def _save_depth_png(path, depth_mm: np.ndarray) -> None:
    Image.fromarray(depth_mm.astype(np.uint16)).save(path)  # 16-bit greyscale ("I;16")


# ---------------------------------------------------------------------------------------------
# the real 4DMatch moose pair


def test_moose_backprojection_reproduces_4dmatch_raw_clouds(moose, tmp_path):
    out = convert_depth(moose / "depth" / "cam1_0015.png", moose / "depth" / "cam1_0009.png", moose / "cam1intr.txt",
                        tmp_path / "moose.npz", matches=moose / "landmark" / "moose_match_pred.npz")
    ref = np.load(moose / "landmark" / "moose_match_pred.npz")
    with np.load(out) as data:
        assert not bool(data["has_gt_flow"]) and np.array_equal(data["s2t_flow"], np.zeros_like(data["s2t_flow"]))
        assert np.allclose(data["rot"], np.eye(3)) and np.allclose(data["trans"], 0)
        for ours, theirs in (("s_pc", "s_pcd_raw"), ("t_pc", "t_pcd_raw")):
            dist, _ = cKDTree(data[ours]).query(ref[theirs])
            assert np.median(dist) < 1e-3, f"{ours}: median {np.median(dist):.2e} m to {theirs}"
            assert np.percentile(dist, 99) < 0.01  # the raw clouds are voxel averages of these pixels
        # the Lepard coarse nodes live in the same frames
        nodes, _ = cKDTree(data["s_pc"]).query(ref["src_pcd"][0])
        assert np.median(nodes) < 0.01
        assert str(data["matches_file"]) == "moose_lepard.npz"
    copied = read_lepard_matches(tmp_path / "moose_lepard.npz")
    assert len(copied) == 455
    pair = load_4dmatch_npz(out, max_points=None)
    assert pair.src.shape == (32215, 3) and pair.tgt.shape == (27042, 3)


def test_moose_extrinsics_are_camera_to_world(moose, tmp_path):
    E1 = read_extrinsics(moose / "cam1extr.txt")
    E2 = read_extrinsics(moose / "cam2extr.txt")
    same = convert_depth(moose / "depth" / "cam1_0015.png", moose / "depth" / "cam1_0009.png", moose / "cam1intr.txt",
                         tmp_path / "same.npz", src_extrinsics=moose / "cam1extr.txt", tgt_extrinsics=moose / "cam1extr.txt")
    with np.load(same) as data:
        assert np.allclose(data["rot"], np.eye(3), atol=1e-6) and np.allclose(data["trans"], 0, atol=1e-6)
        world = data["s_pc"] @ E1[:3, :3].T + E1[:3, 3]
    assert abs(world[:, 2].min()) < 0.02  # the moose's hooves touch the ground plane z = 0
    cross = convert_depth(moose / "depth" / "cam1_0015.png", moose / "depth" / "cam1_0009.png", moose / "cam1intr.txt",
                          tmp_path / "cross.npz", src_extrinsics=moose / "cam1extr.txt", tgt_extrinsics=moose / "cam2extr.txt")
    T = np.linalg.inv(E2) @ E1
    with np.load(cross) as data:
        assert np.allclose(data["rot"], T[:3, :3], atol=1e-6) and np.allclose(data["trans"].ravel(), T[:3, 3], atol=1e-5)


def test_moose_files_parse(moose):
    K = read_intrinsics(moose / "cam1intr.txt", (500, 512))
    assert np.allclose(K, R.default_intrinsics(), atol=1e-4)
    depth = read_depth_png(moose / "depth" / "cam1_0015.png")
    assert depth.dtype == np.uint16 and depth.shape == (500, 512) and int((depth > 0).sum()) == 32215


# ---------------------------------------------------------------------------------------------
# synthetic round trips (no test data needed)


@pytest.fixture(scope="module")
def rendered_pair():
    """A synthetic pair rendered at full pixel density, with its depth images."""
    from dataclasses import replace

    from nonrigid.synth import SynthConfig, get_preset
    from nonrigid.synth.pair import make_pair
    from nonrigid.synth.shapes import make_creature

    shape = make_creature(np.random.default_rng(0), "quadruped", resolution=40)
    config = replace(SynthConfig(), voxel=0.0, max_points=10**6, min_points=100)
    pair, posed = make_pair(shape, get_preset("4dmatch"), config, np.random.default_rng(1), family="embedded")
    return pair, posed


def test_depth_png_round_trip_and_flow_exr(rendered_pair, tmp_path):
    pytest.importorskip("OpenEXR")
    import OpenEXR

    pair, posed = rendered_pair
    h, w = 500, 512
    depth_mm = np.zeros((h, w))
    src_rows, src_cols = pair.src_view.pixels.T
    depth_mm[src_rows, src_cols] = np.round(pair.s_pc[:, 2] * 1000)
    tgt_mm = np.zeros((h, w))
    tgt_mm[tuple(pair.tgt_view.pixels.T)] = np.round(pair.t_pc[:, 2] * 1000)
    _save_depth_png(tmp_path / "src.png", depth_mm)
    _save_depth_png(tmp_path / "tgt.png", tgt_mm)
    np.savetxt(tmp_path / "K.txt", R.default_intrinsics())
    # the scene flow of each source pixel, in the target camera's frame relation R (s + f) + t; the
    # pair's cameras differ, so pass their poses as extrinsics files
    np.savetxt(tmp_path / "E1.txt", pair.src_view.camera.T_world_cam)
    np.savetxt(tmp_path / "E2.txt", pair.tgt_view.camera.T_world_cam)
    flow_img = np.zeros((h, w, 3), dtype=np.float32)
    flow_img[src_rows, src_cols] = pair.s2t_flow
    stored = flow_img * EXR_FLOW_FLIP.astype(np.float32)
    channels = {name: np.ascontiguousarray(stored[..., k]) for k, name in enumerate(EXR_FLOW_CHANNELS)}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(str(tmp_path / "flow.exr"))
    assert np.array_equal(read_flow_exr(tmp_path / "flow.exr"), flow_img)

    out = convert_depth(tmp_path / "src.png", tmp_path / "tgt.png", tmp_path / "K.txt", tmp_path / "out",
                        src_extrinsics=tmp_path / "E1.txt", tgt_extrinsics=tmp_path / "E2.txt", flow=tmp_path / "flow.exr")
    assert out.name == "src_tgt.npz"
    with np.load(out) as data:
        assert bool(data["has_gt_flow"])
        s_pc, flow, rot, trans = data["s_pc"], data["s2t_flow"], data["rot"], data["trans"].ravel()
        # closed form: the back-projection of the stored millimetres
        expected, _ = R.backproject(depth_mm / 1000.0, R.default_intrinsics())
        assert np.abs(s_pc - expected).max() < 1e-6
        assert np.allclose(rot, pair.rot, atol=1e-5) and np.allclose(trans, pair.trans, atol=1e-5)
        warped = (s_pc + flow) @ rot.T + trans
        assert 0.45 <= float(data["s_overlap_rate"]) <= 1.0
    # with millimetre depth the warped points sit within half a millimetre of the target mesh
    o3d = open3d_or_skip()

    mesh_cam = R.transform_points(pair.tgt_view.camera.T_cam_world, posed.tgt_vertices)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh_cam.astype(np.float32)), o3d.core.Tensor(posed.faces.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(warped.astype(np.float32))).numpy()
    assert np.median(dist) < 0.003 and np.percentile(dist, 99) < 0.0007


def test_voxel_option_thins_the_clouds(rendered_pair, tmp_path):
    pair, _ = rendered_pair
    depth_mm = np.zeros((500, 512))
    depth_mm[tuple(pair.src_view.pixels.T)] = np.round(pair.s_pc[:, 2] * 1000)
    _save_depth_png(tmp_path / "a.png", depth_mm)
    np.savetxt(tmp_path / "K.txt", R.default_intrinsics())
    full = convert_depth(tmp_path / "a.png", tmp_path / "a.png", tmp_path / "K.txt", tmp_path / "full.npz")
    thin = convert_depth(tmp_path / "a.png", tmp_path / "a.png", tmp_path / "K.txt", tmp_path / "thin.npz", voxel=0.0125)
    n_full, n_thin = len(np.load(full)["s_pc"]), len(np.load(thin)["s_pc"])
    assert n_thin < 0.7 * n_full
    # every kept point is a real pixel (float32 copy of the float64 back-projection) ...
    exact, _ = R.backproject(depth_mm / 1000.0, R.default_intrinsics())
    gap, idx = cKDTree(exact).query(np.load(thin)["s_pc"])
    assert gap.max() < 1e-6
    # ... and no two of them share a voxel
    keys = np.floor(exact[idx] / 0.0125).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(idx)


def test_exr_without_openexr_names_the_package(tmp_path, monkeypatch):
    (tmp_path / "f.exr").write_bytes(b"not really an exr")
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # import now raises ImportError
    with pytest.raises(InputError, match="pip install OpenEXR"):
        read_flow_exr(tmp_path / "f.exr")


# ---------------------------------------------------------------------------------------------
# bad input


@pytest.fixture()
def depth_files(tmp_path):
    depth = np.zeros((500, 512))
    depth[200:260, 230:300] = 1500
    _save_depth_png(tmp_path / "d.png", depth)
    np.savetxt(tmp_path / "K.txt", R.default_intrinsics())
    return tmp_path


def test_missing_png_raises(depth_files):
    with pytest.raises(InputError) as err:
        convert_depth(depth_files / "nope.png", depth_files / "d.png", depth_files / "K.txt", depth_files / "o.npz")
    assert "nope.png" in err.value.path and "not found" in err.value.message


def test_eight_bit_png_is_not_depth(depth_files):
    Image.fromarray(np.zeros((500, 512), dtype=np.uint8)).save(depth_files / "grey.png")
    with pytest.raises(InputError, match="16-bit"):
        read_depth_png(depth_files / "grey.png")
    (depth_files / "junk.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="cannot be read"):
        read_depth_png(depth_files / "junk.png")


@pytest.mark.parametrize(
    "text, message",
    [("hello world\n", "numbers"), ("1 0\n0 1\n", "3x3"), ("-5 0 256\n0 443 250\n0 0 1\n", "positive"),
     ("443 0 256\n0 443 250\n1 0 1\n", "not an intrinsics"), ("443 0 2560\n0 443 250\n0 0 1\n", "outside"),
     ("443 0 256\n0 nan 250\n0 0 1\n", "NaN")],
)
def test_bad_intrinsics_raise(depth_files, text, message):
    (depth_files / "bad.txt").write_text(text)
    with pytest.raises(InputError, match=message) as err:
        convert_depth(depth_files / "d.png", depth_files / "d.png", depth_files / "bad.txt", depth_files / "o.npz")
    assert err.value.path.endswith("bad.txt")


def test_intrinsics_alternative_layouts(tmp_path):
    (tmp_path / "k4.txt").write_text("443.68 443.68 256 250\n")
    assert np.allclose(read_intrinsics(tmp_path / "k4.txt"), [[443.68, 0, 256], [0, 443.68, 250], [0, 0, 1]])
    big = np.eye(4)
    big[:3, :3] = R.default_intrinsics()
    np.savetxt(tmp_path / "k44.txt", big)
    assert np.allclose(read_intrinsics(tmp_path / "k44.txt"), R.default_intrinsics())


def test_bad_extrinsics_and_flow_raise(depth_files):
    with pytest.raises(InputError, match="both"):
        convert_depth(depth_files / "d.png", depth_files / "d.png", depth_files / "K.txt", depth_files / "o.npz",
                      src_extrinsics=depth_files / "K.txt")
    (depth_files / "E.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="rotation"):
        read_extrinsics(depth_files / "E.txt")
    pytest.importorskip("OpenEXR")
    import OpenEXR

    small = {k: np.zeros((10, 12), dtype=np.float32) for k in "BGR"}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, small).write(str(depth_files / "f.exr"))
    with pytest.raises(InputError, match="12x10"):
        convert_depth(depth_files / "d.png", depth_files / "d.png", depth_files / "K.txt", depth_files / "o.npz",
                      flow=depth_files / "f.exr")
    (depth_files / "bad.exr").write_bytes(b"nope")
    with pytest.raises(InputError, match="OpenEXR image"):
        read_flow_exr(depth_files / "bad.exr")


# ---------------------------------------------------------------------------------------------
# mesh pairs


def _mesh_pair(tmp_path):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    mesh.vertices[:, 2] += 0.4
    a = tmp_path / "a.ply"
    b = tmp_path / "b.ply"
    mesh.export(a)
    bent = mesh.vertices + np.stack([0.1 * mesh.vertices[:, 2] ** 2, 0 * mesh.vertices[:, 0], 0.05 * np.sin(3 * mesh.vertices[:, 0])], 1)
    trimesh.Trimesh(bent, mesh.faces, process=False).export(b)
    return a, b


def test_full_shape_round_trip(tmp_path):
    from nonrigid.io import read_geometry

    a, b = _mesh_pair(tmp_path)
    out = convert_meshes(a, b, tmp_path / "full.npz")
    pair = load_4dmatch_npz(out, max_points=None)
    va, vb = read_geometry(a).points, read_geometry(b).points
    assert np.allclose(pair.src.numpy(), va, atol=1e-6)
    assert np.allclose(pair.gt_warp(pair.src, pair.gt_s2t_flow).numpy(), vb, atol=1e-6)
    assert np.array_equal(pair.gt_correspondences.numpy(), np.stack([np.arange(len(va))] * 2, 1))
    assert pair.meta["overlap"] == 1.0


def test_cactus_full_shape_and_views(testdata, tmp_path):
    cactus = testdata / "cactus"
    if not cactus.is_dir():
        pytest.skip(f"{cactus} not found")
    import trimesh

    a, b = cactus / "cactus5.ply", cactus / "cactus13.ply"
    full = load_4dmatch_npz(convert_meshes(a, b, tmp_path / "full.npz"), max_points=None)
    vb = np.asarray(trimesh.load(b, process=False).vertices)
    assert np.allclose((full.src + full.gt_s2t_flow).numpy(), vb, atol=1e-5)

    views = convert_meshes(a, b, tmp_path / "views.npz", views=True, seed=3)
    pair = load_4dmatch_npz(views, max_points=None)
    assert 0.45 <= pair.meta["overlap"] < 0.92
    with np.load(views) as data:
        T_cam_world = np.linalg.inv(data["T_world_tgtcam"])
    o3d = open3d_or_skip()

    mesh_cam = R.transform_points(T_cam_world, vb)
    faces = np.asarray(trimesh.load(b, process=False).faces)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh_cam.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    warped = pair.gt_warp(pair.src, pair.gt_s2t_flow).numpy()
    assert np.median(scene.compute_distance(o3d.core.Tensor(warped.astype(np.float32))).numpy()) < 0.003


def test_mesh_vertex_count_mismatch_raises(tmp_path):
    import trimesh

    a, _ = _mesh_pair(tmp_path)
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "other.ply")
    with pytest.raises(InputError, match="vertex order"):
        convert_meshes(a, tmp_path / "other.ply", tmp_path / "o.npz")
    with pytest.raises(InputError, match="not found"):
        convert_meshes(tmp_path / "missing.ply", a, tmp_path / "o.npz")
