"""``eval``: every pair of a 4DMatch-format folder, resumable, one JSON row per pair.

``results.jsonl`` gets one row per pair, appended (and flushed to disk) as each pair finishes; a
rerun skips the pairs already there, so a killed evaluation finishes the rest without repeating
or losing rows. A pair that fails becomes an ``"status": "error"`` row and the run goes on.
``summary.json`` (the DESIGN.md contract) averages the successful rows: one value per pair, then
the mean over pairs.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import InputError, NumericalError
from .fourdmatch import find_pairs, manifest_hash, read_manifest, select_by_manifest
from .fsutil import folder_lock, write_json
from .io import load_4dmatch_npz
from .pipeline import Pipeline, ensure_writable_dir, pair_run_seed

__all__ = ["read_results", "append_result", "summarize", "run_eval", "METRIC_KEYS"]

METRIC_KEYS = ("EPE", "AccS", "AccR", "Outlier")


def read_results(path: Path) -> list[dict]:
    """Rows of a results.jsonl; a torn last line (the process was killed mid-write) is dropped."""
    if not path.exists():
        return []
    rows, good_bytes = [], 0
    with open(path, "rb") as fh:
        for raw in fh:
            try:
                row = json.loads(raw)
            except json.JSONDecodeError:
                break
            if not raw.endswith(b"\n"):
                break
            rows.append(row)
            good_bytes += len(raw)
    if good_bytes != path.stat().st_size:  # cut the torn tail so the next append starts clean
        with open(path, "r+b") as fh:
            fh.truncate(good_bytes)
    return rows


def append_result(path: Path, row: dict) -> None:
    line = json.dumps(row, sort_keys=False) + "\n"
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def _mean(values: list) -> Optional[float]:
    vals = [float(v) for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarize(rows: list[dict], matcher: str, backend: str, config: dict, extra: dict | None = None) -> dict:
    """The summary.json contract: metrics averaged over pairs (EPE metres, others percent)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    summary: dict = {"pairs": len(rows), "failed": len(rows) - len(ok)}
    for key in METRIC_KEYS:
        summary[key] = _mean([r.get(key) for r in ok])
    for subset in ("vis", "occ"):
        present = [r[subset] for r in ok if r.get(subset)]
        summary[subset] = {key: _mean([p.get(key) for p in present]) for key in METRIC_KEYS}
        summary[subset]["pairs"] = len(present)
        summary[subset]["skipped"] = len(ok) - len(present)
    summary["IR"] = _mean([r.get("IR") for r in ok])
    summary["NFMR"] = _mean([r.get("NFMR") for r in ok])
    summary["seconds_per_pair"] = _mean([r.get("seconds") for r in ok])
    summary["matcher"] = matcher
    summary["backend"] = backend
    summary["config"] = config
    if extra:
        summary.update(extra)
    return summary


def run_eval(data: str, config: dict, out_dir: str | os.PathLike, manifest: str | None = None,
             retry_failed: bool = False, progress: bool = True, limit: int | None = None) -> dict:
    """Evaluate every pair under ``data`` (folder, glob or file); returns the summary dict.

    The folder's lock is held throughout: a second ``eval`` (or ``run``) on the same ``out_dir``
    gets InputError at once instead of running every pair again beside this one.
    """
    refs = find_pairs(data)
    extra: dict = {"data": str(data)}
    if manifest is not None:
        names = read_manifest(manifest)
        refs = select_by_manifest(refs, names, manifest)
        extra["manifest"] = str(manifest)
        extra["manifest_hash"] = manifest_hash(names)
    if limit is not None:
        refs = refs[:limit]
    out_dir = ensure_writable_dir(out_dir)
    with folder_lock(out_dir, "eval"):  # a second eval on this --out is refused, not interleaved
        return _run_eval_locked(refs, config, out_dir, extra, retry_failed, progress)


def _run_eval_locked(refs: list, config: dict, out_dir: Path, extra: dict, retry_failed: bool,
                     progress: bool) -> dict:
    from tqdm import tqdm

    results_path = out_dir / "results.jsonl"
    previous = read_results(results_path)
    done = {r["pair"]: r for r in previous if r.get("status") == "ok" or not retry_failed}
    if retry_failed and len(done) != len(previous):  # rewrite without the rows being retried
        with open(results_path, "w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in previous if r["pair"] in done)
    wanted = {r.name for r in refs}
    todo = [r for r in refs if r.name not in done]

    pipeline = Pipeline(config)
    bar = tqdm(todo, desc="eval", unit="pair", disable=not progress, initial=len(refs) - len(todo), total=len(refs))
    for ref in bar:
        t0 = time.perf_counter()
        row: dict = {"pair": ref.name}
        try:
            pair = load_4dmatch_npz(ref.path, max_points=pipeline.io_cfg.max_points, seed=config["seed"], name=ref.name)
            if not pair.has_gt:
                raise InputError(ref.path, "has no ground-truth flow (has_gt_flow is false): nothing to evaluate")
            result = pipeline.run(pair, seed=pair_run_seed(ref.name, config["seed"]))
            metrics = result.metrics or {}
            row.update(status="ok", **metrics)
            row["timings"] = result.timings
            row["seconds"] = float(sum(result.timings.values()))
            row["fallback"] = result.diagnostics.get("backend", {}).get("fallback")
            if result.diagnostics.get("warnings"):
                row["warnings"] = result.diagnostics["warnings"]
        except InputError as exc:
            row.update(status="error", error=str(exc))
        except NumericalError as exc:  # non-finite values: the stage is named, the run goes on
            row.update(status="error", error=str(exc), stage=exc.stage)
        except Exception as exc:  # record and go on: one bad pair must not stop a benchmark
            row.update(status="error", error=f"{type(exc).__name__}: {exc}",
                       traceback=traceback.format_exc(limit=3))
        row["wall_s"] = time.perf_counter() - t0
        append_result(results_path, row)
        if row["status"] == "ok" and row.get("EPE") is not None:
            bar.set_postfix(EPE=f"{row['EPE']:.4f}")
    rows = [r for r in read_results(results_path) if r["pair"] in wanted]
    summary = summarize(rows, config["matcher"]["name"], config["backend"]["name"], config, extra)
    write_json(out_dir / "summary.json", summary)
    return summary
