"""`eval --shard I/N` and `eval --merge`: a benchmark split across processes or machines gives one process's
results.jsonl and summary.json."""

import json

import pytest

from nonrigid.cli import main
from nonrigid.evaluation import parse_shard, read_results, shard_from_env, shard_refs
from tests.helpers import make_pair_npz

FAST = ["--matcher", "gt", "--backend", "rigid", "--quiet"]
TIMING_ROW_KEYS = {"wall_s", "seconds", "timings"}
TIMING_SUMMARY_KEYS = {"seconds_per_pair"}
BROKEN = "seq/cam1_0009_cam2_0019.npz"


@pytest.fixture
def data(tmp_path):
    root = tmp_path / "data"
    for k in range(5):
        make_pair_npz(root / "seq" / f"cam1_{k:04d}_cam2_{k + 10:04d}.npz", n=200, seed=k, amplitude=0.02 + 0.01 * k)
    (root / BROKEN).write_bytes(b"broken")  # an error row travels through the merge too (unscorable)
    return root


def _eval(data, out, *flags) -> int:
    return main(["eval", "--data", str(data), "--out", str(out), *FAST, *flags])


def _rows_without_timings(path) -> dict:
    return {r["pair"]: {k: v for k, v in r.items() if k not in TIMING_ROW_KEYS} for r in read_results(path)}


def _pair_names(data) -> list[str]:
    return sorted(p.relative_to(data).as_posix() for p in data.rglob("*.npz"))


def test_shard_values():
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4) and parse_shard(" 1 / 2 ") == (1, 2)
    assert [r for r in shard_refs(list("abcde"), 1, 2)] == ["b", "d"]  # index % N == I over the sorted list
    assert shard_from_env({}) is None and shard_from_env({"WORLD_SIZE": "1", "RANK": "0"}) is None
    assert shard_from_env({"WORLD_SIZE": "4", "RANK": "2"}) == (2, 4)


@pytest.mark.parametrize("value", ["2/2", "-1/2", "1/0", "0/0", "a/b", "1", "0/2/3", "1-2", ""])
def test_a_bad_shard_value_exits_2_with_one_line(data, tmp_path, capsys, value):
    assert _eval(data, tmp_path / "out", f"--shard={value}") == 2  # the = form: argparse takes -1/2 for an option
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --shard: expected I/N with 0 <= I < N"), err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())  # nothing was run


def test_shard_and_merge_together_exit_2(data, tmp_path, capsys):
    assert _eval(data, tmp_path / "out", "--shard", "0/2", "--merge") == 2
    assert "not both" in capsys.readouterr().err


def test_two_shards_merged_equal_one_process(data, tmp_path, monkeypatch):
    assert _eval(data, tmp_path / "single") == 0
    out = tmp_path / "sharded"
    assert _eval(data, out, "--shard", "0/2") == 0
    monkeypatch.setenv("WORLD_SIZE", "2")  # as torchrun starts rank 1: no --shard, the rank's shard is taken
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert _eval(data, out) == 0
    names = _pair_names(data)
    for index in (0, 1):
        shard_rows = read_results(out / f"shard-{index}-of-2" / "results.jsonl")
        assert [r["pair"] for r in shard_rows] == names[index::2]
        record = json.loads((out / f"shard-{index}-of-2" / "shard.json").read_text())
        assert record["shard"] == f"{index}/2" and record["pairs_total"] == 6
    assert not (out / "summary.json").exists()  # the merge is a separate step

    assert _eval(data, out, "--merge") == 0  # the torchrun environment does not matter to --merge
    single = json.loads((tmp_path / "single" / "summary.json").read_text())
    merged = json.loads((out / "summary.json").read_text())
    assert set(merged) == set(single)
    for key in set(single) - TIMING_SUMMARY_KEYS:
        assert merged[key] == single[key], key
    assert merged["pairs"] == 6 and merged["failed"] == 1 and merged["unscorable_pairs"] == [BROKEN]
    assert _rows_without_timings(out / "results.jsonl") == _rows_without_timings(tmp_path / "single" / "results.jsonl")
    assert [r["pair"] for r in read_results(out / "results.jsonl")] == names  # one process's order
    record = json.loads((out / "merge.json").read_text())
    assert record["shards"] == 2 and record["pairs"] == 6

    first = (out / "summary.json").read_text()
    assert _eval(data, out, "--merge") == 0  # merging again gives the same
    assert json.loads((out / "summary.json").read_text()) == json.loads(first)


def test_merge_with_a_missing_shard_names_it_and_its_pairs(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert _eval(data, out, "--shard", "0/3") == 0
    assert _eval(data, out, "--shard", "2/3") == 0
    capsys.readouterr()
    assert _eval(data, out, "--merge") == 2
    err = capsys.readouterr().err.strip().splitlines()
    names = _pair_names(data)
    assert len(err) == 1 and "shard 1/3 (no folder shard-1-of-3)" in err[0], err
    assert all(name in err[0] for name in names[1::3]) and names[0] not in err[0]
    assert not (out / "summary.json").exists() and not (out / "results.jsonl").exists()  # nothing was merged

    # An unfinished shard (killed before its last row) is named with the pairs it lacks; resuming it finishes it.
    assert _eval(data, out, "--shard", "1/3") == 0
    path = out / "shard-2-of-3" / "results.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-1]))
    assert _eval(data, out, "--merge") == 2
    err = capsys.readouterr().err
    assert "shard 2/3 (1 of its 2 pairs have no row): " + names[5] in err
    assert _eval(data, out, "--shard", "2/3") == 0  # resume: only the missing pair is run
    assert [r["pair"] for r in read_results(path)] == names[2::3]
    assert _eval(data, out, "--merge") == 0
    assert json.loads((out / "summary.json").read_text())["pairs"] == 6


def test_shards_with_different_configs_refuse_to_merge(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert _eval(data, out, "--shard", "0/2") == 0
    assert _eval(data, out, "--shard", "1/2", "--seed", "5") == 0
    capsys.readouterr()
    assert _eval(data, out, "--merge") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shards 0/2 and 1/2 ran with different configs (seed=0 vs 5)" in err[0], err
    assert not (out / "summary.json").exists()


def test_merge_refuses_another_config_or_pair_list_than_the_shards(data, tmp_path, capsys):
    out = tmp_path / "out"
    for index in (0, 1):
        assert _eval(data, out, "--shard", f"{index}/2") == 0
    capsys.readouterr()
    assert main(["eval", "--data", str(data), "--out", str(out), "--matcher", "gt", "--backend", "identity",
                 "--quiet", "--merge"]) == 2
    assert "backend.name='rigid' vs 'identity'" in capsys.readouterr().err
    assert _eval(data, out, "--merge", "--limit", "4") == 2
    assert "another pair list" in capsys.readouterr().err
    # A shard resumed with other options is refused too, before it runs anything.
    assert _eval(data, out, "--shard", "1/2", "--seed", "5") == 2
    assert "this shard was started with another config (seed=0 vs 5)" in capsys.readouterr().err


def test_shards_run_side_by_side_and_merge_waits_for_them(data, tmp_path, capsys):
    from nonrigid.fsutil import folder_lock

    out = tmp_path / "out"
    assert _eval(data, out, "--shard", "0/2") == 0
    (out / "shard-1-of-2").mkdir()
    with folder_lock(out / "shard-1-of-2", "eval --shard 1/2"):  # shard 1 "running": shard 0 is not held up
        assert _eval(data, out, "--shard", "0/2") == 0
        capsys.readouterr()
        assert _eval(data, out, "--merge") == 2
        assert "shard 1/2 is still running" in capsys.readouterr().err


def test_shards_refuse_an_out_holding_a_plain_evals_results(data, tmp_path, capsys):
    assert _eval(data, tmp_path / "out") == 0
    capsys.readouterr()
    assert _eval(data, tmp_path / "out", "--shard", "0/2") == 2
    assert "eval without --shard" in capsys.readouterr().err


def test_more_shards_than_pairs(tmp_path):
    make_pair_npz(tmp_path / "data" / "seq" / "cam1_0000_cam2_0010.npz", n=200, seed=0)
    out = tmp_path / "out"
    assert _eval(tmp_path / "data", out, "--shard", "1/2") == 0  # no pair: nothing to do, not a failure
    assert _eval(tmp_path / "data", out, "--merge") == 2  # shard 0 missing
    assert _eval(tmp_path / "data", out, "--shard", "0/2") == 0
    assert _eval(tmp_path / "data", out, "--merge") == 0
