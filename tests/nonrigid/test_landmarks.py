"""User landmarks: file formats, bad input as exit code 2 naming the file, and their use by the pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

import nonrigid
from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.landmarks import attach_landmarks, read_landmarks
from nonrigid.types import PointCloudPair


def _pair(n: int = 50, m: int = 40) -> PointCloudPair:
    rng = np.random.default_rng(0)
    return PointCloudPair(torch.as_tensor(rng.normal(size=(n, 3)), dtype=torch.float32),
                          torch.as_tensor(rng.normal(size=(m, 3)), dtype=torch.float32), name="p")


@pytest.mark.parametrize("name, text", [
    ("a.txt", "# source target\n3 7\n10 2\n"),
    ("a.csv", "src,tgt\n3,7\n10,2\n"),
    ("a.json", json.dumps([[3, 7], [10, 2]])),
    ("b.json", json.dumps({"landmarks": [[3, 7], [10, 2]]})),
])
def test_index_pairs_in_every_text_format(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    np.testing.assert_array_equal(read_landmarks(path), [[3, 7], [10, 2]])
    pair = attach_landmarks(_pair(), path)
    assert pair.landmarks.src_idx.tolist() == [3, 10] and pair.landmarks.tgt_idx.tolist() == [7, 2]
    torch.testing.assert_close(pair.landmarks.tgt_points, pair.tgt[[7, 2]])
    assert pair.meta["landmarks"] == str(path)


def test_positions_from_npy_and_their_nearest_target_point(tmp_path):
    pair = _pair()
    rows = np.c_[[4, 5], pair.tgt[[9, 1]].numpy() + 1e-4]
    np.save(tmp_path / "l.npy", rows)
    attached = attach_landmarks(pair, tmp_path / "l.npy")
    assert attached.landmarks.tgt_idx.tolist() == [9, 1]
    torch.testing.assert_close(attached.landmarks.tgt_points, torch.as_tensor(rows[:, 1:], dtype=torch.float32))
    also = attach_landmarks(pair, rows)  # an array, as register(landmarks=...) takes it
    assert also.landmarks.src_idx.tolist() == [4, 5] and also.meta["landmarks"] == "<array (2, 4)>"


@pytest.mark.parametrize("name, content, message", [
    ("missing.txt", None, "landmarks file not found"),
    ("l.txt", "1 2 3\n", r"expected rows of 2 numbers .* got shape \(1, 3\)"),
    ("l.txt", "1 2\n3\n", "line 2: 1 values, but earlier rows have 2"),
    ("l.txt", "1 2\n3 x\n", "line 2: 'x' is not a number"),
    ("l.txt", "1 2\n70 1\n", r"row 1: source index 70 is out of range \(the source has 50 points"),
    ("l.txt", "1 40\n", r"row 0: target index 40 is out of range \(the target has 40 points"),
    ("l.txt", "-1 2\n", "row 0: source index -1 is out of range"),
    ("l.txt", "1 nan 0 0\n", "row 0: NaN or infinite values"),
    ("l.txt", "1.5 2\n", "row 0: source index 1.5 is not an integer"),
    ("l.txt", "# nothing\n", "contains no landmarks"),
    ("l.json", "{not json", "not valid JSON"),
    ("l.json", json.dumps({"points": []}), "under the key 'landmarks'"),
    ("l.json", json.dumps([[1, 2], [3, "a"]]), "row 1: expected a list of numbers"),
    ("l.npy", b"not an array", "not a readable .npy array"),
    ("l.xyz", "1 2\n", "unsupported landmarks extension '.xyz'"),
])
def test_bad_landmarks_name_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=message) as err:
        attach_landmarks(_pair(), path)
    assert err.value.path == str(path)


def test_a_4dmatch_pair_takes_no_landmarks():
    pair = _pair()
    pair.meta["format"] = "4dmatch"
    with pytest.raises(InputError, match="not to a 4DMatch .npz pair"):
        attach_landmarks(pair, np.array([[0, 0]]))


@pytest.fixture
def mesh_files(tmp_path):
    src = trimesh.creation.icosphere(subdivisions=3)
    tgt = trimesh.creation.icosphere(subdivisions=3)
    tgt.vertices = np.asarray(tgt.vertices) * [1.05, 1.0, 0.97]
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    src.export(a)
    tgt.export(b)
    return a, b


def test_run_with_bad_landmarks_exits_2_with_one_line(tmp_path, mesh_files, capsys):
    bad = tmp_path / "lm.txt"
    bad.write_text("0 0\n99999 3\n")
    code = main(["run", "--source", str(mesh_files[0]), "--target", str(mesh_files[1]), "--matcher", "none",
                 "--landmarks", str(bad), "--quiet", "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {bad}: row 1: source index 99999 is out of range (the source has 642 points, "
                   "indices 0..641)"]
    code = main(["run", "--source", str(mesh_files[0]), "--target", str(mesh_files[1]), "--matcher", "none",
                 "--landmarks", str(tmp_path / "none.csv"), "--quiet", "--out", str(tmp_path / "out")])
    assert code == 2
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'none.csv'}: landmarks file not found"


def test_landmarks_reach_the_back_end_and_the_refinement(tmp_path, mesh_files):
    src, tgt = (trimesh.load(p, process=False) for p in mesh_files)
    rows = np.array([[0, 0], [100, 100], [300, 300], [500, 500], [641, 641]])
    out = tmp_path / "out"
    path = tmp_path / "lm.csv"
    path.write_text("".join(f"{i},{j}\n" for i, j in rows))
    code = main(["run", "--source", str(mesh_files[0]), "--target", str(mesh_files[1]), "--matcher", "none",
                 "--backend", "idw", "--landmarks", str(path), "--set", "rigid_init.method=none", "--no-preview",
                 "--quiet", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["diagnostics"]["num_landmarks"] == 5 and report["inputs"]["landmarks"] == str(path)
    quality = report["diagnostics"]["mesh_quality"]
    assert quality["num_landmarks"] == 5 and quality["landmark_error"] < 1e-3
    corr = np.load(out / "correspondences.npz")
    assert corr["src_idx"].tolist() == rows[:, 0].tolist() and corr["conf"].tolist() == [1.0] * 5
    # the Python API takes the same rows as an array
    reg = nonrigid.register(*mesh_files, matcher="none", backend="idw", landmarks=rows, rigid_init__method="none")
    warped = reg.warped_source
    np.testing.assert_allclose(warped[rows[:, 0]], np.asarray(tgt.vertices)[rows[:, 1]], atol=1e-3)


def test_ndp_fits_user_landmarks_alone_with_its_chamfer_landmarks_preset(mesh_files):
    rows = np.array([[0, 0], [100, 100], [300, 300], [500, 500], [641, 641]])
    short = {"backend__levels": 2, "backend__max_iters": 10, "rigid_init__method": "none", "refine": "none"}
    reg = nonrigid.register(*mesh_files, matcher="none", landmarks=rows, **short)
    assert reg.diagnostics["backend"]["preset"] == "chamfer_landmarks"
    assert reg.diagnostics["backend"]["config"]["loss"] == "mixed"
    plain = nonrigid.register(*mesh_files, matcher="none", **short)
    assert plain.diagnostics["backend"]["preset"] == "reference_consecutive"
