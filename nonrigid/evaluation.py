"""``eval``: every pair of a 4DMatch-format folder, resumable, one JSON row per pair.

``results.jsonl`` gets one row per pair, appended (and flushed to disk) as each pair finishes; a
rerun skips the pairs already there, so a killed evaluation finishes the rest without repeating
or losing rows. A pair that fails becomes an ``"status": "error"`` row and the run goes on.

``summary.json`` (the DESIGN.md contract) holds means over pairs (one value per pair, then the mean,
:func:`nonrigid.metrics.mean_over_pairs`). A benchmark must not improve by crashing, so the headline
EPE / AccS / AccR / Outlier (and their ``vis`` / ``occ``) score a failed pair as the identity
deformation (zero flow): its error row carries ``identity_metrics``, computed from the pair's ground
truth when it failed. A pair with no ground truth to score (its file cannot be read, or it has none)
cannot be scored at all: it is counted in ``failed_unscorable`` and named in ``unscorable_pairs``,
and left out of the means. ``successful_only`` keeps the means over the successful pairs alone.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path
from typing import Optional

from .errors import InputError, NumericalError
from .fourdmatch import find_pairs, manifest_hash, read_manifest, select_by_manifest
from .fsutil import folder_lock, write_json
from .metrics import mean_over_pairs
from .pipeline import Pipeline, ensure_writable_dir, evaluate, pair_run_seed

__all__ = ["read_results", "append_result", "summarize", "identity_metrics", "run_eval", "METRIC_KEYS",
           "HEADLINE_RULE"]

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


HEADLINE_RULE = ("mean over pairs; a failed pair counts as the identity deformation (zero flow); pairs without "
                 "ground truth are left out and counted in failed_unscorable")


def _mean(values) -> Optional[float]:
    return mean_over_pairs(values)[0]


def _flow_means(scored: list[dict]) -> dict:
    """EPE / AccS / AccR / Outlier and their ``vis`` / ``occ`` subsets, each a mean over ``scored`` (one dict
    of flow metrics per pair). ``<key>_skipped`` is added where some pair had no value (None or NaN); a
    subset records how many pairs had it (``pairs``) and how many did not (``skipped``)."""
    out: dict = {}
    for key in METRIC_KEYS:
        out[key], skipped = mean_over_pairs([r.get(key) for r in scored])
        if skipped:
            out[f"{key}_skipped"] = skipped
    for subset in ("vis", "occ"):
        present = [r[subset] for r in scored if r.get(subset)]
        out[subset] = {key: _mean([p.get(key) for p in present]) for key in METRIC_KEYS}
        out[subset]["pairs"] = len(present)
        out[subset]["skipped"] = len(scored) - len(present)
    return out


def summarize(rows: list[dict], matcher: str, backend: str, config: dict, extra: dict | None = None) -> dict:
    """The summary.json contract: metrics averaged over pairs (EPE metres, others percent).

    Headline EPE / AccS / AccR / Outlier (and ``vis`` / ``occ``): every successful pair, plus every
    failed pair scored as the identity deformation (its row's ``identity_metrics``); failed pairs
    without them (no ground truth) are left out, counted in ``failed_unscorable`` and listed in
    ``unscorable_pairs``. ``headline_pairs`` is how many pairs the headline averages. Beside it:
    ``successful_only`` (the same means over the successful pairs alone, the headline's meaning
    before failures were counted), ``failed_as_identity`` and ``chamfer_fallbacks`` (successful
    pairs whose NDP back-end fell back to chamfer-only). IR / NFMR and ``seconds_per_pair`` describe
    the pairs that ran to the end, so they are means over the successful pairs.
    """
    ok = [r for r in rows if r.get("status") == "ok"]
    failed = [r for r in rows if r.get("status") != "ok"]
    as_identity = [r["identity_metrics"] for r in failed if r.get("identity_metrics")]
    unscorable = [r.get("pair") for r in failed if not r.get("identity_metrics")]
    summary: dict = {"pairs": len(rows), "failed": len(failed)}
    summary.update(_flow_means(ok + as_identity))
    summary["IR"] = _mean([r.get("IR") for r in ok])
    summary["NFMR"] = _mean([r.get("NFMR") for r in ok])
    summary["seconds_per_pair"] = _mean([r.get("seconds") for r in ok])
    summary["matcher"] = matcher
    summary["backend"] = backend
    summary["config"] = config
    summary["headline_rule"] = HEADLINE_RULE
    summary["headline_pairs"] = len(ok) + len(as_identity)
    summary["failed_as_identity"] = len(as_identity)
    summary["failed_unscorable"] = len(unscorable)
    summary["unscorable_pairs"] = unscorable
    summary["chamfer_fallbacks"] = sum(1 for r in ok if r.get("fallback"))
    summary["successful_only"] = {"pairs": len(ok), **_flow_means(ok)}
    if extra:
        summary.update(extra)
    return summary


def identity_metrics(pair, eval_cfg=None) -> Optional[dict]:
    """What the identity deformation (zero flow) scores on ``pair``: EPE / AccS / AccR / Outlier and
    ``vis`` / ``occ``, through the same :func:`~nonrigid.pipeline.evaluate` as a successful pair.
    None when the pair has no ground truth (nothing to score)."""
    import torch

    if not pair.has_gt:
        return None
    metrics = evaluate(pair, torch.zeros_like(pair.src), None, eval_cfg)
    return {key: metrics[key] for key in (*METRIC_KEYS, "vis", "occ")}


def _identity_metrics_or_none(pair, eval_cfg) -> Optional[dict]:
    """:func:`identity_metrics`, or None when even that fails (a pair with non-finite ground truth):
    the pair is then counted unscorable, not scored with something made up."""
    if pair is None:
        return None
    try:
        return identity_metrics(pair, eval_cfg)
    except Exception:  # noqa: BLE001 - whatever broke, the pair stays in failed_unscorable
        return None


def _identity_from_file(pipeline: Pipeline, path: Path) -> Optional[dict]:
    """The identity metrics of a pair reloaded from its file (as the eval loop loads it); None when it cannot
    be loaded or scored."""
    try:
        pair = pipeline.load(pair=path)
    except Exception:  # noqa: BLE001 - an unreadable file has no ground truth: unscorable
        return None
    return _identity_metrics_or_none(pair, pipeline.eval_cfg)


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
        pair = None
        try:
            # Named by pair_key (not ref.name, which depends on the --data folder): `run --pair` loads and
            # seeds the pair the same way, so it reproduces this row.
            pair = pipeline.load(pair=ref.path)
            if not pair.has_gt:
                raise InputError(ref.path, "has no ground-truth flow (has_gt_flow is false): nothing to evaluate")
            row["seed"] = pair_run_seed(pair.name, config["seed"])
            result = pipeline.run(pair, seed=row["seed"])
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
        if row["status"] != "ok":  # scored as the identity in the summary's headline (None: unscorable)
            row["identity_metrics"] = _identity_metrics_or_none(pair, pipeline.eval_cfg)
        row["wall_s"] = time.perf_counter() - t0
        append_result(results_path, row)
        if row["status"] == "ok" and row.get("EPE") is not None:
            bar.set_postfix(EPE=f"{row['EPE']:.4f}")
    rows = [r for r in read_results(results_path) if r["pair"] in wanted]
    by_name = {r.name: r.path for r in refs}
    for row in rows:  # error rows written before identity_metrics existed: score them from the file now
        if row.get("status") != "ok" and "identity_metrics" not in row:
            row["identity_metrics"] = _identity_from_file(pipeline, by_name[row["pair"]])
    summary = summarize(rows, config["matcher"]["name"], config["backend"]["name"], config, extra)
    write_json(out_dir / "summary.json", summary)
    return summary
