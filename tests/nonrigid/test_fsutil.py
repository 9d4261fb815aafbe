"""File helpers: JSON-ready copies, fsynced JSON-lines appends, the input-file check; the device sync."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from nonrigid.devices import synchronize
from nonrigid.errors import InputError
from nonrigid.fsutil import append_jsonl, check_file, to_plain


@dataclass
class _Inner:
    scale: float = 0.5
    sizes: tuple = (1, 2)


@dataclass
class _Outer:
    name: str = "x"
    inner: _Inner = field(default_factory=_Inner)
    where: Path = Path("a/b.npz")


def test_to_plain_converts_every_kind_the_callers_pass():
    value = {
        "tensor": torch.tensor([[1.0, 2.0]]),
        "scalar_tensor": torch.tensor(3, dtype=torch.int64),
        "grad": torch.ones(2, requires_grad=True) * 2,
        "array": np.arange(3, dtype=np.int32),
        "np_float": np.float32(0.25),
        "np_int": np.int64(7),
        "np_bool": np.bool_(True),
        "path": Path("/tmp/x.npz"),
        "tuple": (1, (2.5, None)),
        "nan": float("nan"),
        "inf": -math.inf,
        "config": _Outer(),
        3: "int key",
        "other": object,
    }
    out = to_plain(value)
    assert out["tensor"] == [[1.0, 2.0]] and out["scalar_tensor"] == 3 and out["grad"] == [2.0, 2.0]
    assert out["array"] == [0, 1, 2] and type(out["array"][0]) is int
    assert type(out["np_float"]) is float and out["np_float"] == 0.25
    assert type(out["np_int"]) is int and out["np_bool"] is True
    assert out["path"] == "/tmp/x.npz"
    assert out["tuple"] == [1, [2.5, None]]
    assert math.isnan(out["nan"]) and out["inf"] == -math.inf
    assert out["config"] == {"name": "x", "inner": {"scale": 0.5, "sizes": [1, 2]}, "where": "a/b.npz"}
    assert out["3"] == "int key" and out["other"] == str(object)
    json.dumps(out)  # JSON-ready (NaN / Infinity as json writes them)
    assert to_plain(_Outer) == str(_Outer)  # a dataclass *class* is not converted field by field


def test_to_plain_output_loads_with_weights_only(tmp_path):
    """A deformation's diagnostics go through to_plain so that torch.load(weights_only=True) reads them."""
    diagnostics = {"loss": torch.tensor([0.5, 0.25]), "steps": np.int64(3), "ok": np.bool_(False),
                   "config": _Outer(), "where": Path("p")}
    torch.save({"diagnostics": to_plain(diagnostics)}, tmp_path / "d.pt")
    back = torch.load(tmp_path / "d.pt", weights_only=True)["diagnostics"]
    assert back == {"loss": [0.5, 0.25], "steps": 3, "ok": False,
                    "config": {"name": "x", "inner": {"scale": 0.5, "sizes": [1, 2]}, "where": "a/b.npz"}, "where": "p"}


def test_append_jsonl_appends_lines_and_leaves_the_file_alone_on_a_bad_row(tmp_path):
    path = tmp_path / "rows.jsonl"
    append_jsonl(path, {"a": 1})
    append_jsonl(path, {"b": [1.5, None]})
    assert [json.loads(line) for line in path.read_text().splitlines()] == [{"a": 1}, {"b": [1.5, None]}]
    before = path.read_bytes()
    with pytest.raises(TypeError):
        append_jsonl(path, {"c": object()})
    assert path.read_bytes() == before


def test_append_jsonl_fsyncs(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    append_jsonl(tmp_path / "x.jsonl", {"k": 1})
    assert len(synced) == 1


def test_check_file(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        check_file(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="is a folder"):
        check_file(tmp_path)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="file is empty"):
        check_file(empty)
    full = tmp_path / "full.ply"
    full.write_text("ply\n")
    assert check_file(str(full)) == full


def test_synchronize_accepts_devices_and_names():
    synchronize("cpu")
    synchronize(torch.device("cpu"))
    if torch.cuda.is_available():
        synchronize("cuda")


def _append_rows(path: str, tag: int, count: int) -> None:
    from nonrigid.fsutil import append_jsonl

    for i in range(count):
        append_jsonl(path, {"tag": tag, "i": i, "pad": "x" * 70000})  # far above any write buffer


def test_append_jsonl_from_two_processes_never_interleaves_lines(tmp_path):
    """Two processes appending long rows to one file (two lanes sharing a row cache): every line is whole, and
    read_results, which takes the same lock, reads them all."""
    import multiprocessing

    from nonrigid.evaluation import read_results

    path = tmp_path / "rows.jsonl"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_append_rows, args=(str(path), tag, 40)) for tag in (0, 1)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 81
    rows = [json.loads(line) for line in lines[:-1]]
    assert sorted((r["tag"], r["i"]) for r in rows) == [(t, i) for t in (0, 1) for i in range(40)]
    assert len(read_results(path)) == 80
