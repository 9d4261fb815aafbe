"""The numpy .pcd reader/writer and LZF against Open3D (where it loads), and the mesh header checks."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh

from nonrigid.errors import InputError
from nonrigid.io import read_geometry
from nonrigid.pointfiles import check_mesh_header, lzf_decompress, read_pcd, write_pcd
from tests.helpers import lzf_literals, open3d_or_skip


def _cloud(n=500, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_reader_matches_open3d(tmp_path, mode):
    o3d = open3d_or_skip()
    pts = _cloud()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.colors = o3d.utility.Vector3dVector(np.random.default_rng(1).uniform(size=pts.shape))  # an rgb field too
    path = tmp_path / f"{mode}.pcd"
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=mode == "ascii", compressed=mode == "binary_compressed")
    assert f"DATA {mode}".encode() in path.read_bytes()[:1000]
    ours = read_pcd(path)
    theirs = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_allclose(ours, pts, atol=1e-5)


def test_pcd_writer_is_read_by_open3d(tmp_path):
    o3d = open3d_or_skip()
    pts = _cloud(300, seed=2)
    write_pcd(tmp_path / "w.pcd", pts)
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "w.pcd")).points), pts, atol=1e-6)
    np.testing.assert_array_equal(read_pcd(tmp_path / "w.pcd"), pts.astype(np.float32))


def test_lzf_literals_and_back_references():
    data = bytes(range(200))
    assert lzf_decompress(lzf_literals(data), len(data)) == data
    # "abc" then a back reference of length 9 at distance 3 (overlapping): abcabcabcabc
    stream = bytes([2]) + b"abc" + bytes([(7 << 5) | 0, 0, 2])  # length 7 + 0 + 2 = 9, distance 2 + 1 = 3
    assert lzf_decompress(stream, 12) == b"abcabcabcabc"
    with pytest.raises(InputError, match="outside"):
        lzf_decompress(bytes([0]) + b"a" + bytes([1 << 5, 5]), 10)  # distance 6 before 1 byte of output
    with pytest.raises(InputError, match="overruns"):
        lzf_decompress(bytes([10]) + b"abc", 11)
    with pytest.raises(InputError, match="unpacks to"):
        lzf_decompress(lzf_literals(b"abcd"), 5)


def test_pcd_with_lzf_data_written_here(tmp_path):
    pts = _cloud(40, seed=3).astype(np.float32)
    raw = b"".join(np.ascontiguousarray(pts[:, k]).tobytes() for k in range(3))  # column-major
    packed = lzf_literals(raw)
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 40\nHEIGHT 1\n"
              "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 40\nDATA binary_compressed\n").encode()
    (tmp_path / "c.pcd").write_bytes(header + struct.pack("<II", len(packed), len(raw)) + packed)
    np.testing.assert_array_equal(read_pcd(tmp_path / "c.pcd"), pts)


def test_pcd_refuses_truncation_and_huge_counts(tmp_path):
    write_pcd(tmp_path / "w.pcd", _cloud(100))
    data = (tmp_path / "w.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(data[: len(data) - 100])
    with pytest.raises(InputError, match="truncated"):
        read_pcd(tmp_path / "cut.pcd")
    (tmp_path / "huge.pcd").write_bytes(data.replace(b"WIDTH 100", b"WIDTH 1000000000")
                                        .replace(b"POINTS 100", b"POINTS 1000000000"))
    with pytest.raises(InputError, match="truncated"):
        read_pcd(tmp_path / "huge.pcd")


def test_truncated_ascii_ply_is_refused_not_shortened(tmp_path):
    """The old behaviour: the first half of an ascii mesh loaded with most of its faces silently gone."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    path = tmp_path / "m.ply"
    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    data = path.read_bytes()
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        read_geometry(tmp_path / "half.ply")
    assert len(read_geometry(path).mesh.faces) == len(mesh.faces)


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_first_half_of_cactus5_is_refused(tmp_path, testdata, encoding):
    """The failing case: trimesh reads the first half of cactus5.ply with 14 of its 10518 faces, silently."""
    mesh = trimesh.load(testdata / "cactus" / "cactus5.ply", process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding=encoding)
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        read_geometry(tmp_path / "half.ply")


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_ply_header_claiming_a_billion_vertices_allocates_nothing(tmp_path, encoding):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    data = trimesh.exchange.ply.export_ply(mesh, encoding=encoding)
    (tmp_path / "huge.ply").write_bytes(data.replace(f"element vertex {len(mesh.vertices)}".encode(),
                                                     b"element vertex 1000000000"))
    with pytest.raises(InputError, match="1000000000 vertex"):
        check_mesh_header(tmp_path / "huge.ply")


def test_off_and_binary_stl_headers(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    (tmp_path / "m.off").write_text(trimesh.exchange.off.export_off(mesh))
    assert check_mesh_header(tmp_path / "m.off").counts == {"vertex": len(mesh.vertices), "face": len(mesh.faces)}
    (tmp_path / "huge.off").write_text(f"OFF\n1000000000 {len(mesh.faces)} 0\n1 2 3\n")
    with pytest.raises(InputError, match="truncated"):
        read_geometry(tmp_path / "huge.off")
    stl = trimesh.exchange.stl.export_stl(mesh)
    (tmp_path / "cut.stl").write_bytes(stl[: len(stl) - 60])
    with pytest.raises(InputError, match="truncated"):
        read_geometry(tmp_path / "cut.stl")
