"""Readers and writers for point-cloud files in plain numpy, and header checks for mesh files.

``.pcd`` (ascii, binary and binary_compressed) and ``.xyz`` are read here rather than through
Open3D, so that loading a cloud needs no system library (Open3D's wheel links ``libusb-1.0``).
The PLY, OFF and binary STL checks read only a file's header and size: they catch a truncated file
and a header that claims more elements than the file can hold *before* a mesh reader allocates
anything, and give the counts that the loaded mesh must match.

Every function raises :class:`nonrigid.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["read_pcd", "write_pcd", "read_xyz", "lzf_decompress", "MeshHeader", "check_mesh_header"]

#: A header longer than this is not a header (real PCD/PLY/OFF headers are a few hundred bytes).
MAX_HEADER_BYTES = 1 << 16

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def _read_header_lines(path: Path, data: bytes, last_key: bytes) -> tuple[list[str], int]:
    """Text lines up to and including the one starting with ``last_key``; and the offset after it."""
    offset, lines = 0, []
    while True:
        end = data.find(b"\n", offset)
        if end < 0 or end > MAX_HEADER_BYTES:
            raise InputError(path, f"header has no {last_key.decode()} line (truncated or not this format)")
        raw = data[offset:end]
        offset = end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(path, "header is not text (not this format, or a corrupted file)") from None
        if line and not line.startswith("#"):
            lines.append(line)
            if raw.lstrip().upper().startswith(last_key):
                return lines, offset


def _int(path: Path, text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(path, f"{what} is not an integer: {text!r}") from None
    if value < 0:
        raise InputError(path, f"{what} is negative: {value}")
    return value


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z fields of a PCD file (v0.5-0.7; ascii, binary or binary_compressed) as (N, 3) float64."""
    path = Path(path)
    data = path.read_bytes()
    lines, offset = _read_header_lines(path, data, b"DATA")
    header: dict[str, list[str]] = {}
    for line in lines:
        key, *values = line.split()
        if key.upper() in _PCD_KEYS:
            header[key.upper()] = values
    fields = header.get("FIELDS", [])
    for key in ("x", "y", "z"):
        if key not in fields:
            raise InputError(path, f"PCD header has no field {key!r} (FIELDS {' '.join(fields)})")
    num_fields = len(fields)
    sizes = [_int(path, s, "SIZE") for s in header.get("SIZE", [])]
    types = [t.upper() for t in header.get("TYPE", [])]
    counts = [_int(path, c, "COUNT") for c in header.get("COUNT", ["1"] * num_fields)]
    if not (len(sizes) == len(types) == len(counts) == num_fields):
        raise InputError(path, "PCD header's FIELDS, SIZE, TYPE and COUNT do not have the same length")
    dtypes = []
    for name, size, kind, count in zip(fields, sizes, types, counts):
        if (kind, size) not in _PCD_TYPES:
            raise InputError(path, f"PCD field {name!r} has an unknown TYPE {kind} / SIZE {size}")
        if name in ("x", "y", "z") and count != 1:
            raise InputError(path, f"PCD field {name!r} has COUNT {count}; expected 1")
        dtypes.append(_PCD_TYPES[(kind, size)])
    width = _int(path, (header.get("WIDTH") or ["0"])[0], "WIDTH")
    height = _int(path, (header.get("HEIGHT") or ["1"])[0], "HEIGHT")
    num_points = _int(path, (header.get("POINTS") or [str(width * height)])[0], "POINTS")
    if num_points != width * height:
        raise InputError(path, f"PCD header says POINTS {num_points} but WIDTH x HEIGHT is {width * height}")
    mode = (header.get("DATA") or [""])[0].lower()
    record_bytes = sum(s * c for s, c in zip(sizes, counts))
    body = memoryview(data)[offset:]

    if mode == "ascii":
        # one line per point; columns are the fields with their counts
        columns = _ascii_rows(path, bytes(body), num_points, sum(counts))
        starts = np.cumsum([0] + counts[:-1])
        xyz = np.stack([columns[:, starts[fields.index(k)]] for k in ("x", "y", "z")], axis=1)
        return xyz
    if mode == "binary":
        needed = num_points * record_bytes
        if len(body) < needed:
            raise InputError(path, f"truncated: the header declares {num_points} points ({needed} bytes of data) "
                                   f"but the file holds {len(body)} bytes after the header")
        record = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts))])
        table = np.frombuffer(body, dtype=record, count=num_points)
        return np.stack([table[f"f{fields.index(k)}"][:, 0] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    if mode == "binary_compressed":
        if len(body) < 8:
            raise InputError(path, "truncated: binary_compressed data has no size words")
        compressed_size, raw_size = struct.unpack("<II", body[:8])
        if raw_size != num_points * record_bytes:
            raise InputError(path, f"compressed data unpacks to {raw_size} bytes; {num_points} points need "
                                   f"{num_points * record_bytes}")
        if compressed_size > len(body) - 8:
            raise InputError(path, f"truncated: {compressed_size} compressed bytes declared, {len(body) - 8} present")
        raw = lzf_decompress(bytes(body[8:8 + compressed_size]), raw_size, path)
        # binary_compressed stores each field's column contiguously (all x, then all y, ...)
        xyz, start = {}, 0
        for name, dt, count, size in zip(fields, dtypes, counts, sizes):
            length = num_points * count * size
            if name in ("x", "y", "z"):
                xyz[name] = np.frombuffer(raw, dtype=dt, count=num_points, offset=start)
            start += length
        return np.stack([xyz[k] for k in ("x", "y", "z")], axis=1).astype(np.float64)
    raise InputError(path, f"PCD DATA must be ascii, binary or binary_compressed, got {mode!r}")


def _ascii_rows(path: Path, text: bytes, num_rows: int, num_cols: int) -> np.ndarray:
    """(num_rows, num_cols) float64 from whitespace-separated text rows; InputError unless exactly that."""
    rows = [line.split() for line in text.splitlines() if line.strip()]
    if len(rows) != num_rows:
        what = "truncated" if len(rows) < num_rows else "inconsistent"
        raise InputError(path, f"{what}: the header declares {num_rows} points but the file holds {len(rows)} rows")
    if any(len(r) < num_cols for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) < num_cols)
        raise InputError(path, f"row {bad + 1} has {len(rows[bad])} values; expected {num_cols}")
    try:
        return np.array([r[:num_cols] for r in rows], dtype=np.float64).reshape(num_rows, num_cols)
    except ValueError as exc:
        raise InputError(path, f"not numbers ({exc})") from None


def lzf_decompress(src: bytes, out_size: int, path: object = None) -> bytes:
    """Inflate LZF data (the format of liblzf, used by PCD binary_compressed) to exactly ``out_size`` bytes.

    Each control byte ``c`` starts either a literal run (``c < 32``: the next ``c + 1`` bytes) or a
    back reference (length ``c >> 5``, plus one more byte when that is 7, plus 2; distance from
    the low 5 bits and the next byte, plus 1). Malformed data raises InputError, never reads or
    writes out of bounds.
    """
    out = bytearray()
    pos, end = 0, len(src)
    while pos < end:
        ctrl = src[pos]
        pos += 1
        if ctrl < 32:
            run = ctrl + 1
            if pos + run > end or len(out) + run > out_size:
                raise InputError(path, "corrupted compressed data (a literal run overruns)")
            out += src[pos:pos + run]
            pos += run
            continue
        length = ctrl >> 5
        if length == 7:
            if pos >= end:
                raise InputError(path, "corrupted compressed data (cut inside a back reference)")
            length += src[pos]
            pos += 1
        if pos >= end:
            raise InputError(path, "corrupted compressed data (cut inside a back reference)")
        distance = ((ctrl & 0x1F) << 8) + src[pos] + 1
        pos += 1
        length += 2
        start = len(out) - distance
        if start < 0 or len(out) + length > out_size:
            raise InputError(path, "corrupted compressed data (a back reference points outside the data)")
        if distance >= length:
            out += out[start:start + length]
        else:  # an overlapping reference repeats the last ``distance`` bytes
            pattern = bytes(out[start:])
            out += (pattern * (length // distance + 1))[:length]
    if len(out) != out_size:
        raise InputError(path, f"corrupted compressed data (unpacks to {len(out)} of {out_size} bytes)")
    return bytes(out)


def write_pcd(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N, 3) points as a binary PCD v0.7 file (float32 x y z), the layout Open3D writes too."""
    points = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
              f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {len(points)}\nDATA binary\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(points.tobytes())


def read_xyz(path: str | os.PathLike) -> np.ndarray:
    """An ``.xyz`` file (one point per line: ``x y z`` and optionally more columns) as (N, 3) float64."""
    path = Path(path)
    text = path.read_bytes()
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith(b"#")]
    if not rows:
        raise InputError(path, "contains no points")
    return _ascii_rows(path, b"\n".join(b" ".join(r[:3]) for r in rows), len(rows), 3)


@dataclass
class MeshHeader:
    """Element counts a mesh file's header declares (PLY: every element; OFF: vertex and face)."""

    counts: dict = field(default_factory=dict)


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def check_mesh_header(path: str | os.PathLike) -> MeshHeader:
    """Check that a .ply, .off or binary .stl file is long enough for the counts its header declares.

    Returns the declared counts (vertex and face for PLY/OFF; face for binary STL), which the
    loaded mesh must then match. Other extensions return no counts.
    """
    path = Path(path)
    ext = path.suffix.lower()
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(MAX_HEADER_BYTES + 1)
    if ext == ".ply":
        return _check_ply(path, head, size)
    if ext == ".off":
        return _check_off(path, head, size)
    if ext == ".stl" and not head[:80].lstrip().lower().startswith(b"solid") and size >= 84:
        (num_faces,) = struct.unpack("<I", head[80:84])
        if size < 84 + 50 * num_faces:
            raise InputError(path, f"truncated: the header declares {num_faces} triangles ({84 + 50 * num_faces} "
                                   f"bytes) but the file has {size} bytes")
        return MeshHeader({"face": num_faces})
    return MeshHeader()


def _check_ply(path: Path, head: bytes, size: int) -> MeshHeader:
    if not head.startswith(b"ply"):
        raise InputError(path, "not a PLY file (does not start with 'ply')")
    lines, offset = _read_header_lines(path, head, b"END_HEADER")
    fmt = next((line.split() for line in lines if line.startswith("format")), None)
    if not fmt or len(fmt) < 2 or fmt[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, "PLY header has no valid 'format' line")
    elements: list[list] = []  # [name, count, fixed bytes per row, bytes of list counts per row]
    for line in lines:
        words = line.split()
        if words[0] == "element" and len(words) >= 3:
            elements.append([words[1], _int(path, words[2], f"element {words[1]} count"), 0, 0])
        elif words[0] == "property" and elements:
            if len(words) >= 5 and words[1] == "list":
                # a face's vertex list has at least 3 entries (a polygon); other lists may be empty
                min_items = 3 if elements[-1][0] == "face" and words[4] in ("vertex_index", "vertex_indices") else 0
                elements[-1][3] += _PLY_SIZES.get(words[2], 1) + min_items * _PLY_SIZES.get(words[3], 1)
            elif len(words) >= 3:
                elements[-1][2] += _PLY_SIZES.get(words[1], 1)
    body = size - offset
    counts = {name: count for name, count, _, _ in elements}
    declared = ", ".join(f"{c} {n}" for n, c in counts.items())
    if fmt[1] == "ascii":
        # at least one line per element row; the file's size bounds the number of lines
        rows = sum(counts.values())
        if rows > body // 2 + 1:  # a row is at least one character and a newline
            raise InputError(path, f"truncated: the header declares {declared} ({rows} rows) but only {body} bytes "
                                   "follow it")
        with open(path, "rb") as fh:
            fh.seek(offset)
            num_lines = sum(1 for line in fh if line.strip())
        if num_lines < rows:
            raise InputError(path, f"truncated: the header declares {declared} ({rows} rows) but {num_lines} rows "
                                   "follow it")
    else:
        needed = sum(count * (fixed + lists) for _, count, fixed, lists in elements)
        if needed > body:
            raise InputError(path, f"truncated: the header declares {declared} (at least {needed} bytes) but "
                                   f"{body} bytes follow it")
    return MeshHeader(counts)


def _check_off(path: Path, head: bytes, size: int) -> MeshHeader:
    words = []
    for raw in head.splitlines():
        line = raw.split(b"#")[0].strip()
        if line:
            words.extend(line.split())
        if len(words) >= 4:
            break
    if not words or not words[0].upper().endswith(b"OFF"):
        raise InputError(path, "not an OFF file (does not start with 'OFF')")
    tail = words[1:4] if words[0].upper() == b"OFF" else []
    if len(tail) < 2:
        return MeshHeader()
    try:
        num_vertices, num_faces = int(tail[0]), int(tail[1])
    except ValueError:
        raise InputError(path, "OFF header's counts are not integers") from None
    if num_vertices < 0 or num_faces < 0:
        raise InputError(path, "OFF header's counts are negative")
    # each vertex needs at least "x y z\n" (6 bytes), each face "3 a b c\n" (8 bytes)
    if 6 * num_vertices + 8 * num_faces > size:
        raise InputError(path, f"truncated: the header declares {num_vertices} vertices and {num_faces} faces "
                               f"but the file has only {size} bytes")
    return MeshHeader({"vertex": num_vertices, "face": num_faces})
