"""benchmarks.grid_offsets: the matcher's grid_offsets option scored per pair and K, end to end on a tiny model."""

from __future__ import annotations

import json
import statistics

import pytest

from benchmarks.grid_offsets import main, summarise
from diffpcr.model import save_checkpoint
from tests.helpers import make_pair_npz, tiny_model


def test_summary_is_the_mean_per_group_and_k():
    rows = [{"group": "a", "offsets": 1, "IR": 10.0, "NFMR": 20.0, "num_correspondences": 5, "seconds": 1.0},
            {"group": "a", "offsets": 1, "IR": 30.0, "NFMR": 40.0, "num_correspondences": 7, "seconds": 3.0},
            {"group": "b", "offsets": 1, "IR": 50.0, "NFMR": 60.0, "num_correspondences": 9, "seconds": 2.0},
            {"group": "b", "offsets": 2, "IR": 70.0, "NFMR": 80.0, "num_correspondences": 18, "seconds": 4.0}]
    out = summarise(rows)
    assert out["a"]["1"] == {"IR": 20.0, "NFMR": 30.0, "num_correspondences": 6.0, "seconds": 2.0, "pairs": 2}
    assert out["all"]["1"]["IR"] == pytest.approx(statistics.fmean([10.0, 30.0, 50.0]))
    assert out["all"]["1"]["pairs"] == 3
    assert out["b"]["2"]["num_correspondences"] == 18.0 and set(out) == {"a", "b", "all"}


def test_command_writes_rows_per_pair_and_k(tmp_path, capsys):
    weights = save_checkpoint(tmp_path / "tiny.pt", tiny_model())
    for name in ("4dm_a", "4dlo_b"):
        (tmp_path / "val" / name).mkdir(parents=True)
        make_pair_npz(tmp_path / "val" / name / "pair.npz", n=400, seed=len(name))
    out = tmp_path / "offsets.json"
    assert main(["--data", str(tmp_path / "val"), "--offsets", "1,3", "--weights", str(weights), "--out", str(out),
                 "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert len(result["rows"]) == 4 and set(result["summary"]) == {"4dm", "4dlo", "all"}
    for pair in ("4dm_a/pair.npz", "4dlo_b/pair.npz"):
        one, three = (next(r for r in result["rows"] if r["pair"] == pair and r["offsets"] == k) for k in (1, 3))
        assert one["offset_counts"] is None and len(three["offset_counts"]) == 3
        assert three["offset_counts"][0] == one["num_correspondences"] <= three["num_correspondences"]
    assert main(["--data", str(tmp_path / "val"), "--offsets", "0", "--out", str(out)]) == 2
    assert "--offsets" in capsys.readouterr().err
    assert main(["--data", str(tmp_path / "none"), "--weights", str(weights), "--out", str(out)]) == 2


def test_support_settings_score_subsets_of_the_same_copies(tmp_path, capsys):
    """--support: each K > 1 scored again with the matches enough other copies repeat, from the same copies (so a
    setting's matches are a subset of its K's), one row per (pair, K, q), K = 1 once; bad fractions exit 2."""
    weights = save_checkpoint(tmp_path / "tiny.pt", tiny_model())
    (tmp_path / "val" / "4dm_a").mkdir(parents=True)
    make_pair_npz(tmp_path / "val" / "4dm_a" / "pair.npz", n=400, seed=3)
    out = tmp_path / "support.json"
    assert main(["--data", str(tmp_path / "val"), "--offsets", "1,3", "--support", "0,1", "--support-radius", "4",
                 "--weights", str(weights), "--out", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert [r["setting"] for r in result["rows"]] == ["1", "3", "3/q1"]
    assert list(result["summary"]["all"]) == ["1", "3", "3/q1"] and result["support_radius_voxels"] == 4.0
    every, kept = result["rows"][1], result["rows"][2]
    assert every["offset_counts"] == kept["offset_counts"] and kept["num_correspondences"] <= every["num_correspondences"]
    assert every["seconds"] >= result["rows"][0]["seconds"] > 0  # K = 3 times its three copies, K = 1 its first
    assert main(["--data", str(tmp_path / "val"), "--support", "2", "--out", str(out)]) == 2
    assert "--support" in capsys.readouterr().err
