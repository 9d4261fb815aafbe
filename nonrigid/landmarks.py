"""User landmarks: read, checked and attached to a pair (``run --landmarks FILE``, ``register(landmarks=...)``).

A landmark says "source point i lands here". Each row is one landmark, in one of two forms (all rows of a
file in the same form):

- ``i j``: source point index i lands on target point index j (0-based, in the order the files are read);
- ``i x y z``: source point index i lands at the position (x, y, z), in the target file's coordinates.

Files:

- ``.txt`` / ``.csv``: one row per line, numbers separated by commas, semicolons or white space; ``#`` starts
  a comment; a first line that is not numbers (a header such as ``src,tgt``) is skipped.
- ``.npy``: a (K, 2) or (K, 4) numeric array.
- ``.json``: a list of rows (``[[12, 40], [77, 3]]`` or ``[[12, 0.1, 0.2, 0.3]]``), or an object whose
  ``"landmarks"`` key holds such a list.

In Python, ``register(..., landmarks=...)`` also takes an array: (K, 2) int source/target indices or
(K, 4) ``[src_idx, x, y, z]``. Bad input (a missing file, a wrong shape, a non-integer or out-of-range index,
NaN) is an :class:`~nonrigid.errors.InputError` naming the file and the row: ``run`` exits with code 2.

The pipeline uses them twice: the back-end gets them as correspondences of confidence 1 appended to the
matcher's (after the pruner, which never drops them), and the refinement holds each landmark vertex on its
target (:mod:`nonrigid.refine`).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .errors import InputError
from .types import Landmarks, PointCloudPair

__all__ = ["LANDMARK_EXTS", "read_landmarks", "landmark_rows", "resolve_landmarks", "attach_landmarks"]

LANDMARK_EXTS = (".txt", ".csv", ".npy", ".json")
_SPLIT = re.compile(r"[,;\s]+")


def read_landmarks(path: str | os.PathLike) -> np.ndarray:
    """The rows of a landmark file: (K, 2) or (K, 4) float64, checked for shape and finite values.

    Raises:
        InputError: naming ``path``: missing, unknown extension, unreadable, no rows, rows of different or wrong
            lengths, a value that is not a number, NaN or infinite values.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "landmarks file not found")
    ext = path.suffix.lower()
    if ext not in LANDMARK_EXTS:
        raise InputError(path, f"unsupported landmarks extension {ext or '(none)'!r}; expected one of "
                               f"{', '.join(LANDMARK_EXTS)}")
    if ext == ".npy":
        try:
            rows = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(path, f"not a readable .npy array ({(str(exc).splitlines() or [''])[0]})") from None
        return _check_rows(path, rows)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not a text file (byte {exc.start} is not UTF-8)") from None
    if ext == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
        if isinstance(data, dict):
            if "landmarks" not in data:
                raise InputError(path, "a JSON object must hold the rows under the key 'landmarks'")
            data = data["landmarks"]
        return _check_rows(path, _json_rows(path, data))
    return _check_rows(path, _text_rows(path, text))


def _text_rows(path: Path, text: str) -> np.ndarray:
    rows: list[list[float]] = []
    first = True
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if first:  # a header line
                first = False
                continue
            bad = next(f for f in fields if not _is_number(f))
            raise InputError(path, f"line {number}: {bad!r} is not a number") from None
        first = False
        if rows and len(values) != len(rows[0]):
            raise InputError(path, f"line {number}: {len(values)} values, but earlier rows have {len(rows[0])}")
        rows.append(values)
    if not rows:
        return np.zeros((0, 2))
    return np.asarray(rows, dtype=np.float64)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _json_rows(path: Path, data: Any) -> np.ndarray:
    if not isinstance(data, list):
        raise InputError(path, f"expected a list of rows, got {type(data).__name__}")
    for number, row in enumerate(data):
        if not isinstance(row, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row):
            raise InputError(path, f"row {number}: expected a list of numbers, got {json.dumps(row)[:60]}")
        if len(row) != len(data[0]):
            raise InputError(path, f"row {number}: {len(row)} values, but row 0 has {len(data[0])}")
    if not data:
        return np.zeros((0, 2))
    return np.asarray(data, dtype=np.float64)


def _check_rows(label: object, rows: Any) -> np.ndarray:
    rows = np.asarray(rows)
    if rows.dtype == object or not (np.issubdtype(rows.dtype, np.number) or rows.dtype == bool) \
            or np.iscomplexobj(rows):
        raise InputError(label, f"landmarks must be numbers, got dtype {rows.dtype}")
    if rows.ndim != 2 or rows.shape[1] not in (2, 4):
        raise InputError(label, f"expected rows of 2 numbers (source index, target index) or 4 (source index, x, y, "
                                f"z), got shape {rows.shape}")
    if rows.shape[0] == 0:
        raise InputError(label, "contains no landmarks")
    rows = rows.astype(np.float64)
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        raise InputError(label, f"row {int(np.flatnonzero(bad)[0])}: NaN or infinite values "
                                f"({int(bad.sum())} such row(s))")
    index_cols = [0, 1] if rows.shape[1] == 2 else [0]
    for col in index_cols:
        frac = rows[:, col] != np.round(rows[:, col])
        if frac.any():
            row = int(np.flatnonzero(frac)[0])
            what = "source" if col == 0 else "target"
            raise InputError(label, f"row {row}: {what} index {rows[row, col]:g} is not an integer")
    return rows


def landmark_rows(value: Any, label: str = "landmarks") -> tuple[np.ndarray, str]:
    """(rows (K, 2) or (K, 4) float64, a description) of a path or an array-like; InputError when bad."""
    if isinstance(value, (str, os.PathLike)):
        return read_landmarks(value), str(value)
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        rows = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise InputError(label, f"not an array of rows ({(str(exc).splitlines() or [''])[0]})") from None
    rows = _check_rows(label, rows)
    return rows, f"<array {tuple(rows.shape)}>"


def resolve_landmarks(rows: np.ndarray, pair: PointCloudPair, label: object = "landmarks",
                      source: str = "") -> Landmarks:
    """The :class:`~nonrigid.types.Landmarks` of checked ``rows`` on ``pair`` (its source and target as loaded).

    Raises:
        InputError: naming ``label``: a source index outside ``[0, N)`` or a target index outside ``[0, M)``.
    """
    num_src, num_tgt = int(pair.src.shape[0]), int(pair.tgt.shape[0])
    src_idx = rows[:, 0].astype(np.int64)
    out = (src_idx < 0) | (src_idx >= num_src)
    if out.any():
        row = int(np.flatnonzero(out)[0])
        raise InputError(label, f"row {row}: source index {src_idx[row]} is out of range (the source has {num_src} "
                                "points, indices 0.." f"{num_src - 1})")
    tgt = pair.tgt.detach()
    if rows.shape[1] == 2:
        tgt_idx = rows[:, 1].astype(np.int64)
        out = (tgt_idx < 0) | (tgt_idx >= num_tgt)
        if out.any():
            row = int(np.flatnonzero(out)[0])
            raise InputError(label, f"row {row}: target index {tgt_idx[row]} is out of range (the target has "
                                    f"{num_tgt} points, indices 0..{num_tgt - 1})")
        index = torch.as_tensor(tgt_idx, device=tgt.device)
        points = tgt.index_select(0, index)
    else:
        from .ops.knn import knn

        points = torch.as_tensor(rows[:, 1:], dtype=tgt.dtype, device=tgt.device)
        index = knn(points, tgt, k=1).idx[:, 0]
    return Landmarks(torch.as_tensor(src_idx, device=pair.src.device), points.clone(), index.long(), source)


def attach_landmarks(pair: PointCloudPair, value: Any, label: str = "landmarks") -> PointCloudPair:
    """``pair`` with the landmarks of ``value`` (a path or an array; None: ``pair`` unchanged).

    Landmarks index the points of a pair of two files (``run --source --target``); a 4DMatch ``.npz`` pair
    (whose points may be subsampled) takes none.
    """
    if value is None:
        return pair
    if pair.meta.get("format") == "4dmatch":
        raise InputError(label, "landmarks apply to a --source/--target pair, not to a 4DMatch .npz pair")
    rows, source = landmark_rows(value, label)
    where = value if isinstance(value, (str, os.PathLike)) else label
    landmarks = resolve_landmarks(rows, pair, where, source)
    return PointCloudPair(src=pair.src, tgt=pair.tgt, name=pair.name, src_mesh=pair.src_mesh, tgt_mesh=pair.tgt_mesh,
                          gt_s2t_flow=pair.gt_s2t_flow, gt_rot=pair.gt_rot, gt_trans=pair.gt_trans,
                          gt_correspondences=pair.gt_correspondences, metric_index=pair.metric_index,
                          meta={**pair.meta, "landmarks": source}, landmarks=landmarks)
