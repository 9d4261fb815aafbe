"""nonrigid.register: the README's example as written, every input kind, save == run, and bad input."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
import trimesh

import nonrigid
from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.fsutil import LOCK_NAME, to_plain
from tests.helpers import REPO, make_pair_npz, open3d_or_skip

# NDP shrunk to seconds: these tests check the plumbing, not the registration's quality.
FAST = {"backend__levels": 2, "backend__max_iters": 20}
FAST_SET = ["--set", "backend.levels=2", "--set", "backend.max_iters=20"]


@pytest.fixture(scope="module")
def sphere_meshes():
    """An icosphere and the same mesh bent smoothly (same faces, same vertex order)."""
    src = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    verts = np.asarray(src.vertices)
    tgt = trimesh.Trimesh(verts + 0.03 * np.sin(4 * verts[:, [1, 2, 0]]), src.faces, process=False)
    return trimesh.Trimesh(verts, src.faces, process=False), tgt


@pytest.fixture
def mesh_files(tmp_path, sphere_meshes):
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    sphere_meshes[0].export(a)
    sphere_meshes[1].export(b)
    return a, b


def _plain(metrics: dict) -> dict:
    """``metrics`` as metrics.json holds them (plain JSON values)."""
    return json.loads(json.dumps(to_plain(metrics)))


def _readme_block() -> str:
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, "the README's Python API section has no python code block"
    return blocks[0]


def test_readme_python_api_example_runs_as_written(tmp_path, monkeypatch):
    """The README's code, executed unchanged (the default Diff-PCR matcher on the bundled pair)."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(_readme_block(), "README.md (Python API)", "exec"), namespace)
    reg = namespace["reg"]
    assert reg.config["matcher"]["name"] == "diffpcr" and reg.diagnostics["num_correspondences"] > 0
    assert reg.metrics is None  # two arrays: no ground truth
    assert reg.diagnostics["chamfer_after"] < reg.diagnostics["chamfer_before"]
    assert namespace["moved"].shape == (100, 3) and namespace["moved"].dtype == np.float32
    before = float(np.linalg.norm(namespace["pair"].gt_flow.numpy(), axis=1).mean())
    assert namespace["error"] < before
    out = tmp_path / "out" / "api-demo"
    assert {"warped_source.ply", "flow.npy", "correspondences.npz", "deformation.pt", "report.json"} <= {
        p.name for p in out.iterdir()}
    np.testing.assert_array_equal(np.load(out / "flow.npy"), reg.flow)


def test_register_is_exported_lazily():
    assert "register" in dir(nonrigid) and nonrigid.register is nonrigid.api.register
    assert nonrigid.Registration is nonrigid.api.Registration


def test_every_input_kind_gives_the_same_registration(sphere_meshes, mesh_files):
    """Paths, numpy, torch, lists, trimesh and Open3D objects: the same points, the same flow."""
    o3d = open3d_or_skip()
    src, tgt = sphere_meshes
    sv, tv = np.asarray(src.vertices), np.asarray(tgt.vertices)

    def o3d_cloud(v):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v))

    def o3d_mesh(m):
        return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(m.vertices)),
                                         o3d.utility.Vector3iVector(np.asarray(m.faces)))

    kinds = {
        "path": mesh_files,
        "str path": tuple(map(str, mesh_files)),
        "numpy": (sv, tv),
        "torch": (torch.as_tensor(sv), torch.as_tensor(tv)),
        "list": (sv.tolist(), tv.tolist()),
        "trimesh": (src, tgt),
        "trimesh cloud": (trimesh.PointCloud(sv), trimesh.PointCloud(tv)),
        "open3d cloud": (o3d_cloud(sv), o3d_cloud(tv)),
        "open3d mesh": (o3d_mesh(src), o3d_mesh(tgt)),
        "mixed": (mesh_files[0], tv),
    }
    # matcher none: nothing is seeded by the pair's name, so every kind must give the same flow; refine none: the
    # mesh kinds would otherwise be refined onto the target surface and the cloud kinds not
    regs = {name: nonrigid.register(a, b, matcher="none", refine="none", **FAST) for name, (a, b) in kinds.items()}
    reference = regs["numpy"].flow
    for name, reg in regs.items():
        assert reg.flow.shape == sv.shape, name
        np.testing.assert_allclose(reg.flow, reference, atol=1e-6, err_msg=name)
    # meshes with identical faces carry index ground truth (io.gt=auto), clouds do not
    for name in ("path", "trimesh", "open3d mesh"):
        assert regs[name].metrics is not None and regs[name].pair.src_mesh is not None, name
    for name in ("numpy", "torch", "list", "trimesh cloud", "open3d cloud"):
        assert regs[name].metrics is None and regs[name].warped_mesh is None, name
    assert regs["mixed"].metrics is None and regs["mixed"].warped_mesh is not None  # a mesh file and an array
    assert regs["path"].pair.name == "a.ply->b.ply" and regs["numpy"].pair.name == "source->target"


def test_a_trimesh_source_gives_a_warped_mesh_with_its_faces_and_vertex_order(sphere_meshes, tmp_path):
    src, tgt = sphere_meshes
    reg = nonrigid.register(src, tgt, matcher="gt", **FAST)
    warped = reg.warped_mesh
    assert isinstance(warped, trimesh.Trimesh)
    np.testing.assert_array_equal(warped.faces, src.faces)
    np.testing.assert_allclose(warped.vertices, reg.warped_source, atol=1e-6)
    np.testing.assert_allclose(reg.warped_source, np.asarray(src.vertices) + reg.flow, atol=1e-6)
    assert reg.metrics is not None and reg.metrics["EPE"] >= 0  # identical faces: index ground truth
    written = reg.save(tmp_path / "out", preview=False)
    saved = trimesh.load(written["warped_source"], process=False)
    np.testing.assert_array_equal(saved.faces, src.faces)
    np.testing.assert_allclose(saved.vertices, reg.warped_source, atol=1e-6)


def test_warp_returns_the_kind_it_is_given_and_applies_the_deformation(sphere_meshes):
    src, tgt = sphere_meshes
    reg = nonrigid.register(np.asarray(src.vertices), np.asarray(tgt.vertices), matcher="gt", gt="index", **FAST)
    points = np.random.default_rng(0).normal(scale=0.3, size=(57, 3))
    with torch.no_grad():
        expected = reg.deformation.warp(torch.as_tensor(points, dtype=torch.float32)).numpy()

    out = reg.warp(points)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == (57, 3)
    np.testing.assert_allclose(out, expected, atol=1e-6)
    assert reg.warp(points.astype(np.float32)).dtype == np.float32
    np.testing.assert_allclose(reg.warp(points.tolist()), expected, atol=1e-6)

    tensor = torch.as_tensor(points, dtype=torch.float64)
    warped_tensor = reg.warp(tensor)
    assert isinstance(warped_tensor, torch.Tensor) and warped_tensor.dtype == torch.float64
    np.testing.assert_allclose(warped_tensor.numpy(), expected, atol=1e-6)

    warped_mesh = reg.warp(src)
    assert isinstance(warped_mesh, trimesh.Trimesh) and warped_mesh is not src
    np.testing.assert_array_equal(warped_mesh.faces, src.faces)
    np.testing.assert_allclose(warped_mesh.vertices, reg.warped_source, atol=1e-6)
    np.testing.assert_allclose(src.vertices, sphere_meshes[0].vertices)  # the input is not moved

    np.testing.assert_allclose(reg.warp(np.asarray(src.vertices)), reg.warped_source, atol=1e-6)


def test_warp_of_an_open3d_cloud_is_a_warped_copy(sphere_meshes):
    o3d = open3d_or_skip()
    src, tgt = sphere_meshes
    reg = nonrigid.register(np.asarray(src.vertices), np.asarray(tgt.vertices), matcher="gt", gt="index", **FAST)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src.vertices)))
    warped = reg.warp(cloud)
    assert isinstance(warped, o3d.geometry.PointCloud)
    np.testing.assert_allclose(np.asarray(warped.points), reg.warped_source, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.points), np.asarray(src.vertices))


def test_register_on_files_equals_run_and_save_writes_runs_files(tmp_path, mesh_files):
    """Same files, same seed, same settings: the same metrics and flow, the same files and report."""
    a, b = mesh_files
    ran = tmp_path / "ran"
    assert main(["run", "--source", str(a), "--target", str(b), "--matcher", "gt", "--seed", "3", *FAST_SET,
                 "--no-preview", "--out", str(ran), "--quiet"]) == 0
    reg = nonrigid.register(a, b, matcher="gt", seed=3, **FAST)
    saved = tmp_path / "saved"
    written = reg.save(saved, preview=False)

    assert sorted(p.name for p in saved.iterdir()) == sorted(p.name for p in ran.iterdir())
    assert set(written) == set(json.loads((ran / "report.json").read_text())["outputs"]) | {"report"}
    assert json.loads((saved / "metrics.json").read_text()) == json.loads((ran / "metrics.json").read_text())
    np.testing.assert_array_equal(np.load(saved / "flow.npy"), np.load(ran / "flow.npy"))
    mine, theirs = (json.loads((d / "report.json").read_text()) for d in (saved, ran))
    assert set(mine) == set(theirs)
    for key in ("config", "seed", "seed_derivation", "metrics", "pair", "inputs"):
        assert mine[key] == theirs[key], key
    assert mine["outputs"] == {k: str(saved.resolve() / v.rsplit("/", 1)[-1]) for k, v in theirs["outputs"].items()}
    assert _plain(reg.metrics) == json.loads((ran / "metrics.json").read_text())
    text = repr(reg)
    assert "a.ply->b.ply" in text and "gt + ndp" in text and "EPE" in text and "seed 3" in text


def test_a_4dmatch_pair_alone_is_seeded_as_run_pair(tmp_path):
    pair = make_pair_npz(tmp_path / "p.npz", n=300)
    ran = tmp_path / "ran"
    assert main(["run", "--pair", str(pair), "--matcher", "gt", "--backend", "rigid", "--no-preview",
                 "--out", str(ran), "--quiet"]) == 0
    reg = nonrigid.register(pair, matcher="gt", backend="rigid")
    report = json.loads((ran / "report.json").read_text())
    assert reg.diagnostics["seed"] == report["seed"] and reg.seed_derivation == report["seed_derivation"]
    assert _plain(reg.metrics) == json.loads((ran / "metrics.json").read_text())


def test_config_dict_and_dotted_options_reach_the_config(mesh_files):
    a, b = mesh_files
    reg = nonrigid.register(a, b, matcher="gt", config={"backend": {"levels": 2, "max_iters": 5}},
                            **{"backend.max_iters": 7}, eval__acc_strict=0.01)
    assert reg.config["backend"] == {"name": "ndp", "levels": 2, "max_iters": 7}
    assert reg.config["eval"]["acc_strict"] == 0.01
    assert nonrigid.register(a, b, matcher="none", gt="none", **FAST).metrics is None


def test_units_reach_the_normalise_stage(mesh_files):
    from nonrigid.pipeline import DEFAULT_CONFIG

    if "normalize" not in DEFAULT_CONFIG:
        pytest.skip("this pipeline has no normalise stage")
    a, b = mesh_files
    reg = nonrigid.register(a, b, matcher="none", units="m", **FAST)
    assert reg.config["normalize"]["units"] == "m" and reg.diagnostics["normalize"]["units"] == "m"
    assert nonrigid.register(a, b, matcher="none", **FAST).config["normalize"]["units"] == "auto"


def _cli_error(capsys, *argv) -> str:
    capsys.readouterr()
    assert main(list(map(str, argv))) == 2
    return capsys.readouterr().err.strip().removeprefix("error: ")


def test_bad_options_raise_the_clis_messages(tmp_path, mesh_files, capsys):
    a, b = mesh_files
    run = ["run", "--source", a, "--target", b, "--matcher", "gt", "--out", tmp_path / "o", "--no-preview"]
    cases = (({"backend__nope": 1}, "backend.nope=1"), ({"foo": 1}, "foo=1"),
             ({"io__gt": "sometimes"}, "io.gt=sometimes"), ({"eval__acc_strict": "x"}, "eval.acc_strict=x"))
    for kwargs, flag in cases:
        with pytest.raises(InputError) as caught:
            nonrigid.register(a, b, matcher="gt", **kwargs)
        assert str(caught.value) == _cli_error(capsys, *run, "--set", flag), kwargs
    with pytest.raises(InputError, match="unknown"):
        nonrigid.register(a, b, matcher="no-such-matcher")


@pytest.mark.parametrize("bad, message", [
    (np.zeros(30), "source: expected (N, 3) coordinates, got shape (30,)"),
    (np.zeros((0, 3)), "source: contains no points"),
    (np.random.default_rng(0).normal(size=(5, 3)), "source: only 5 points; at least 10 are needed"),
    (np.full((20, 3), np.nan), "source: 20 of 20 points have NaN or infinite coordinates"),
    ([[0, 1, 2], [3, 4]], "source: not an (N, 3) array of numbers"),
    (np.array([["a", "b", "c"]] * 20), "source: coordinates are not numbers"),
    ({"points": 1}, "source: expected a file path, an (N, 3) array"),
    (np.zeros((20, 3)), "source: all 20 points lie within"),
])
def test_bad_source_names_the_argument_and_the_problem(bad, message):
    good = np.random.default_rng(1).normal(size=(40, 3))
    with pytest.raises(InputError) as caught:
        nonrigid.register(bad, good, matcher="none", **FAST)
    assert str(caught.value).startswith(message), str(caught.value)


def test_bad_target_and_pair_inputs(tmp_path, mesh_files):
    good = np.random.default_rng(1).normal(size=(40, 3))
    one_nan = good.copy()
    one_nan[3, 1] = np.inf
    with pytest.raises(InputError, match=r"^target: 1 of 40 points have NaN or infinite"):
        nonrigid.register(good, one_nan, matcher="none", **FAST)
    with pytest.raises(InputError, match=r"^target: io.gt=index needs equal point counts, got 40 and 30"):
        nonrigid.register(good, good[:30], gt="index", matcher="none", **FAST)
    with pytest.raises(InputError, match="nope.ply: file not found"):
        nonrigid.register(tmp_path / "nope.ply", good, matcher="none")
    with pytest.raises(InputError, match=r"^target: missing"):
        nonrigid.register(good, matcher="none")
    pair = make_pair_npz(tmp_path / "p.npz", n=100)
    with pytest.raises(InputError, match="pass it alone"):
        nonrigid.register(pair, good, matcher="none")
    with pytest.raises(InputError, match=r"^config: expected a YAML file path or a dict"):
        nonrigid.register(good, good, config=3)
    with pytest.raises(InputError, match=r"^landmarks: row 1: source index 100000 is out of range"):
        nonrigid.register(*mesh_files, landmarks=np.array([[0, 0], [100000, 0]]))
    with pytest.raises(InputError, match=r"^landmarks: expected rows of 2 numbers"):
        nonrigid.register(*mesh_files, landmarks=np.zeros((3, 3)))


def test_bad_points_to_warp_and_failed_saves(tmp_path, sphere_meshes):
    src, tgt = sphere_meshes
    reg = nonrigid.register(src, tgt, matcher="gt", **FAST)
    with pytest.raises(InputError, match=r"^points: expected \(P, 3\) coordinates, got shape \(4, 2\)"):
        reg.warp(np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"^points: 1 of 2 points have NaN"):
        reg.warp([[0, 0, 0], [np.nan, 0, 0]])
    # a save that fails leaves nothing behind, and a folder of someone else's files is not replaced
    with pytest.raises(InputError, match="unsupported output extension"):
        reg.save(tmp_path / "bad", mesh_name="warped.abc", preview=False)
    assert [p.name for p in (tmp_path / "bad").iterdir() if p.name != LOCK_NAME] == []  # as run leaves it
    assert not [p for p in tmp_path.iterdir() if "staging" in p.name]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not an earlier run's outputs"):
        reg.save(tmp_path / "mine", preview=False)
    assert [p.name for p in (tmp_path / "mine").iterdir() if p.name != LOCK_NAME] == ["notes.txt"]
    # saving twice into one folder replaces the first save
    first = reg.save(tmp_path / "twice", mesh_name="warped.obj", preview=False)
    second = reg.save(tmp_path / "twice", preview=False)
    assert not (tmp_path / "twice" / "warped.obj").exists() and first["flow"] == second["flow"]
