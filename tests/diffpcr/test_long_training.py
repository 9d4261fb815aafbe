"""Long training over many runs: continuing from exported weights with the schedule resumed, cumulative hours in
the state, checkpoints and logs, the export that replaces weights only when validation improves, and the curve."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from diffpcr.export import export_if_better, export_weights, main as export_main, sha256
from diffpcr.model import load_checkpoint
from diffpcr.train import TrainOptions, train
from nonrigid.errors import InputError
from tests.helpers import tiny_config


def rows(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(data, tmp_path_factory):
    """Two epochs (4 steps) of a tiny run, exported: the 'shipped weights' of these tests."""
    out = tmp_path_factory.mktemp("first")
    cfg = tiny_config(train={"epochs": 2, "lr_decay": 0.5})
    train(cfg, TrainOptions(data=data, out=out, val_steps=1, progress=False))
    export_weights(out / "last.pt", out / "weights.pt")
    return out


def test_checkpoints_logs_and_exports_carry_cumulative_hours(first_run):
    state = load_checkpoint(first_run / "last.pt").payload["train_state"]
    assert state["cpu_hours"] > 0 and state["wall_hours"] > 0
    val = rows(first_run / "val_log.jsonl")
    assert [r["step"] for r in val] == [2, 4]
    assert 0 < val[0]["cpu_hours"] <= val[1]["cpu_hours"] <= state["cpu_hours"] + 1e-12
    assert val[0]["device"] == "cpu" and val[0]["world"] == 1
    prov = load_checkpoint(first_run / "weights.pt").payload["provenance"]
    assert prov["step"] == 4 and prov["epoch"] == 2 and prov["cpu_hours"] == state["cpu_hours"]


def test_resume_keeps_counting_hours(data, first_run, tmp_path):
    before = load_checkpoint(first_run / "last.pt").payload["train_state"]["cpu_hours"]
    import shutil

    run = tmp_path / "run"
    shutil.copytree(first_run, run)
    train(None, TrainOptions(data=data, out=run, resume=run / "last.pt", epochs=3, val_steps=1, progress=False))
    after = load_checkpoint(run / "last.pt").payload["train_state"]["cpu_hours"]
    assert after > before


def test_init_weights_with_the_schedule_resumed_continues_step_epoch_and_learning_rate(data, first_run, tmp_path):
    out = tmp_path / "continued"
    summary = train(tiny_config(train={"epochs": 3, "lr_decay": 0.5}),
                    TrainOptions(data=data, out=out, val_steps=1, progress=False,
                                 init_weights=first_run / "weights.pt", resume_schedule=True))
    assert summary["step"] == 6 and summary["epoch"] == 3
    log = rows(out / "train_log.jsonl")
    assert [r["step"] for r in log] == [5, 6] and all(r["epoch"] == 2 for r in log)
    lr0 = tiny_config().train.lr
    assert all(math.isclose(r["lr"], lr0 * 0.5 ** 2, rel_tol=1e-12) for r in log)  # epoch 2 of the schedule
    ckpt = load_checkpoint(out / "last.pt")
    prov_hours = load_checkpoint(first_run / "weights.pt").payload["provenance"]["cpu_hours"]
    assert ckpt.payload["train_state"]["cpu_hours"] > prov_hours  # the lineage's hours keep counting
    lineage = ckpt.payload["data"]["init_weights"]
    assert lineage["schedule_resumed"] and lineage["step"] == 4 and lineage["sha256"] == sha256(first_run / "weights.pt")


def test_init_weights_loads_the_weights_and_a_plain_start_restarts_the_schedule(data, first_run, tmp_path):
    out = tmp_path / "finetune"
    train(tiny_config(train={"epochs": 1}), TrainOptions(data=data, out=out, max_steps=0, val_steps=1,
                                                         progress=False, init_weights=first_run / "weights.pt"))
    start = load_checkpoint(out / "last.pt")
    shipped = load_checkpoint(first_run / "weights.pt")
    assert start.payload["step"] == 0
    for key, value in shipped.model_state.items():
        assert torch.equal(value, start.model_state[key]), key


def test_init_weights_refuses_bad_combinations(data, first_run, tmp_path):
    with pytest.raises(InputError, match="--epochs"):  # already at epoch 2 of 2
        train(tiny_config(train={"epochs": 2}), TrainOptions(data=data, out=tmp_path / "a", progress=False,
                                                             init_weights=first_run / "weights.pt",
                                                             resume_schedule=True))
    with pytest.raises(InputError, match="another network"):
        train(tiny_config(denoiser={"n_layers": 3}),
              TrainOptions(data=data, out=tmp_path / "b", progress=False, init_weights=first_run / "weights.pt"))
    with pytest.raises(InputError, match="needs --init-weights"):
        train(tiny_config(), TrainOptions(data=data, out=tmp_path / "c", progress=False, resume_schedule=True))


def test_export_only_if_better(data, first_run, tmp_path, capsys):
    out = tmp_path / "shipped.pt"
    result = export_if_better(first_run / "last.pt", out, data, val_steps=1)
    assert result["written"] and result["current"] is None and out.is_file()
    assert load_checkpoint(out).payload["provenance"]["comparison"]["replaced_sha256"] is None
    digest = sha256(out)
    again = export_if_better(first_run / "last.pt", out, data, val_steps=1)  # equal, not better: kept
    assert not again["written"] and again["current"]["score"] == again["candidate"]["score"]
    assert sha256(out) == digest
    assert export_main([str(first_run / "last.pt"), str(out), "--only-if-better", "--val-data", str(data),
                        "--val-steps", "1"]) == 0
    assert "kept" in capsys.readouterr().out and sha256(out) == digest
    assert export_main([str(first_run / "last.pt"), str(out), "--only-if-better"]) == 2  # no --val-data


def test_training_curve_appends_each_row_once_and_plots(first_run, tmp_path):
    from benchmarks.training_curve import main as curve_main

    curve, png = tmp_path / "curve.json", tmp_path / "curve.png"
    args = [str(first_run), "--json", str(curve), "--png", str(png), "--start-from", str(first_run / "weights.pt")]
    assert curve_main(args) == 0
    assert curve_main(args) == 0  # nothing new the second time
    points = json.loads(curve.read_text())["points"]
    assert [p["step"] for p in points] == [4, 2, 4]  # the start point (the weights' record), then the run's rows
    assert points[0]["hours_recorded"] and points[1]["cpu_hours"] > 0
    assert png.stat().st_size > 1000


def test_curve_branches_start_where_the_weights_they_continue_were_validated():
    """Two runs continued from the same weights (cumulative hours overlap): each is its own polyline, the later one
    anchored at the last earlier point below its first hour, not joined to the end of the other branch."""
    from benchmarks.training_curve import _branches

    def point(run, hours, score):
        return {"run": run, "cpu_hours": hours, "score": score, "step": int(hours * 100)}

    start = point("weights w.pt", 0.0, 50.0)
    a = [point("runs/a", h, s) for h, s in ((1.0, 60.0), (2.0, 70.0), (3.0, 65.0))]
    b = [point("runs/b", h, s) for h, s in ((2.5, 72.0), (3.5, 75.0))]
    lines = _branches([start, *a, *b], "cpu_hours")
    assert [[p["cpu_hours"] for p in line] for line in lines] == [[0.0], [0.0, 1.0, 2.0, 3.0], [2.0, 2.5, 3.5]]


def test_pipeline_pairs_are_evenly_spaced_and_extras_checked(tmp_path):
    from diffpcr.export import pipeline_pairs

    for i in range(10):
        (tmp_path / "val" / f"s{i % 2}").mkdir(parents=True, exist_ok=True)
        (tmp_path / "val" / f"s{i % 2}" / f"p{i}.npz").write_bytes(b"")
    found = sorted((tmp_path / "val").rglob("*.npz"))
    assert pipeline_pairs(tmp_path / "val", 3) == [found[0], found[3], found[6]]
    assert pipeline_pairs(tmp_path / "val", 50) == found  # at most every pair, once
    assert pipeline_pairs(tmp_path / "val", 0, [found[1]]) == [found[1]]
    with pytest.raises(InputError, match="missing.npz"):
        pipeline_pairs(tmp_path / "val", 1, [tmp_path / "missing.npz"])


def test_export_pipeline_test_can_veto_a_better_validating_candidate(data, first_run, tmp_path, monkeypatch):
    """The candidate validates better on IR + NFMR (stubbed), but its pipeline EPE decides: higher than the current
    file's, the file stays; lower, it is replaced, and the provenance records both EPEs."""
    import diffpcr.export as export
    import diffpcr.train as train_module

    out = tmp_path / "shipped.pt"
    export_weights(first_run / "weights.pt", out)
    digest = sha256(out)
    scores = iter([60.0, 40.0, 60.0, 40.0])  # candidate, then current, per call of export_if_better
    monkeypatch.setattr(train_module, "validate", lambda *a, **k: {"IR": next(scores), "NFMR": 0.0, "pairs": 1})
    epe = {}

    def fake_scores(weights, pairs, seed=0, device="cpu", **cache):
        value = epe["current"] if Path(weights) == out else epe["candidate"]
        return {"pairs": [{"pair": str(p), "EPE": value, "AccR": 0.0, "kept_fit": "matched"} for p in pairs],
                "EPE": value, "AccR": 0.0}

    monkeypatch.setattr(export, "pipeline_scores", fake_scores)
    epe.update(candidate=0.2, current=0.1)
    vetoed = export_if_better(first_run / "last.pt", out, data, val_steps=1, pipeline_count=1)
    assert not vetoed["written"] and not vetoed["pipeline"]["passed"] and sha256(out) == digest
    epe.update(candidate=0.05, current=0.1)
    passed = export_if_better(first_run / "last.pt", out, data, val_steps=1, pipeline_count=1)
    assert passed["written"] and passed["pipeline"]["passed"] and sha256(out) != digest
    record = load_checkpoint(out).payload["provenance"]["comparison"]["pipeline"]
    assert record["EPE"] == 0.05 and record["replaced_EPE"] == 0.1 and len(record["pairs"]) == 1


def test_pipeline_scores_run_the_default_pipeline_like_eval(data, first_run):
    """One real pair through the default pipeline with tiny weights: the row is what Pipeline.run gives for the pair
    with eval's per-pair seed."""
    import copy

    from diffpcr.export import pipeline_pairs, pipeline_scores
    from nonrigid.pipeline import DEFAULT_CONFIG, Pipeline, pair_run_seed

    pairs = pipeline_pairs(data / "val", 1)
    got = pipeline_scores(first_run / "weights.pt", pairs)
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    cfg["matcher"] = {"name": "diffpcr", "weights": str(first_run / "weights.pt")}
    cfg["refine"] = {"name": "none"}
    pipe = Pipeline(cfg)
    pair = pipe.load(pair=pairs[0])
    want = pipe.run(pair, seed=pair_run_seed(pair.name, 0)).metrics["EPE"]
    assert math.isfinite(got["EPE"]) and got["EPE"] == pytest.approx(want, rel=1e-6)
    assert got["pairs"][0]["kept_fit"] in ("matched", "chamfer", "fallback", "refit")


def test_pipeline_scores_reuse_cached_rows_of_the_same_weights_and_pair(data, first_run, tmp_path, monkeypatch):
    """With a cache folder the rows of a finished (weights, pair, seed) are stored; a second call fits nothing and
    gives the same figures, while other weights (another weights_id) or another seed are fitted again."""
    from diffpcr.export import pipeline_pairs, pipeline_scores
    from nonrigid.pipeline import Pipeline

    pairs = pipeline_pairs(data / "val", 1)
    cache = tmp_path / "cache"
    first = pipeline_scores(first_run / "weights.pt", pairs, cache=cache)
    assert [r["reused"] for r in first["pairs"]] == [False]
    fits = []
    real_run = Pipeline.run
    monkeypatch.setattr(Pipeline, "run", lambda self, *a, **k: fits.append(1) or real_run(self, *a, **k))
    again = pipeline_scores(first_run / "weights.pt", pairs, cache=cache)
    assert fits == [] and [r["reused"] for r in again["pairs"]] == [True]
    assert again["EPE"] == first["EPE"] and again["pairs"][0]["kept_fit"] == first["pairs"][0]["kept_fit"]
    other = pipeline_scores(first_run / "weights.pt", pairs, cache=cache, weights_id="another candidate")
    assert fits == [1] and [r["reused"] for r in other["pairs"]] == [False]
    pipeline_scores(first_run / "weights.pt", pairs, seed=1, cache=cache)
    assert fits == [1, 1]
    assert len((cache / "rows.jsonl").read_text().splitlines()) == 3


def test_rank_scores_as_the_export_does_best_first(data, first_run, tmp_path, capsys):
    """rank_checkpoints gives each file the score export_if_better gives it as a candidate, sorted best first; the
    CLI marks the shipped file, writes its JSON and answers bad input with one line and exit code 2."""
    from diffpcr.export import rank_checkpoints
    from diffpcr.rank import main as rank_main

    shipped = tmp_path / "shipped.pt"
    export_weights(first_run / "weights.pt", shipped)
    rows = rank_checkpoints([first_run / "weights.pt", first_run / "last.pt"], data, val_steps=1)
    assert [r["score"] for r in rows] == sorted((r["score"] for r in rows), reverse=True)
    for row in rows:
        alone = export_if_better(row["path"], tmp_path / f"fresh_{row['step']}_{len(row['path'])}.pt", data,
                                 val_steps=1)
        assert alone["candidate"]["score"] == row["score"]
    out = tmp_path / "rank.json"
    assert rank_main([str(first_run / "last.pt"), "--val-data", str(data), "--val-steps", "1", "--shipped",
                      str(shipped), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("\n") == 2 and "(shipped)" in printed
    assert sum(bool(r.get("shipped")) for r in json.loads(out.read_text())["rows"]) == 1
    assert rank_main([str(first_run / "last.pt"), "--val-data", str(data), "--set", "backbone.first_feats=4"]) == 2
    assert rank_main([str(tmp_path / "missing.pt"), "--val-data", str(data)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "missing.pt" in err
