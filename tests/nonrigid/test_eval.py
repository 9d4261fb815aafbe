import json

import pytest

from nonrigid.evaluation import read_results, run_eval
from nonrigid.pipeline import resolve_config
from tests.helpers import make_pair_npz


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "split" / "4DMatch"
    for seq in ("bear", "cat"):
        for k in range(2):
            make_pair_npz(root / seq / f"cam1_000{k}_cam2_001{k}.npz", n=200, seed=k + 10 * len(seq))
    return root


def test_eval_writes_rows_and_summary(folder, tmp_path):
    cfg = resolve_config(matcher="gt", backend="rigid")
    summary = run_eval(str(folder), cfg, tmp_path / "out", progress=False)
    rows = read_results(tmp_path / "out" / "results.jsonl")
    assert [r["pair"] for r in rows] == sorted(r["pair"] for r in rows)
    assert rows[0]["pair"] == "bear/cam1_0000_cam2_0010.npz"
    assert summary["pairs"] == 4 and summary["failed"] == 0
    for key in ("EPE", "AccS", "AccR", "Outlier", "vis", "occ", "IR", "NFMR", "seconds_per_pair", "matcher",
                "backend", "config"):
        assert key in summary
    assert summary["IR"] == pytest.approx(100.0)
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk["pairs"] == 4


def test_eval_resumes_without_repeating_or_losing_rows(folder, tmp_path):
    cfg = resolve_config(backend="identity")
    out = tmp_path / "out"
    run_eval(str(folder), cfg, out, progress=False, limit=2)  # "killed" after two pairs
    with open(out / "results.jsonl", "a") as fh:
        fh.write('{"pair": "cat/cam1_0000_cam2_0010.npz", "sta')  # torn line from a kill mid-write
    summary = run_eval(str(folder), cfg, out, progress=False)
    rows = read_results(out / "results.jsonl")
    names = [r["pair"] for r in rows]
    assert len(names) == 4 and len(set(names)) == 4
    assert summary["pairs"] == 4 and summary["failed"] == 0
    first = (out / "results.jsonl").read_text()
    run_eval(str(folder), cfg, out, progress=False)  # nothing left to do: file unchanged
    assert (out / "results.jsonl").read_text() == first


def test_eval_records_failed_pair_and_goes_on(folder, tmp_path):
    (folder / "cat" / "cam1_0009_cam2_0019.npz").write_bytes(b"broken")
    summary = run_eval(str(folder), resolve_config(backend="identity"), tmp_path / "o", progress=False)
    rows = read_results(tmp_path / "o" / "results.jsonl")
    failed = [r for r in rows if r["status"] == "error"]
    assert len(failed) == 1 and "not a valid .npz" in failed[0]["error"]
    assert summary["failed"] == 1 and summary["pairs"] == 5


def test_eval_manifest_selects_pairs(folder, tmp_path):
    manifest = tmp_path / "keep.txt"
    manifest.write_text("# 4DMatch-F\nbear/cam1_0001_cam2_0011.npz\ncat/cam1_0000_cam2_0010.npz\n")
    summary = run_eval(str(folder), resolve_config(backend="identity"), tmp_path / "o", manifest=str(manifest),
                       progress=False)
    assert summary["pairs"] == 2 and "manifest_hash" in summary


def test_eval_refuses_pairs_without_ground_truth(folder, tmp_path):
    import numpy as np

    path = folder / "bear" / "cam1_0000_cam2_0010.npz"
    np.savez(path.with_name("cam1_0005_cam2_0015.npz"), **dict(np.load(path)), has_gt_flow=np.asarray(False))
    run_eval(str(folder), resolve_config(backend="identity"), tmp_path / "o", progress=False)
    rows = {r["pair"]: r for r in read_results(tmp_path / "o" / "results.jsonl")}
    assert rows["bear/cam1_0005_cam2_0015.npz"]["status"] == "error"
    assert "no ground-truth flow" in rows["bear/cam1_0005_cam2_0015.npz"]["error"]


def _comparable(rows: list[dict]) -> dict:
    """Rows by pair, without what differs between two runs of the same work (seconds, timings)."""
    drop = {"wall_s", "seconds", "timings"}
    return {r["pair"]: {k: v for k, v in r.items() if k not in drop} for r in rows}


def test_eval_killed_at_a_random_moment_and_resumed_equals_an_uninterrupted_run(tmp_path):
    import subprocess
    import sys

    import numpy as np

    from tests.helpers import REPO, kill_at_a_random_moment

    data = tmp_path / "data"
    for k in range(12):
        make_pair_npz(data / "seq" / f"cam1_{k:04d}_cam2_{k + 10:04d}.npz", n=300, seed=k)
    args = ["--data", str(data), "--matcher", "gt", "--backend", "rigid", "--quiet"]
    cmd = [sys.executable, str(REPO / "run_pipeline.py"), "eval"]
    subprocess.run([*cmd, *args, "--out", str(tmp_path / "straight")], check=True, timeout=600)

    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, *args, "--out", str(out)])
    kill_at_a_random_moment(proc, out / "results.jsonl", np.random.default_rng(7), max_rows=5, max_pause_s=0.05)
    assert proc.returncode == -9, "the eval finished before it could be killed"  # 7+ pairs were left to do
    assert len(read_results(out / "results.jsonl")) < 12
    subprocess.run([*cmd, *args, "--out", str(out)], check=True, timeout=600)  # resume

    straight = read_results(tmp_path / "straight" / "results.jsonl")
    resumed = read_results(out / "results.jsonl")
    assert len(resumed) == 12 and len({r["pair"] for r in resumed}) == 12  # every pair exactly once
    assert _comparable(resumed) == _comparable(straight)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 12 and summary["EPE"] == json.loads((tmp_path / "straight" / "summary.json").read_text())["EPE"]
