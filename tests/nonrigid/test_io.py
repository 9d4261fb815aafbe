import numpy as np
import pytest
import torch
import trimesh

from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz, load_pair, read_geometry, read_lepard_matches, save_4dmatch_npz
from tests.helpers import make_pair_npz


@pytest.fixture
def mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    return m


@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".stl"])
def test_mesh_formats_keep_vertex_order(tmp_path, mesh, ext):
    path = tmp_path / f"m{ext}"
    # shuffle vertices so that any re-ordering by a reader would be visible
    perm = np.random.default_rng(0).permutation(len(mesh.vertices))
    inv = np.argsort(perm)
    shuffled = trimesh.Trimesh(mesh.vertices[perm], inv[mesh.faces], process=False)
    shuffled.export(path)
    geo = read_geometry(path)
    if ext == ".stl":  # STL stores triangle soups: vertices are per face corner
        assert geo.mesh is not None and len(geo.mesh.faces) == len(mesh.faces)
    else:
        np.testing.assert_allclose(geo.points, shuffled.vertices, atol=1e-5)
        np.testing.assert_array_equal(geo.mesh.faces, shuffled.faces)


@pytest.mark.parametrize("ext", [".pcd", ".xyz", ".npy", ".txt"])
def test_point_formats(tmp_path, ext):
    from nonrigid.pointfiles import write_pcd

    pts = np.random.default_rng(1).normal(size=(50, 3))
    path = tmp_path / f"p{ext}"
    if ext == ".npy":
        np.save(path, pts)
    elif ext in (".txt", ".xyz"):
        np.savetxt(path, np.hstack([pts, np.ones((50, 1))]))  # extra columns are ignored
    else:
        write_pcd(path, pts)
    geo = read_geometry(path)
    assert geo.mesh is None
    np.testing.assert_allclose(geo.points, pts, atol=1e-5)


def test_bad_geometry_inputs(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_geometry(tmp_path / "missing.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_geometry(tmp_path / "empty.ply")
    (tmp_path / "x.abc").write_text("1 2 3\n")
    with pytest.raises(InputError, match="unknown extension"):
        read_geometry(tmp_path / "x.abc")
    np.save(tmp_path / "few.npy", np.zeros((5, 3)))
    with pytest.raises(InputError, match="at least 10"):
        read_geometry(tmp_path / "few.npy")
    pts = np.random.default_rng(0).normal(size=(100, 3))
    pts[:3] = np.nan
    np.save(tmp_path / "somenan.npy", pts)
    with pytest.warns(UserWarning, match="dropped 3"):
        assert read_geometry(tmp_path / "somenan.npy").points.shape == (97, 3)
    pts[:80] = np.inf
    np.save(tmp_path / "mostnan.npy", pts)
    with pytest.raises(InputError, match="NaN or infinite"):
        read_geometry(tmp_path / "mostnan.npy")
    (tmp_path / "novert.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    with pytest.raises(InputError, match="no vertices|no points|cannot be read"):
        read_geometry(tmp_path / "novert.ply")


def test_4dmatch_roundtrip_and_relation(tmp_path):
    path = make_pair_npz(tmp_path / "pair.npz", n=300)
    pair = load_4dmatch_npz(path)
    assert pair.src.shape == (300, 3) and pair.has_gt
    moved = pair.gt_warp(pair.src, pair.gt_s2t_flow)
    # every target point is a moved source point: R(s + f) + t ≈ t_pc
    d = (pair.tgt[:, None] - moved[None]).norm(dim=2).min(dim=1).values
    assert float(d.max()) < 1e-5
    assert pair.vis_mask.sum() == 240 and pair.metric_index.numel() == 120


def test_4dmatch_cap_subsamples_flow_and_remaps(tmp_path):
    path = make_pair_npz(tmp_path / "pair.npz", n=500)
    full = load_4dmatch_npz(path, max_points=None)
    capped = load_4dmatch_npz(path, max_points=200)
    assert capped.src.shape == (200, 3) and capped.gt_s2t_flow.shape == (200, 3) and capped.tgt.shape == (200, 3)
    # the flow stayed with its points: every kept (src, flow) row exists in the full pair
    rows_full = {tuple(np.round(np.r_[s, f], 6)) for s, f in zip(full.src.numpy(), full.gt_s2t_flow.numpy())}
    for s, f in zip(capped.src.numpy(), capped.gt_s2t_flow.numpy()):
        assert tuple(np.round(np.r_[s, f], 6)) in rows_full
    # remapped correspondences still relate moved source points to their target points
    c = capped.gt_correspondences
    moved = capped.gt_warp(capped.src[c[:, 0]], capped.gt_s2t_flow[c[:, 0]])
    assert float((moved - capped.tgt[c[:, 1]]).norm(dim=1).max()) < 1e-5
    assert int(capped.metric_index.max()) < 200
    again = load_4dmatch_npz(path, max_points=200)
    assert torch.equal(again.src, capped.src)  # seeded by the pair name


def test_4dmatch_bad_npz(tmp_path):
    path = make_pair_npz(tmp_path / "ok.npz")
    data = dict(np.load(path))
    bad = dict(data)
    del bad["s2t_flow"]
    np.savez(tmp_path / "nokey.npz", **bad)
    with pytest.raises(InputError, match="missing required key 's2t_flow'"):
        load_4dmatch_npz(tmp_path / "nokey.npz")
    bad = dict(data, s2t_flow=data["s2t_flow"][:-1])
    np.savez(tmp_path / "badflow.npz", **bad)
    with pytest.raises(InputError, match="s2t_flow has shape"):
        load_4dmatch_npz(tmp_path / "badflow.npz")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a valid .npz"):
        load_4dmatch_npz(tmp_path / "garbage.npz")


def test_save_4dmatch_is_atomic(tmp_path, monkeypatch):
    path = make_pair_npz(tmp_path / "keep.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        save_4dmatch_npz(path, s_pc=np.zeros((20, 3)), t_pc=np.zeros((20, 3)), s2t_flow=np.zeros((20, 3)),
                         rot=np.eye(3), trans=np.zeros(3))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.npz"]


def test_load_pair_index_gt_for_mesh_sequences(tmp_path, mesh):
    a = tmp_path / "a.ply"
    b = tmp_path / "b.ply"
    mesh.export(a)
    moved = trimesh.Trimesh(mesh.vertices * 1.1 + 0.05, mesh.faces, process=False)
    moved.export(b)
    pair = load_pair(a, b)
    assert pair.has_gt and pair.meta["gt"] == "index"
    np.testing.assert_allclose(pair.gt_flow.numpy(), moved.vertices - mesh.vertices, atol=1e-5)
    assert not load_pair(a, b, gt="none").has_gt
    other = trimesh.creation.icosphere(subdivisions=1)
    other.export(tmp_path / "c.ply")
    assert not load_pair(a, tmp_path / "c.ply").has_gt
    with pytest.raises(InputError, match="equal point counts"):
        load_pair(a, tmp_path / "c.ply", gt="index")


def test_lepard_export_reader(testdata):
    corr = read_lepard_matches(testdata / "moose_4dmatch_depth/landmark/moose_match_pred.npz")
    data = np.load(testdata / "moose_4dmatch_depth/landmark/moose_match_pred.npz")
    assert len(corr) == 455
    match = data["match"]
    np.testing.assert_allclose(corr.src_points.numpy(), data["src_pcd"][0][match[:, 1]])
    np.testing.assert_allclose(corr.tgt_points.numpy(), data["tgt_pcd"][0][match[:, 2]])
    assert corr.meta["ir_mask"].shape == (455,)
    assert torch.all(corr.confidence == 1)


def test_converted_pair_without_flow_has_no_gt(tmp_path):
    path = make_pair_npz(tmp_path / "p.npz", n=100)
    data = dict(np.load(path))
    np.savez(tmp_path / "noflow.npz", **data, has_gt_flow=np.asarray(False))
    pair = load_4dmatch_npz(tmp_path / "noflow.npz")
    assert not pair.has_gt and pair.gt_flow is None
