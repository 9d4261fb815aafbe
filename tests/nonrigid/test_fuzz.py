"""Fuzz: a seeded generator of hostile inputs for every reader, each of which must end in a clear refusal
(InputError: the CLI's exit 2 with one line) or a correct result (with a warning where something was
worked around) — never another exception, a hang or a huge allocation.

Readers: .ply (ascii, binary), .obj, .off, .stl, .pcd (ascii, binary, binary_compressed), .xyz, .npy,
.txt, 4DMatch .npz, Lepard .npz, deformation .pt (through ``warp``), config YAML. Mutations: random
bytes, truncation at random offsets, corrupted bytes, empty, duplicated content; and, written with the
format's own layout, NaN / inf / 1e30 values, wrong dtypes and shapes, degenerate geometry (identical,
collinear, planar, within 1e-30), duplicated points and header counts of 10^9. The cases are called in
process (fast); a seeded sample goes through the real CLI in subprocesses to show the exit codes.
"""

from __future__ import annotations

import contextlib
import io
import json
import pickle
import signal
import struct
import tracemalloc
import warnings
import zipfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from nonrigid.cli import main
from nonrigid.errors import InputError, InputWarning
from nonrigid.io import load_4dmatch_npz, read_geometry, read_lepard_matches
from nonrigid.pipeline import resolve_config
from tests.helpers import lzf_literals, make_pair_npz, run_cli, sphere_points

SEED = 20261215
#: A case that takes longer than this is a hang (a guard, not a timing assertion: real cases take ms).
HANG_SECONDS = 30
#: Cases whose header claims 10^9 elements must stay far below what honouring the claim would need.
HUGE_PEAK_BYTES = 256 << 20

GEOMETRY_READERS = ("ply_ascii", "ply_binary", "obj", "off", "stl", "pcd_ascii", "pcd_binary", "pcd_compressed",
                    "xyz", "npy", "txt")
READERS = GEOMETRY_READERS + ("npz_4dmatch", "npz_lepard", "deformation", "config")
EXT = {"ply_ascii": ".ply", "ply_binary": ".ply", "pcd_ascii": ".pcd", "pcd_binary": ".pcd", "pcd_compressed": ".pcd",
       "npz_4dmatch": ".npz", "npz_lepard": ".npz", "deformation": ".pt", "config": ".yaml"}


@dataclass
class Case:
    reader: str
    kind: str
    data: bytes

    @property
    def ext(self) -> str:
        return EXT.get(self.reader, f".{self.reader}")


# ------------------------------------------------------------------------------------------- encoders


def _mesh() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=0.3)


def _pcd(points: np.ndarray, mode: str, header_points: int | None = None) -> bytes:
    n = len(points)
    claimed = n if header_points is None else header_points
    header = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {claimed}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {claimed}\nDATA {mode}\n").encode()
    pts = np.asarray(points, dtype="<f4")
    if mode == "ascii":
        return header + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()).encode()
    if mode == "binary":
        return header + pts.tobytes()
    raw = b"".join(np.ascontiguousarray(pts[:, k]).tobytes() for k in range(3))
    packed = lzf_literals(raw)
    return header + struct.pack("<II", len(packed), len(raw) if header_points is None else min(claimed * 12, 2**32 - 1)) + packed


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    return buf.getvalue()


def _npy_claiming(shape: tuple, payload: bytes = b"\0" * 48) -> bytes:
    """An .npy file whose header declares ``shape`` (float32) followed by only ``payload``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": shape})
    assert buf.getvalue().startswith(b"\x93NUMPY")  # the magic is part of what numpy writes
    return buf.getvalue() + payload


def encode(reader: str, points: np.ndarray, faces: np.ndarray | None = None) -> bytes:
    """``points`` (N, 3) (and ``faces`` for the mesh formats) in ``reader``'s file layout, values as given."""
    points = np.asarray(points)
    if reader in ("ply_ascii", "ply_binary"):
        geom = trimesh.Trimesh(points, faces, process=False) if faces is not None else trimesh.PointCloud(points)
        return trimesh.exchange.ply.export_ply(geom, encoding="ascii" if reader == "ply_ascii" else "binary")
    if reader == "obj":
        text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in points.tolist())
        if faces is not None:
            text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces.tolist())
        return text.encode()
    if reader == "off":
        faces = np.zeros((0, 3), int) if faces is None else faces
        text = f"OFF\n{len(points)} {len(faces)} 0\n" + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist())
        return (text + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces.tolist())).encode()
    if reader == "stl":
        faces = _mesh().faces if faces is None else faces
        return trimesh.exchange.stl.export_stl(trimesh.Trimesh(points, faces, process=False))
    if reader.startswith("pcd_"):
        return _pcd(points, {"pcd_ascii": "ascii", "pcd_binary": "binary", "pcd_compressed": "binary_compressed"}[reader])
    if reader in ("xyz", "txt"):
        buf = io.StringIO()
        np.savetxt(buf, points)
        return buf.getvalue().encode()
    if reader == "npy":
        return _npy(points)
    raise AssertionError(reader)


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npz_members(members: dict) -> bytes:
    """An .npz built from raw .npy bytes per key (to plant headers np.savez would never write)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for key, data in members.items():
            zf.writestr(f"{key}.npy", data)
    return buf.getvalue()


def _pt(payload) -> bytes:
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------- generator


def _byte_mutations(reader: str, valid: bytes, rng: np.random.Generator) -> list[Case]:
    cases = [Case(reader, "valid", valid), Case(reader, "empty", b""), Case(reader, "duplicated", valid + valid)]
    for _ in range(4):
        cases.append(Case(reader, "random bytes", rng.bytes(int(rng.integers(1, 4096)))))
    cases.append(Case(reader, "random bytes", valid[:16] + rng.bytes(int(rng.integers(1, 2048)))))  # right magic
    for offset in sorted(rng.choice(np.arange(1, len(valid)), size=min(8, len(valid) - 1), replace=False)):
        cases.append(Case(reader, "truncated", valid[:int(offset)]))
    for _ in range(4):
        data = bytearray(valid)
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 40))):
            data[int(pos)] = int(rng.integers(0, 256))
        cases.append(Case(reader, "corrupted", bytes(data)))
    return cases


def _degenerate(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    t = rng.uniform(-1, 1, size=(n, 1))
    planar = rng.normal(size=(n, 3))
    planar[:, 1] = 0.3
    return {"identical": np.tile([[0.1, -0.2, 0.3]], (n, 1)), "collinear": t * np.array([[0.2, 0.1, -0.3]]),
            "planar": planar, "within 1e-30": 1e-30 * rng.normal(size=(n, 3))}


def _geometry_cases(reader: str, rng: np.random.Generator) -> list[Case]:
    mesh = _mesh()
    is_mesh = reader in ("ply_ascii", "ply_binary", "obj", "off", "stl")
    verts = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces) if is_mesh else None
    cases = _byte_mutations(reader, encode(reader, verts, faces), rng)
    for label, value in (("nan", np.nan), ("inf", np.inf), ("1e30", 1e30), ("-1e30", -1e30)):
        pts = verts.copy()
        pts[rng.choice(len(pts), size=3, replace=False), int(rng.integers(0, 3))] = value
        cases.append(Case(reader, label, encode(reader, pts, faces)))
    all_nan = np.full_like(verts, np.nan)
    cases.append(Case(reader, "all nan", encode(reader, all_nan, faces)))
    for label, pts in _degenerate(rng, len(verts)).items():
        cases.append(Case(reader, f"degenerate {label}", encode(reader, pts, faces)))
    cases.append(Case(reader, "duplicated points", encode(reader, np.concatenate([verts, verts]),
                                                          None if faces is None else faces)))
    cases.append(Case(reader, "few points", encode(reader, verts[:4], np.array([[0, 1, 2], [1, 2, 3]])
                                                   if is_mesh else None)))
    if is_mesh and reader != "stl":
        bad_faces = faces.copy()
        bad_faces[0, 0] = len(verts) + 5
        cases.append(Case(reader, "face index out of range", encode(reader, verts, bad_faces)))
    cases.extend(_format_specific(reader, verts, faces, rng))
    return cases


def _format_specific(reader: str, verts, faces, rng) -> list[Case]:
    n = len(verts)
    valid = encode(reader, verts, faces)
    out = []
    if reader.startswith("ply"):
        out.append(Case(reader, "huge count", valid.replace(f"element vertex {n}".encode(), b"element vertex 1000000000")))
        out.append(Case(reader, "huge count", valid.replace(f"element face {len(faces)}".encode(),
                                                            b"element face 1000000000")))
        out.append(Case(reader, "negative count", valid.replace(f"element vertex {n}".encode(), b"element vertex -5")))
        out.append(Case(reader, "no end_header", valid.replace(b"end_header", b"end_headr")))
    elif reader == "off":
        out.append(Case(reader, "huge count", valid.replace(f"OFF\n{n} ".encode(), b"OFF\n1000000000 ", 1)))
        out.append(Case(reader, "text values", valid.replace(b"\n", b" x\n", 5)))
    elif reader == "stl":
        data = bytearray(valid)
        data[80:84] = struct.pack("<I", 10**9)
        out.append(Case(reader, "huge count", bytes(data)))
        out.append(Case(reader, "ascii stl", trimesh.exchange.stl.export_stl_ascii(trimesh.Trimesh(verts, faces)).encode()))
    elif reader == "obj":
        out.append(Case(reader, "text values", b"v a b c\n" * 20))
        out.append(Case(reader, "ragged", b"".join(b"v 1 2\n" if i % 3 else b"v 1 2 3 4\n" for i in range(30))))
    elif reader.startswith("pcd"):
        mode = {"pcd_ascii": "ascii", "pcd_binary": "binary", "pcd_compressed": "binary_compressed"}[reader]
        out.append(Case(reader, "huge count", _pcd(verts, mode, header_points=10**9)))
        out.append(Case(reader, "wrong fields", valid.replace(b"FIELDS x y z", b"FIELDS x y w")))
        out.append(Case(reader, "wrong type", valid.replace(b"TYPE F F F", b"TYPE Q F F")))
        out.append(Case(reader, "counts mismatch", valid.replace(b"WIDTH ", b"WIDTH 7", 1)))
    elif reader in ("xyz", "txt"):
        out.append(Case(reader, "two columns", b"1 2\n" * 30))
        out.append(Case(reader, "ragged", b"".join(b"1 2 3\n" if i % 2 else b"1 2 3 4 5\n" for i in range(30))))
        out.append(Case(reader, "text values", b"a b c\n" * 30))
        out.append(Case(reader, "complex values", b"1+2j 3 4\n" * 30))
    elif reader == "npy":
        for label, arr in (("shape (N, 2)", verts[:, :2]), ("shape (N, 3, 1)", verts[:, :, None]),
                           ("shape (3,)", verts[0]), ("shape (N, 4)", np.hstack([verts, verts[:, :1]])),
                           ("dtype bool", verts > 0), ("dtype str", verts.astype(str)),
                           ("dtype complex", verts + 1j), ("dtype float16", verts.astype(np.float16)),
                           ("dtype int", (verts * 100).astype(np.int64)), ("dtype object", verts.astype(object)),
                           ("structured", np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])),
                           ("empty (0, 3)", np.zeros((0, 3))), ("float16 overflow", np.full((n, 3), 7e4))):
            out.append(Case(reader, label, _npy(arr)))
        out.append(Case(reader, "huge count", _npy_claiming((10**9, 3))))
        out.append(Case(reader, "pickle", pickle.dumps(verts)))
    return out


def _fourdmatch_cases(rng, tmp: Path) -> list[Case]:
    good = dict(np.load(make_pair_npz(tmp / "good4d.npz", n=120)))
    cases = _byte_mutations("npz_4dmatch", _npz(good), rng)
    n = len(good["s_pc"])

    def variant(kind, **changes):
        arrays = {k: v for k, v in dict(good, **changes).items() if v is not None}
        cases.append(Case("npz_4dmatch", kind, _npz(arrays)))

    for key in ("s_pc", "t_pc", "s2t_flow", "rot", "trans"):
        variant(f"missing {key}", **{key: None})
        variant(f"{key} nan", **{key: np.where(np.arange(good[key].size).reshape(good[key].shape) == 1, np.nan,
                                                  good[key])})
        variant(f"{key} 1e30", **{key: good[key] * 0 + 1e30})
        variant(f"{key} complex", **{key: good[key] + 1j})
        variant(f"{key} wrong shape", **{key: good[key].reshape(-1)[:7]})
        variant(f"{key} str", **{key: good[key].astype(str)})
        variant(f"{key} object", **{key: good[key].astype(object)})
    variant("correspondences out of range", correspondences=np.array([[n + 10, 0]]))
    variant("correspondences odd size", correspondences=np.arange(5))
    variant("metric_index negative", metric_index=np.array([-3]))
    variant("overlap array", s_overlap_rate=np.arange(4.0))
    variant("has_gt_flow str", has_gt_flow=np.array("yes"))
    for label, pts in _degenerate(rng, n).items():
        variant(f"degenerate {label}", s_pc=pts, s2t_flow=np.zeros_like(pts))
    variant("duplicated points", s_pc=np.concatenate([good["s_pc"]] * 2), s2t_flow=np.concatenate([good["s2t_flow"]] * 2),
            correspondences=None, metric_index=None)
    members = {k: _npy(v) for k, v in good.items()}
    members["s_pc"] = _npy_claiming((10**9, 3))
    cases.append(Case("npz_4dmatch", "huge count", _npz_members(members)))
    return cases


def _lepard_cases(rng) -> list[Case]:
    src, tgt = sphere_points(80, rng), sphere_points(90, rng)
    match = np.stack([np.zeros(50, int), np.arange(50), np.arange(50) + 5], axis=1)
    good = {"src_pcd": src[None], "tgt_pcd": tgt[None], "match": match, "conf": np.linspace(0, 1, 50)}
    cases = _byte_mutations("npz_lepard", _npz(good), rng)

    def variant(kind, **changes):
        arrays = {k: v for k, v in dict(good, **changes).items() if v is not None}
        cases.append(Case("npz_lepard", kind, _npz(arrays)))

    for key in good:
        variant(f"missing {key}", **{key: None})
        variant(f"{key} str", **{key: good[key].astype(str)})
        variant(f"{key} object", **{key: good[key].astype(object)})
        variant(f"{key} complex", **{key: good[key] + 1j})
    variant("match out of range", match=match + 1000)
    variant("match negative", match=-match)
    variant("match float", match=match + 0.5)
    variant("match nan", match=np.where(match == 3, np.nan, match.astype(float)))
    variant("match 1-d", match=match[:, 1])
    variant("conf nan", conf=np.full(50, np.nan))
    variant("conf short", conf=np.ones(3))
    variant("src nan", src_pcd=np.full_like(src[None], np.nan))
    variant("no matches", match=np.zeros((0, 3), int), conf=np.zeros(0))
    variant("ir_mask short", ir_mask=np.ones(4))
    members = {k: _npy(v) for k, v in good.items()}
    members["match"] = _npy_claiming((10**9, 3))
    cases.append(Case("npz_lepard", "huge count", _npz_members(members)))
    return cases


def _deformation_cases(rng) -> list[Case]:
    from nonrigid.deformations import IDWDeformation, RigidDeformation

    rigid = RigidDeformation(torch.eye(3), torch.tensor([0.1, 0.0, 0.0]))
    buf = io.BytesIO()
    payload = {"class": "nonrigid.deformations:RigidDeformation", "state_dict": rigid.state_dict(), "init_kwargs": {},
               "diagnostics": {}}
    torch.save(payload, buf)
    cases = _byte_mutations("deformation", buf.getvalue(), rng)
    idw = IDWDeformation.from_anchors(torch.rand(10, 3), torch.rand(10, 3))
    cases.append(Case("deformation", "valid idw", _pt({"class": "nonrigid.deformations:IDWDeformation",
                                                       "state_dict": idw.state_dict(), "init_kwargs": idw.init_kwargs()})))
    for kind, bad in (("plain pickle", pickle.dumps({"class": 1})), ("pickle of a list", pickle.dumps([1, 2, 3]))):
        cases.append(Case("deformation", kind, bad))
    for kind, value in (("list", [1, 2]), ("tensor", torch.zeros(3)), ("no class", {"state_dict": {}}),
                        ("class int", {"class": 5, "state_dict": {}}),
                        ("class foreign", {"class": "subprocess:Popen", "state_dict": {}}),
                        ("class empty module", {"class": ":Popen", "state_dict": {}}),
                        ("class not deformation", {"class": "nonrigid.types:PointCloudPair", "state_dict": {}}),
                        ("class missing", {"class": "nonrigid.deformations:Nope", "state_dict": {}}),
                        ("state wrong shape", dict(payload, state_dict={"rot": torch.zeros(2, 2), "trans": torch.zeros(3)})),
                        ("state nan", dict(payload, state_dict={"rot": torch.full((3, 3), float("nan")),
                                                                "trans": torch.zeros(3)})),
                        ("state extra key", dict(payload, state_dict={**rigid.state_dict(), "x": torch.zeros(1)})),
                        ("state not a dict", dict(payload, state_dict=[1, 2])),
                        ("init_kwargs bogus", dict(payload, init_kwargs={"bogus": 1})),
                        ("init_kwargs list", dict(payload, init_kwargs=[1])),
                        ("diagnostics list", dict(payload, diagnostics=[1])),
                        ("another checkpoint", {"model": torch.nn.Linear(3, 3).state_dict(), "epoch": 1})):
        cases.append(Case("deformation", kind, _pt(value)))
    return cases


def _config_cases(rng) -> list[Case]:
    valid = b"matcher:\n  name: gt\nbackend:\n  name: rigid\nseed: 3\nio:\n  max_points: 500\n"
    cases = _byte_mutations("config", valid, rng)
    for kind, text in (("list at top", "- 1\n- 2\n"), ("scalar", "5\n"), ("unknown key", "bogus: 1\n"),
                       ("matcher not a mapping", "matcher: 5\n"), ("matcher without name", "matcher: {steps: 3}\n"),
                       ("seed str", "seed: many\n"), ("seed float", "seed: 1.5\n"), ("device", "device: tpu\n"),
                       ("io wrong type", "io: {max_points: lots}\n"), ("io unknown", "io: {bogus: 1}\n"),
                       ("eval nan", "eval: {acc_strict: .nan}\n"), ("python tag", "seed: !!python/object/apply:os.getpid []\n"),
                       ("tabs", "matcher:\n\tname: gt\n"), ("duplicate keys", "seed: 1\nseed: 2\n"),
                       ("deep nesting", "a: " + "[" * 200 + "]" * 200 + "\n"),
                       ("alias bomb", "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
                                      "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
                                      "e: [*d, *d, *d, *d, *d, *d, *d, *d, *d]\n"),
                       ("binary", "\xff\xfe seed: 1\n")):
        cases.append(Case("config", kind, text.encode("utf-8", "surrogateescape")))
    return cases


def generate_cases(tmp: Path) -> list[Case]:
    rng = np.random.default_rng(SEED)
    cases = []
    for reader in GEOMETRY_READERS:
        cases.extend(_geometry_cases(reader, rng))
    cases.extend(_fourdmatch_cases(rng, tmp))
    cases.extend(_lepard_cases(rng))
    cases.extend(_deformation_cases(rng))
    cases.extend(_config_cases(rng))
    return cases


# ------------------------------------------------------------------------------------------- the oracle


def _check_geometry_result(geo) -> None:
    pts = geo.points
    assert pts.ndim == 2 and pts.shape[1] == 3 and pts.dtype == np.float32 and len(pts) >= 10
    assert np.isfinite(pts).all()
    if geo.mesh is not None and geo.mesh.faces.size:
        assert geo.mesh.faces.min() >= 0 and geo.mesh.faces.max() < len(pts)


def _read(case: Case, path: Path, tmp: Path) -> None:
    """Read ``path`` with the case's reader; InputError propagates, a result is checked for correctness."""
    if case.reader in GEOMETRY_READERS:
        _check_geometry_result(read_geometry(path))
    elif case.reader == "npz_4dmatch":
        pair = load_4dmatch_npz(path)
        assert torch.isfinite(pair.src).all() and torch.isfinite(pair.tgt).all() and len(pair.src) >= 10
    elif case.reader == "npz_lepard":
        corr = read_lepard_matches(path)
        assert torch.isfinite(corr.src_points).all() and torch.isfinite(corr.confidence).all()
    elif case.reader == "config":
        assert isinstance(resolve_config(path), dict)
    elif case.reader == "deformation":  # through the command, which owns the exit-code mapping
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = main(["warp", "--deformation", str(path), "--input", str(tmp / "warp_input.npy"),
                         "--output", str(tmp / "warped.npy"), "--quiet"])
        lines = [line for line in err.getvalue().splitlines() if line.strip()]
        if code == 2:
            assert len(lines) == 1 and lines[0].startswith("error: "), lines
            raise InputError(path, lines[0])
        assert code == 0, (code, lines)
        assert np.isfinite(np.load(tmp / "warped.npy")).all()
    else:  # pragma: no cover
        raise AssertionError(case.reader)


class _Hang(Exception):
    pass


def _on_alarm(signum, frame):
    raise _Hang(f"no result after {HANG_SECONDS} s")


def run_case(case: Case, path: Path, tmp: Path) -> str:
    """'refused', 'ok', 'ok+warning', or 'FAIL: ...'."""
    path.write_bytes(case.data)
    huge = case.kind == "huge count"
    if huge:
        tracemalloc.start()
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.alarm(HANG_SECONDS)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _read(case, path, tmp)
        ours = [w for w in caught if issubclass(w.category, InputWarning)]
        foreign = [w for w in caught if not issubclass(w.category, (InputWarning, DeprecationWarning))
                   and "torch" not in w.filename]
        if foreign:
            return f"FAIL: raw warning {foreign[0].category.__name__}: {foreign[0].message}"
        outcome = "ok+warning" if ours else "ok"
    except InputError as exc:
        outcome = "refused" if "\n" not in str(exc) else f"FAIL: multi-line error {exc!r}"
    except _Hang as exc:
        outcome = f"FAIL: hang ({exc})"
    except Exception as exc:  # noqa: BLE001 - any other exception is what the fuzz looks for
        outcome = f"FAIL: {type(exc).__name__}: {str(exc)[:200]}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        if huge:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    if huge and peak > HUGE_PEAK_BYTES:
        outcome = f"FAIL: a header claiming 10^9 elements allocated {peak / 2**20:.0f} MiB"
    if huge and outcome != "refused":
        outcome = f"FAIL: a header claiming 10^9 elements was not refused ({outcome})"
    return outcome


# ------------------------------------------------------------------------------------------- the tests


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("fuzz")
    np.save(tmp / "warp_input.npy", sphere_points(50, np.random.default_rng(0)))
    return tmp


@pytest.fixture(scope="module")
def outcomes(fuzz_dir) -> list[tuple[Case, str]]:
    with warnings.catch_warnings():  # encoding NaN meshes makes trimesh and numpy complain; not under test
        warnings.simplefilter("ignore")
        cases = generate_cases(fuzz_dir)
    results = []
    for i, case in enumerate(cases):
        results.append((case, run_case(case, fuzz_dir / f"case{i:04d}{case.ext}", fuzz_dir)))
    table = {reader: Counter(o if not o.startswith("FAIL") else "FAIL" for c, o in results if c.reader == reader)
             for reader in READERS}
    (fuzz_dir / "fuzz_counts.json").write_text(json.dumps({r: dict(c) for r, c in table.items()}, indent=1))
    print("\nfuzz outcomes per reader:", json.dumps({r: dict(c) for r, c in table.items()}))
    return results


def test_every_hostile_input_is_refused_clearly_or_read_correctly(outcomes):
    failures = [f"{c.reader} / {c.kind}: {o}" for c, o in outcomes if o.startswith("FAIL")]
    assert not failures, f"{len(failures)} of {len(outcomes)} cases failed:\n" + "\n".join(failures[:40])
    assert len(outcomes) >= 300
    assert {c.reader for c, _ in outcomes} == set(READERS)


def test_fuzz_expectations_that_are_not_a_matter_of_taste(outcomes):
    """Valid files read; truncated, huge and coincident ones never do; NaN is dropped with a warning or refused."""
    by_kind = Counter()
    for case, outcome in outcomes:
        by_kind[(case.kind, outcome)] += 1
        if case.kind in ("valid", "valid idw", "duplicated points", "missing conf"):  # Lepard's conf is optional
            assert outcome == "ok", (case.reader, case.kind, outcome)
        if case.kind == "empty" and case.reader == "config":
            assert outcome == "ok+warning", outcome  # an empty YAML file is the defaults, said so
        elif case.kind in ("empty", "huge count", "degenerate identical", "degenerate within 1e-30", "1e30", "-1e30",
                         "all nan", "few points") or (case.kind.startswith("missing ") and case.kind != "missing conf"):
            assert outcome == "refused", (case.reader, case.kind, outcome)
        if case.kind in ("degenerate collinear", "degenerate planar") and case.reader in GEOMETRY_READERS:
            assert outcome == "ok+warning", (case.reader, case.kind, outcome)
        if case.kind == "nan" and case.reader in ("xyz", "txt", "npy", "pcd_ascii", "pcd_binary", "pcd_compressed"):
            assert outcome == "ok+warning", (case.reader, case.kind, outcome)  # a few NaN rows dropped, said so
    assert by_kind[("truncated", "refused")] > 0


#: A seeded sample of refused cases, each through the real CLI: exit 2, one line, no traceback.
CLI_SAMPLE = 6


def test_a_sample_through_the_command_line(outcomes, fuzz_dir):
    rng = np.random.default_rng(SEED + 1)
    refused = [(c, o) for c, o in outcomes if o == "refused" and c.reader in GEOMETRY_READERS + ("npz_4dmatch",)]
    picks = [refused[i] for i in rng.choice(len(refused), size=CLI_SAMPLE, replace=False)]
    warned = next(c for c, o in outcomes if o == "ok+warning" and c.reader == "npy")
    for i, (case, expected) in enumerate([*picks, (warned, "ok+warning")]):
        path = fuzz_dir / f"cli{i}{case.ext}"
        path.write_bytes(case.data)
        out = fuzz_dir / f"cli_out{i}"
        if case.reader == "npz_4dmatch":
            args = ["run", "--pair", path]
        else:
            args = ["run", "--source", path, "--target", fuzz_dir / "warp_input.npy"]
        code, _, stderr = run_cli(*args, "--out", out, "--matcher", "none", "--backend", "identity", "--no-preview")
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert "Traceback" not in stderr, stderr
        if expected == "refused":
            assert code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {path}"), (case.kind, code, stderr)
        else:
            assert code == 0 and all(line.startswith("warning: ") for line in lines), (case.kind, code, stderr)
