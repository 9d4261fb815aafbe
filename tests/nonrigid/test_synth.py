"""Synthetic 4DMatch-style pairs: exact ground truth, overlap presets, smooth deformations,
determinism, splits by shape, layout and the CLI."""

from __future__ import annotations

import argparse
import glob
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz
from nonrigid.ops import axis_angle_to_matrix
from nonrigid.synth import PRESETS, SynthConfig, generate, get_preset
from nonrigid.synth import deform as D
from nonrigid.synth import render as R
from nonrigid.synth.dataset import SPLITS, ShapeSpec, assign_splits, plan_shapes
from nonrigid.synth.pair import make_pair, rigid_fit_residual
from nonrigid.synth.shapes import CREATURE_KINDS, make_creature
from tests.helpers import open3d_or_skip

#: small meshes and clouds keep the suite fast; the geometry checks do not depend on size
FAST = SynthConfig(resolution=48, max_points=3000)


def _distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) unsigned distance of points to a triangle mesh (Open3D's exact closest point)."""
    o3d = open3d_or_skip()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def quadruped():
    return make_creature(np.random.default_rng(11), "quadruped", resolution=48)


# ---------------------------------------------------------------------------------------------
# ground truth of whole pairs


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("family", D.FAMILIES)
def test_pair_lands_on_deformed_target_mesh(quadruped, family, preset):
    pair, posed = make_pair(quadruped, get_preset(preset), FAST, np.random.default_rng(5), family=family)
    lo, hi = get_preset(preset).overlap
    assert lo <= pair.overlap < hi, f"overlap {pair.overlap:.3f} outside [{lo}, {hi})"
    assert pair.meta["family"] == family

    # the source points lie on the source mesh, seen from the source camera
    src_mesh_cam = R.transform_points(pair.src_view.camera.T_cam_world, posed.src_vertices)
    assert np.median(_distance_to_mesh(pair.s_pc, src_mesh_cam, posed.faces)) < 1e-4

    # R (s + flow) + t lies on the deformed target mesh in the target camera frame
    tgt_mesh_cam = R.transform_points(pair.tgt_view.camera.T_cam_world, posed.tgt_vertices)
    warped = pair.warped_source()
    overlapping = pair.correspondences[:, 0]
    dist = _distance_to_mesh(warped[overlapping], tgt_mesh_cam, posed.faces)
    assert np.median(dist) < 0.003, f"median distance to target mesh {np.median(dist):.2e} m"
    # exact barycentric transport: even occluded points are on the deformed surface
    assert np.percentile(_distance_to_mesh(warped, tgt_mesh_cam, posed.faces), 99) < 1e-4
    # and the target cloud is on that mesh too
    assert np.median(_distance_to_mesh(pair.t_pc, tgt_mesh_cam, posed.faces)) < 1e-4

    # correspondences are within the 0.015 m radius; the motion is really non-rigid
    gaps = np.linalg.norm(warped[pair.correspondences[:, 0]] - pair.t_pc[pair.correspondences[:, 1]], axis=1)
    assert gaps.max() < 0.015
    assert np.isclose(pair.overlap, len(pair.correspondences) / len(pair.s_pc))
    assert np.allclose(pair.rot @ pair.rot.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(pair.rot), 1.0)
    assert np.linalg.norm(pair.s2t_flow, axis=1).mean() > 0.01
    assert rigid_fit_residual(pair.s_pc, warped) > 0.002
    assert set(pair.metric_index.tolist()) <= set(overlapping.tolist())
    assert 0 < len(pair.metric_index) <= len(pair.s_pc) // 4


def test_overlap_matches_brute_force_definition(quadruped):
    pair, _ = make_pair(quadruped, get_preset("4dlomatch"), FAST, np.random.default_rng(2))
    warped = pair.warped_source()
    sq = ((warped[:, None, :] - pair.t_pc[None]) ** 2).sum(-1)  # (N, M) brute force twin
    has_neighbour = sq.min(axis=1) < 0.015**2
    assert np.isclose(pair.overlap, has_neighbour.mean(), atol=1e-9)
    assert np.array_equal(np.sort(pair.correspondences[:, 0]), np.nonzero(has_neighbour)[0])
    assert np.array_equal(pair.correspondences[:, 1], sq[pair.correspondences[:, 0]].argmin(axis=1))


def test_noise_and_missing_change_the_scan_but_not_the_flow_field(quadruped):
    clean = replace(FAST, voxel=0.0, max_points=10**6)
    noisy = replace(clean, noise=0.004, missing=0.3)
    p0, posed0 = make_pair(quadruped, get_preset("4dmatch"), clean, np.random.default_rng(9), family="embedded")
    p1, posed1 = make_pair(quadruped, get_preset("4dmatch"), noisy, np.random.default_rng(9), family="embedded")
    assert len(p1.s_pc) < 0.85 * len(p0.s_pc)  # 30 % of the pixels dropped (in blobs)
    tgt_mesh_cam = R.transform_points(p1.tgt_view.camera.T_cam_world, posed1.tgt_vertices)
    off = _distance_to_mesh(p1.warped_source(), tgt_mesh_cam, posed1.faces)
    # the warped noisy points are off the target surface by about the depth noise, no more
    assert 0.001 < np.median(off) < 0.006


# ---------------------------------------------------------------------------------------------
# deformation families


def _jacobian_det(field, points: np.ndarray, h: float = 1e-4) -> np.ndarray:
    J = np.zeros((len(points), 3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        J[:, :, k] = (field(points + e) - field(points - e)) / (2 * h)
    return np.linalg.det(J)


@pytest.mark.parametrize("kind", CREATURE_KINDS)
def test_creatures_are_watertight_with_a_skeleton_inside(kind):
    import trimesh

    shape = make_creature(np.random.default_rng(3), kind, resolution=40)
    mesh = trimesh.Trimesh(shape.vertices, shape.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert 0.5 - 1e-9 <= shape.extent <= 2.0 + 1e-9
    assert abs(shape.vertices[:, 2].min()) < 1e-9  # stands on z = 0
    # every bone runs inside (or on) the body: bone midpoints are inside the closed surface
    o3d = open3d_or_skip()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(shape.vertices.astype(np.float32)), o3d.core.Tensor(shape.faces.astype(np.uint32)))
    mids = 0.5 * (shape.skeleton.heads + shape.skeleton.tails)
    assert scene.compute_occupancy(o3d.core.Tensor(mids.astype(np.float32))).numpy().mean() > 0.8


@pytest.mark.parametrize("family", D.FAMILIES)
def test_families_are_smooth_and_do_not_fold(quadruped, family):
    o3d = open3d_or_skip()

    dets, crossing = [], []
    for seed in range(4):
        field = D.sample_deformation(family, quadruped.vertices, np.random.default_rng(seed), skeleton=quadruped.skeleton)
        moved = field(quadruped.vertices)
        assert np.isfinite(moved).all()
        dets.append(_jacobian_det(field, quadruped.vertices[::4]))
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(moved), o3d.utility.Vector3iVector(quadruped.faces))
        crossing.append(len(np.asarray(mesh.get_self_intersecting_triangles())))
        # smooth: neighbouring vertices move alike (edge stretch stays bounded)
        edges = quadruped.faces[:, [0, 1]]
        before = np.linalg.norm(np.diff(quadruped.vertices[edges], axis=1), axis=-1)
        after = np.linalg.norm(np.diff(moved[edges], axis=1), axis=-1)
        assert np.percentile(after / before, [0.5, 99.5]).tolist() == pytest.approx([1.0, 1.0], abs=0.75)
    dets = np.concatenate(dets)
    assert np.percentile(dets, 0.5) > 0.2 and dets.max() < 4.0, f"det range {dets.min():.3f}..{dets.max():.3f}"
    assert max(crossing) <= 0.001 * len(quadruped.faces)


@pytest.mark.parametrize("kind", CREATURE_KINDS)
def test_articulated_poses_of_every_creature_kind_stay_clean(kind):
    o3d = open3d_or_skip()

    shape = make_creature(np.random.default_rng(21), kind, resolution=40)
    for seed in range(2):
        field = D.sample_deformation("articulated", shape.vertices, np.random.default_rng(seed), skeleton=shape.skeleton)
        moved = field(shape.vertices)
        dets = _jacobian_det(field, shape.vertices[::3])
        assert np.percentile(dets, 0.5) > 0.2, f"{kind}: folding, det 0.5th percentile {np.percentile(dets, 0.5):.3f}"
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(moved), o3d.utility.Vector3iVector(shape.faces))
        assert len(np.asarray(mesh.get_self_intersecting_triangles())) <= 0.001 * len(shape.faces)
        assert np.abs(moved - shape.vertices).max() > 0.01  # it moved


def test_bend_twist_closed_forms():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(200, 3))
    c, a, e = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    assert np.allclose(D.bend_twist(pts, c, a, e, 0.0, 0.0), pts)
    # a pure twist keeps the axial coordinate and the distance to the axis
    tw = D.bend_twist(pts, c, a, e, 0.0, 0.7)
    assert np.allclose(tw[:, 0], pts[:, 0]) and np.allclose(np.linalg.norm(tw[:, 1:], axis=1), np.linalg.norm(pts[:, 1:], axis=1))
    # twist angle grows linearly with s: a point at s = 1 on +y turns by 0.7 rad
    assert np.allclose(D.bend_twist(np.array([[1.0, 1.0, 0.0]]), c, a, e, 0.0, 0.7), [[1.0, np.cos(0.7), np.sin(0.7)]])
    # a pure bend maps the axis onto a circle of radius 1/k around (0, 1/k, 0), arc length kept
    k = 0.5
    s = np.linspace(-2, 2, 9)
    bent = D.bend_twist(np.stack([s, 0 * s, 0 * s], 1), c, a, e, k, 0.0)
    assert np.allclose(np.linalg.norm(bent - [0, 1 / k, 0], axis=1), 1 / k)
    assert np.allclose(np.arctan2(bent[:, 0], 1 / k - bent[:, 1]) / k, s)


def test_lbs_and_embedded_graph_closed_forms(quadruped):
    sk = quadruped.skeleton
    pts = quadruped.vertices[::50]
    w = D.skinning_weights(pts, sk, 0.05)
    assert np.allclose(w.sum(1), 1.0) and (w >= 0).all()
    identity = np.repeat(np.eye(3)[None], sk.num_bones, 0)
    assert np.allclose(D.linear_blend_skinning(pts, w, D.forward_kinematics(sk, identity)), pts)
    # one-hot weights on a bone whose parent chain is identity: a rigid turn about its head
    b = next(i for i in range(sk.num_bones) if sk.parents[i] == 0)
    rot = axis_angle_to_matrix(np.array([0.0, 0.3, 0.0]))
    rots = identity.copy()
    rots[b] = rot
    one_hot = np.zeros_like(w)
    one_hot[:, b] = 1.0
    moved = D.linear_blend_skinning(pts, one_hot, D.forward_kinematics(sk, rots))
    assert np.allclose(moved, (pts - sk.heads[b]) @ rot.T + sk.heads[b])
    # a child inherits its parent's turn: FK of child = parent transform composed with its own
    child = next(i for i in range(sk.num_bones) if sk.parents[i] == b)
    rots[child] = axis_angle_to_matrix(np.array([0.0, 0.0, 0.2]))
    fk = D.forward_kinematics(sk, rots)
    local = np.eye(4)
    local[:3, :3] = rots[child]
    local[:3, 3] = sk.heads[child] - rots[child] @ sk.heads[child]
    assert np.allclose(fk[child], fk[b] @ local)
    # a deformation graph whose nodes all translate by t (no rotation) translates everything by t
    nodes = quadruped.vertices[::400]
    t = np.array([0.1, -0.2, 0.05])
    out = D.embedded_deformation(pts, nodes, np.repeat(np.eye(3)[None], len(nodes), 0), np.tile(t, (len(nodes), 1)), 0.1)
    assert np.allclose(out, pts + t)


def test_pose_ranges_respect_joint_limits(quadruped):
    sk = quadruped.skeleton
    for seed in range(20):
        rots = D.sample_pose(sk, np.random.default_rng(seed), amplitude=1.0)
        angles = np.arccos(np.clip((np.trace(rots, axis1=1, axis2=2) - 1) / 2, -1, 1))
        bound = np.abs(sk.flex).max(axis=1) + np.abs(sk.swing).max(axis=1) + 1e-9
        assert (angles <= bound).all()
        assert np.allclose(rots[0], np.eye(3))  # the root never turns


# ---------------------------------------------------------------------------------------------
# renderer pieces


def test_camera_and_backprojection_closed_forms():
    K = R.default_intrinsics()
    eye, target = np.array([2.0, -1.0, 0.5]), np.array([0.1, 0.2, 0.3])
    pose = R.look_at(eye, target)
    rot = pose[:3, :3]
    assert np.allclose(rot.T @ rot, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0)
    cam = R.Camera(K, pose)
    in_cam = R.transform_points(cam.T_cam_world, target[None])[0]
    assert np.allclose(in_cam[:2], 0.0, atol=1e-12) and in_cam[2] > 0  # the target is straight ahead
    assert rot[2, 1] < 0  # image y points down (world z up)
    # back-projection then projection returns the pixel grid
    depth = np.zeros((500, 512))
    depth[100:110, 200:215] = 2.5
    pts, pix = R.backproject(depth, K)
    proj = pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.allclose(proj, pix[:, ::-1]) and len(pts) == 150


def test_raycast_of_a_plane_gives_its_depth():
    # a big square at z = 2 in front of a camera at the origin looking along +z
    verts = np.array([[-5, -5, 2.0], [5, -5, 2.0], [5, 5, 2.0], [-5, 5, 2.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    cam = R.Camera(R.default_intrinsics(), np.eye(4))
    hits = R.raycast(verts, faces, cam)
    assert np.allclose(hits.depth, 2.0, atol=1e-6) and (hits.primitive_ids >= 0).all()
    rows, cols = np.nonzero(hits.depth > 0)
    pts, _ = R.backproject(hits.depth, cam.K)
    bary = R.barycentric_points(verts, faces, hits.primitive_ids[rows, cols], hits.uv[rows, cols])
    assert np.abs(bary - pts).max() < 1e-5


def test_voxel_pick_matches_brute_force():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 0.2, size=(3000, 3))
    keep = R.voxel_pick(pts, 0.02, rng)
    keys = {tuple(k) for k in np.floor(pts / 0.02).astype(int)}
    kept_keys = [tuple(k) for k in np.floor(pts[keep] / 0.02).astype(int)]
    assert len(kept_keys) == len(set(kept_keys)) == len(keys)
    assert np.array_equal(R.voxel_pick(pts, 0.0, rng), np.arange(len(pts)))


def test_corrupt_depth_statistics():
    rng = np.random.default_rng(0)
    depth = np.full((200, 300), 2.0)
    depth[:20] = 0.0
    out = R.corrupt_depth(depth, rng, noise=0.01, missing=0.25)
    valid = depth > 0
    assert (out[~valid] == 0).all()
    assert abs((out[valid] == 0).mean() - 0.25) < 0.01
    kept = out[valid & (out > 0)]
    assert abs(kept.std() - 0.01) < 0.001 and abs(kept.mean() - 2.0) < 0.001
    with pytest.raises(ValueError):
        R.corrupt_depth(depth, rng, missing=1.0)


# ---------------------------------------------------------------------------------------------
# datasets: splits, determinism, layout, manifest


def test_splits_are_by_shape():
    specs = [ShapeSpec(name=f"s{i}", index=i, seed=0, creature="biped") for i in range(23)]
    out = assign_splits(specs, (0.8, 0.1, 0.1), seed=3)
    assert sorted(s.name for s in out) == sorted(s.name for s in specs)
    by_split = {name: {s.name for s in out if s.split == name} for name in SPLITS}
    assert sum(len(v) for v in by_split.values()) == 23 and all(by_split.values())
    assert not (by_split["train"] & by_split["val"] or by_split["train"] & by_split["test"] or by_split["val"] & by_split["test"])
    assert len(by_split["train"]) in (18, 19)
    # three shapes: one per split, whatever the shares' rounding
    three = assign_splits(specs[:3], (0.8, 0.1, 0.1), seed=0)
    assert sorted(s.split for s in three) == sorted(SPLITS)


def _arrays(root: Path) -> dict:
    out = {}
    for path in sorted(root.glob("*/*/*.npz")):
        with np.load(path) as data:
            out[str(path.relative_to(root))] = {k: data[k].copy() for k in data.files}
    return out


@pytest.fixture(scope="module")
def small_sets(tmp_path_factory):
    """The same 5-pair dataset made serially and with 2 worker processes."""
    root = tmp_path_factory.mktemp("synth")
    cfg = replace(FAST, pairs_per_shape=2)
    serial = generate(root / "w1", 5, "4dmatch", seed=7, workers=1, progress=False, config=cfg)
    parallel = generate(root / "w2", 5, "4dmatch", seed=7, workers=2, progress=False, config=cfg)
    return root, serial, parallel


def test_parallel_equals_serial_and_seed_matters(small_sets, tmp_path):
    root, serial, parallel = small_sets
    a, b = _arrays(root / "w1"), _arrays(root / "w2")
    assert list(a) == list(b) and len(a) == 5
    for name in a:
        assert a[name].keys() == b[name].keys()
        for key in a[name]:
            assert np.array_equal(a[name][key], b[name][key]), f"{name}:{key} differs between workers=1 and 2"
    assert serial == parallel
    other = generate(tmp_path / "s8", 1, "4dmatch", seed=8, workers=1, progress=False, config=FAST)
    first = np.load(root / "w1" / serial[0]["path"])["s_pc"]
    assert not np.array_equal(np.load(tmp_path / "s8" / other[0]["path"])["s_pc"], first)


def test_layout_manifest_and_loader(small_sets):
    root, rows, _ = small_sets
    manifest = json.loads((root / "w1" / "MANIFEST.json").read_text())
    assert manifest["preset"] == "4dmatch" and manifest["seed"] == 7 and manifest["failed"] == []
    assert manifest["pairs"] == rows
    files = sorted(glob.glob(str(root / "w1" / "*" / "*" / "*.npz")))  # how 4DMatch loaders find pairs
    assert [str(root / "w1" / r["path"]) for r in sorted(rows, key=lambda r: r["path"])] == files
    shape_split = {s["name"]: s["split"] for s in manifest["shapes"]}
    for row in rows:
        split, shape, name = row["path"].split("/")
        assert split == row["split"] == shape_split[shape] and shape == row["shape"]
        assert name.startswith("cam1_") and "_cam2_" in name
        assert 0.45 <= row["overlap"] < 0.92
        for key in ("family", "mean_flow_norm", "rigid_residual", "num_src_points", "num_tgt_points"):
            assert key in row
        pair = load_4dmatch_npz(root / "w1" / row["path"], max_points=None)
        assert pair.src.shape[0] == row["num_src_points"] and pair.has_gt
        flow = pair.gt_s2t_flow.numpy()
        assert np.isclose(np.linalg.norm(flow, axis=1).mean(), row["mean_flow_norm"], rtol=1e-4)
        assert np.isclose(pair.meta["overlap"], row["overlap"], atol=1e-6)
    for split_shapes in manifest["splits"].values():
        assert all(shape_split[s] for s in split_shapes)
    assert len(set(shape_split)) == len(manifest["shapes"])


def test_user_meshes_and_rerun_removes_stale_pairs(tmp_path):
    import trimesh

    mesh_dir = tmp_path / "meshes"
    mesh_dir.mkdir()
    for i, (w, h) in enumerate([(0.3, 1.0), (0.5, 0.8), (0.4, 1.2)]):
        box = trimesh.creation.capsule(height=h, radius=w / 2, count=[16, 16])
        box.export(mesh_dir / f"blob{i}.ply")
    rows = generate(tmp_path / "out", 3, "4dmatch", seed=1, meshes=str(mesh_dir / "*.ply"), workers=1,
                    progress=False, config=FAST)
    assert {r["shape"] for r in rows} == {"blob0", "blob1", "blob2"}
    assert all(r["family"] in ("embedded", "bend_twist") for r in rows)  # no skeleton, no articulated family
    assert sorted(r["split"] for r in rows) == sorted(SPLITS)
    generate(tmp_path / "out", 1, "4dmatch", seed=1, meshes=mesh_dir, workers=1, progress=False, config=FAST)
    assert len(list((tmp_path / "out").glob("*/*/*.npz"))) == 1


def test_split_runs_add_up_to_the_full_run(small_sets, tmp_path):
    """--only-split runs of one dataset keep each other's pairs (an --only-split train after val and test once
    deleted the evaluation splits) and together equal the full run, files and manifest; another dataset replaces."""
    root, full_rows, _ = small_sets
    cfg = replace(FAST, pairs_per_shape=2)
    out = tmp_path / "parts"
    by_split = {r["split"] for r in full_rows}
    first = sorted(by_split)[:1]
    part = generate(out, 5, "4dmatch", seed=7, workers=1, progress=False, config=cfg, only_splits=first)
    assert {r["split"] for r in part} == set(first)
    rest = sorted(set(SPLITS) - set(first))
    merged = generate(out, 5, "4dmatch", seed=7, workers=1, progress=False, config=cfg, only_splits=rest)
    assert merged == full_rows
    a, b = _arrays(root / "w1"), _arrays(out)
    assert list(a) == list(b)
    for name in a:
        assert all(np.array_equal(a[name][key], b[name][key]) for key in a[name])
    manifest = json.loads((out / "MANIFEST.json").read_text())
    full = json.loads((root / "w1" / "MANIFEST.json").read_text())
    assert manifest == full  # only_splits None again: every split is there
    again = generate(out, 5, "4dmatch", seed=7, workers=1, progress=False, config=cfg, only_splits=first)
    assert again == full_rows and len(list(out.glob("*/*/*.npz"))) == len(full_rows)  # a split rewritten in place
    other = generate(out, 2, "4dmatch", seed=8, workers=1, progress=False, config=cfg, only_splits=["train"])
    assert sorted(str(p.relative_to(out)) for p in out.glob("*/*/*.npz")) == sorted(r["path"] for r in other)


def test_plan_shapes_counts():
    specs = plan_shapes(40, seed=0, pairs_per_shape=8, bundled=False)
    assert len(specs) == 5 and [s.creature for s in specs[:4]] == list(CREATURE_KINDS)
    assert len({s.name for s in plan_shapes(1, seed=0)}) >= 3


@pytest.mark.parametrize(
    "kwargs, option",
    [({"n": 0}, "--n"), ({"preset": "3dmatch"}, "--preset"), ({"splits": (0.5, 0.5, 0.5)}, "--splits"),
     ({"noise": -1.0}, "--noise"), ({"missing": 1.5}, "--missing"), ({"meshes": "/no/such/dir"}, "/no/such/dir")],
)
def test_bad_arguments_raise_input_error(tmp_path, kwargs, option):
    args = {"n": 1, "preset": "4dmatch", "seed": 0, "workers": 1, "progress": False, **kwargs}
    with pytest.raises(InputError) as err:
        generate(tmp_path / "x", **args)
    assert err.value.path == option
    assert str(err.value).count(": ") <= 2 and "preset: preset" not in str(err.value)  # the option named once


def test_mesh_file_without_faces_is_refused(tmp_path):
    (tmp_path / "m").mkdir()
    bad = tmp_path / "m" / "points.ply"
    import trimesh

    trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3))).export(bad)
    with pytest.raises(InputError, match="point cloud"):
        generate(tmp_path / "x", 1, "4dmatch", meshes=bad, workers=1, progress=False)


# ---------------------------------------------------------------------------------------------
# command line


def _parser(with_common: bool):
    from nonrigid.synth.cli import register

    parser = argparse.ArgumentParser(prog="nonrigid")
    sub = parser.add_subparsers(dest="command")
    parents = ()
    if with_common:
        common = argparse.ArgumentParser(add_help=False)
        common.add_argument("--out", default=None)
        common.add_argument("--seed", type=int, default=0)
        common.add_argument("--quiet", action="store_true")
        parents = (common,)
    register(sub, parents=parents)
    return parser


@pytest.mark.parametrize("with_common", [False, True])
def test_cli_synth_and_convert_meshes(tmp_path, with_common):
    import trimesh

    parser = _parser(with_common)
    args = parser.parse_args(["synth", "--out", str(tmp_path / "d"), "--n", "1", "--workers", "1", "--seed", "3",
                              "--max-points", "2000", "--quiet", "--no-bundled"])
    assert args.func(args) == 0
    assert len(list((tmp_path / "d").glob("*/*/*.npz"))) == 1

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    mesh.export(tmp_path / "a.ply")
    moved = trimesh.Trimesh(mesh.vertices * [1.2, 1.0, 0.9], mesh.faces, process=False)
    moved.export(tmp_path / "b.ply")
    args = parser.parse_args(["convert", "meshes", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"),
                              "--out", str(tmp_path / "p.npz"), "--quiet"])
    assert args.func(args) == 0 and (tmp_path / "p.npz").is_file()

    args = parser.parse_args(["synth", "--n", "1"])
    with pytest.raises(InputError, match="required"):
        args.func(args)
    assert parser.parse_args(["convert"]).func(parser.parse_args(["convert"])) == 2


def test_shipped_demo_pair():
    from nonrigid.synth.make_demo import DEMO_PATH

    assert DEMO_PATH.stat().st_size < 1_000_000
    pair = load_4dmatch_npz(DEMO_PATH, max_points=None)
    assert 3000 <= len(pair.src) <= 5000 and 3000 <= len(pair.tgt) <= 5000
    assert 0.45 <= pair.meta["overlap"] < 0.92
    warped = pair.gt_warp(pair.src, pair.gt_s2t_flow).numpy()
    vis = pair.vis_mask.numpy()
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(pair.tgt.numpy()).query(warped[vis])
    assert dist.max() < 0.015
