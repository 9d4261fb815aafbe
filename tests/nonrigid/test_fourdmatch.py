import numpy as np
import pytest
import torch

from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.fourdmatch import FilterConfig, filter_pairs, find_pairs, first_kept, rigid_residuals
from tests.helpers import make_pair_npz


def test_find_pairs_sorted_relative_names(tmp_path):
    for name in ("z/b.npz", "a/c.npz", "a/a.npz"):
        make_pair_npz(tmp_path / name, n=50)
    refs = find_pairs(tmp_path)
    assert [r.name for r in refs] == ["a/a.npz", "a/c.npz", "z/b.npz"]
    assert [r.name for r in find_pairs(str(tmp_path / "*" / "*.npz"))] == ["a/a.npz", "a/c.npz", "z/b.npz"]
    assert [r.name for r in find_pairs(tmp_path / "a" / "c.npz")] == ["c.npz"]
    with pytest.raises(InputError):
        find_pairs(tmp_path / "missing")


def test_rigid_residual_zero_for_rigid_motion():
    src = torch.randn(100, 3, dtype=torch.float64)
    angle = 0.7
    rot = torch.tensor([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]],
                       dtype=torch.float64)
    assert float(rigid_residuals(src, src @ rot.T + 0.3).max()) < 1e-9
    bent = src.clone()
    bent[:, 0] += 0.1 * bent[:, 2] ** 2
    assert float(rigid_residuals(src, bent).mean()) > 1e-3


def test_filter_keeps_nonrigid_and_writes_manifest(tmp_path):
    make_pair_npz(tmp_path / "d" / "s" / "rigid.npz", amplitude=0.0)
    make_pair_npz(tmp_path / "d" / "s" / "bent.npz", amplitude=0.1)
    rows = filter_pairs(find_pairs(tmp_path / "d"), FilterConfig(stat="mean", threshold=0.005), progress=False)
    kept = {r["pair"]: r["kept"] for r in rows}
    assert kept == {"s/bent.npz": True, "s/rigid.npz": False}
    out = tmp_path / "out"
    assert main(["filter", "--data", str(tmp_path / "d"), "--threshold", "0.005", "--out", str(out), "--quiet"]) == 0
    assert (out / "manifest.txt").read_text() == "s/bent.npz\n"
    manifest = tmp_path / "m.txt"
    manifest.write_text("s/rigid.npz\n")
    assert main(["filter", "--data", str(tmp_path / "d"), "--manifest", str(manifest), "--out", str(out),
                 "--quiet"]) == 0
    assert (out / "manifest.txt").read_text() == "s/rigid.npz\n"


def test_first_kept_reads_only_what_it_needs_and_agrees_with_filter_pairs(tmp_path):
    for i, amplitude in enumerate((0.0, 0.1, 0.1, 0.1)):
        make_pair_npz(tmp_path / "s" / f"p{i}.npz", n=200, seed=i, amplitude=amplitude)
    (tmp_path / "s" / "p9.npz").write_bytes(b"not a zip")
    refs = find_pairs(tmp_path)
    cfg = FilterConfig()
    twin = [r for r, row in zip(refs, filter_pairs(refs, cfg, progress=False)) if row["kept"]]
    kept, counts = first_kept(refs, 2, cfg)
    assert kept == twin[:2] and counts == {"examined": 3, "dropped": 1, "unreadable": 0}
    kept, counts = first_kept(refs, 10, cfg)
    assert kept == twin and counts == {"examined": 5, "dropped": 1, "unreadable": 1}
