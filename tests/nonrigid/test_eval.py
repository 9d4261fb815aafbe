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


# --------------------------------------------------------------------- failures count in the headline


def _identity_of_file(path) -> dict:
    """What zero flow scores on a 4DMatch file, from its arrays alone (independent of nonrigid's metrics)."""
    import numpy as np

    with np.load(path) as d:
        src = d["s_pc"].astype(np.float64)
        gt = (src + d["s2t_flow"]) @ d["rot"].T + d["trans"].reshape(3) - src
    err = np.linalg.norm(gt, axis=1)  # zero flow: e = ‖f_gt‖, rel = 1
    return {"EPE": err.mean(), "AccS": 100.0 * np.mean(err < 0.025), "AccR": 100.0 * np.mean(err < 0.05),
            "Outlier": 100.0 * np.mean(err > 0)}


def _fail_pair(monkeypatch, name: str) -> None:
    from nonrigid.pipeline import Pipeline

    original = Pipeline.run

    def run(self, pair, seed=None):
        if pair.name == name:
            raise RuntimeError("injected failure")
        return original(self, pair, seed=seed)

    monkeypatch.setattr(Pipeline, "run", run)


def test_a_failed_pair_is_scored_as_the_identity_in_the_headline(tmp_path, monkeypatch):
    import numpy as np

    root = tmp_path / "4DMatch"
    for k in range(3):
        make_pair_npz(root / "seq" / f"cam1_000{k}_cam2_001{k}.npz", n=200, seed=k, amplitude=0.02 + 0.02 * k)
    failing = "seq/cam1_0001_cam2_0011.npz"
    _fail_pair(monkeypatch, failing)
    out = tmp_path / "out"
    summary = run_eval(str(root), resolve_config(matcher="gt", backend="rigid"), out, progress=False)
    rows = {r["pair"]: r for r in read_results(out / "results.jsonl")}
    assert rows[failing]["status"] == "error" and "injected failure" in rows[failing]["error"]
    ok = [r for r in rows.values() if r["status"] == "ok"]
    assert len(ok) == 2
    identity = _identity_of_file(root / failing)
    for key in ("EPE", "AccS", "AccR", "Outlier"):
        expected = (sum(r[key] for r in ok) + identity[key]) / 3
        assert summary[key] == pytest.approx(expected, rel=1e-5, abs=1e-9), key
    for key in ("EPE", "AccS", "AccR", "Outlier"):
        assert summary["successful_only"][key] == pytest.approx(np.mean([r[key] for r in ok])), key
    assert summary["EPE"] > summary["successful_only"]["EPE"]  # crashing does not pay
    assert rows[failing]["identity_metrics"]["EPE"] == pytest.approx(identity["EPE"], rel=1e-5)
    assert summary["failed"] == 1 and summary["failed_as_identity"] == 1 and summary["failed_unscorable"] == 0
    assert summary["headline_pairs"] == 3 and summary["successful_only"]["pairs"] == 2
    assert summary["vis"]["pairs"] == 3 and summary["chamfer_fallbacks"] == 0
    assert summary["IR"] == pytest.approx(np.mean([r["IR"] for r in ok]))  # matcher metrics: ran pairs only
    assert json.loads((out / "summary.json").read_text())["EPE"] == summary["EPE"]

    # An error row of an older version (no identity_metrics) is scored from its file at summary time.
    lines = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    for row in lines:
        row.pop("identity_metrics", None)
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    again = run_eval(str(root), resolve_config(matcher="gt", backend="rigid"), out, progress=False)
    assert again["EPE"] == pytest.approx(summary["EPE"]) and again["failed_as_identity"] == 1


def test_an_unreadable_pair_is_counted_unscorable_not_dropped_silently(folder, tmp_path):
    broken = "cat/cam1_0009_cam2_0019.npz"
    (folder / broken).write_bytes(b"broken")
    summary = run_eval(str(folder), resolve_config(backend="identity"), tmp_path / "o", progress=False)
    assert summary["failed"] == 1 and summary["failed_unscorable"] == 1 and summary["failed_as_identity"] == 0
    assert summary["unscorable_pairs"] == [broken] and summary["headline_pairs"] == 4
    # identity back-end: every scored pair is the identity, so the headline equals the successful-only mean
    assert summary["EPE"] == summary["successful_only"]["EPE"]


def test_summary_counts_chamfer_fallbacks_and_skips_nan_like_aggregate():
    from nonrigid.evaluation import summarize
    from nonrigid.metrics import aggregate

    nan = float("nan")
    rows = [
        {"pair": "a", "status": "ok", "EPE": 0.1, "AccS": 50.0, "AccR": 60.0, "Outlier": 10.0, "fallback": None,
         "vis": {"EPE": 0.1}, "occ": {"EPE": nan}},
        {"pair": "b", "status": "ok", "EPE": nan, "AccS": 70.0, "AccR": 80.0, "Outlier": 30.0,
         "fallback": "chamfer: 0 usable correspondence(s) < min_trusted_landmarks=3", "vis": None, "occ": None},
        {"pair": "c", "status": "ok", "EPE": 0.3, "AccS": None, "AccR": 70.0, "Outlier": 20.0,
         "vis": {"EPE": 0.3}, "occ": {"EPE": 0.5}},
        {"pair": "d", "status": "error", "error": "x", "identity_metrics": None},
    ]
    summary = summarize(rows, "gt", "ndp", {})
    agg = aggregate([{k: r.get(k) for k in ("EPE", "AccS", "occ")} for r in rows[:3]])
    assert summary["EPE"] == pytest.approx(0.2) == agg["EPE"]  # NaN skipped, not averaged into NaN
    assert summary["EPE_skipped"] == agg["EPE_skipped"] == 1
    assert summary["AccS"] == pytest.approx(60.0) == agg["AccS"] and summary["AccS_skipped"] == 1
    assert summary["occ"]["EPE"] == pytest.approx(0.5) == agg["occ"]["EPE"]
    assert summary["chamfer_fallbacks"] == 1
    assert summary["failed"] == 1 and summary["failed_unscorable"] == 1 and summary["unscorable_pairs"] == ["d"]
    json.dumps(summary, allow_nan=False)  # valid JSON: no NaN reached the summary


# ------------------------------------------------------------------ run --pair reproduces eval's row


@pytest.mark.parametrize("root", ["data", "data/seq"])
def test_run_pair_reproduces_its_row_of_eval(tmp_path, root):
    """`run --pair X` loads and seeds X as `eval` does, whichever folder eval was given."""
    from nonrigid.cli import main
    from nonrigid.pipeline import pair_run_seed

    path = make_pair_npz(tmp_path / "data" / "seq" / "cam1_0000_cam2_0010.npz", n=300, seed=4)
    # Every seeded step is on: the 250-point cap's subsample, the oracle's 60-match subset, the pruner's
    # null draws and the NDP fit.
    flags = ["--matcher", "gt", "--backend", "ndp", "--set", "io.max_points=250", "--set", "matcher.max_matches=60",
             "--set", "backend.levels=2", "--set", "backend.max_iters=5", "--seed", "3", "--quiet"]
    assert main(["eval", "--data", str(tmp_path / root), "--out", str(tmp_path / "eval"), *flags]) == 0
    (row,) = read_results(tmp_path / "eval" / "results.jsonl")
    assert row["status"] == "ok", row
    assert main(["run", "--pair", str(path), "--out", str(tmp_path / "run"), "--no-preview", *flags]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("EPE", "AccS", "AccR", "Outlier", "IR", "NFMR"):
        assert metrics[key] == pytest.approx(row[key], abs=1e-6), key
    for subset in ("vis", "occ"):
        for key in ("EPE", "AccS", "AccR", "Outlier"):
            assert metrics[subset][key] == pytest.approx(row[subset][key], abs=1e-6), (subset, key)
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["seed"] == row["seed"] == pair_run_seed("seq/cam1_0000_cam2_0010.npz", 3)
    assert report["seed_derivation"]["pair_key"] == "seq/cam1_0000_cam2_0010.npz"


# --------------------------------------------------------------- the thresholds are the config's


def _flow_metrics_by_hand(path, flow, strict, relaxed, outlier) -> dict:
    """AccS / AccR / Outlier of ``flow`` on a 4DMatch file, full set and visible subset, from the arrays alone."""
    import numpy as np

    with np.load(path) as d:
        src = d["s_pc"].astype(np.float64)
        gt = (src + d["s2t_flow"]) @ d["rot"].T + d["trans"].reshape(3) - src
        vis = np.zeros(len(src), bool)
        vis[d["correspondences"][:, 0]] = True
    err = np.linalg.norm(flow.astype(np.float64) - gt, axis=1)
    rel = err / (np.linalg.norm(gt, axis=1) + 1e-20)

    def scores(m):
        return {"EPE": err[m].mean(), "AccS": 100.0 * np.mean((err[m] < strict) | (rel[m] < strict)),
                "AccR": 100.0 * np.mean((err[m] < relaxed) | (rel[m] < relaxed)),
                "Outlier": 100.0 * np.mean(rel[m] > outlier)}

    return {"full": scores(np.ones(len(src), bool)), "vis": scores(vis)}


def test_eval_thresholds_come_from_the_config_and_default_to_the_papers(tmp_path):
    """`--set eval.acc_strict=...` (and acc_relaxed, outlier) reach the metrics, in `run` and `eval`; the
    defaults are the paper's 0.025 / 0.05 / 0.3, the thresholds of `flow_metrics` that were used before."""
    import numpy as np
    import torch

    from nonrigid.cli import main
    from nonrigid.metrics import registration_metrics

    path = make_pair_npz(tmp_path / "data" / "seq" / "cam1_0000_cam2_0010.npz", n=300, seed=2, amplitude=0.12)
    flags = ["--matcher", "gt", "--backend", "rigid", "--quiet"]
    custom = ["--set", "eval.acc_strict=0.5", "--set", "eval.acc_relaxed=0.8", "--set", "eval.outlier=0.05"]
    results = {}
    for name, overrides in (("default", []), ("custom", custom)):
        out = tmp_path / name
        assert main(["run", "--pair", str(path), "--out", str(out), "--no-preview", *flags, *overrides]) == 0
        results[name] = (json.loads((out / "metrics.json").read_text()), np.load(out / "flow.npy"))
    for name, thresholds in (("default", (0.025, 0.05, 0.3)), ("custom", (0.5, 0.8, 0.05))):
        metrics, flow = results[name]
        expected = _flow_metrics_by_hand(path, flow, *thresholds)
        for key in ("EPE", "AccS", "AccR", "Outlier"):
            # percentages exactly (a flipped point is 1/300); EPE to float32 rounding
            assert metrics[key] == pytest.approx(expected["full"][key], rel=1e-6, abs=1e-9), (name, key)
            assert metrics["vis"][key] == pytest.approx(expected["vis"][key], rel=1e-6, abs=1e-9), (name, "vis", key)
    default, custom_metrics = results["default"][0], results["custom"][0]
    for key in ("AccS", "AccR", "Outlier"):  # the pair is one where every threshold matters
        assert custom_metrics[key] != default[key], key
    assert custom_metrics["EPE"] == default["EPE"]

    # The default config gives exactly what flow_metrics' own defaults (the metrics before the fix) give.
    metrics, flow = results["default"]
    with np.load(path) as d:
        src = d["s_pc"].astype(np.float64)
        gt = (src + d["s2t_flow"]) @ d["rot"].T + d["trans"].reshape(3) - src
    before = registration_metrics(torch.as_tensor(flow), torch.as_tensor(gt), None)["full"]
    assert {k: metrics[k] for k in before} == pytest.approx(before, rel=1e-6, abs=1e-9)

    # eval reads the same config fields: its row scores with the custom thresholds.
    assert main(["eval", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "eval"), *flags, *custom]) == 0
    (row,) = read_results(tmp_path / "eval" / "results.jsonl")
    for key in ("AccS", "AccR", "Outlier"):
        assert row[key] == pytest.approx(custom_metrics[key], abs=1e-9), key


def test_row_cache_keeps_ok_rows_across_instances_and_drops_a_torn_line(tmp_path):
    """RowCache: an "ok" row put is found by a new instance on the same folder (stamped, counted); a row of another
    status is not stored; a torn last line (a kill mid-write) is dropped and the next append starts clean."""
    from nonrigid.evaluation import RowCache

    cache = RowCache(tmp_path / "c")
    cache.put({"key": "a", "status": "ok", "EPE": 0.5})
    cache.put({"key": "b", "status": "error", "error": "boom"})
    assert cache.computed == 2 and cache.get("b") is None
    with open(tmp_path / "c" / "rows.jsonl", "a") as fh:
        fh.write('{"key": "torn", "sta')
    again = RowCache(tmp_path / "c")
    row = again.get("a")
    assert row["EPE"] == 0.5 and "date" in row["measured"] and again.reused == 1
    assert again.get("torn") is None
    again.put({"key": "c", "status": "ok"})
    assert sorted(RowCache(tmp_path / "c").rows) == ["a", "c"]
