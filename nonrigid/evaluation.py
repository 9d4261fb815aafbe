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

Sharding (``eval --shard I/N``, 0 <= I < N): shard I takes the pairs whose index in the sorted pair list is
I modulo N and writes them into its own folder ``<out>/shard-I-of-N/`` (its ``results.jsonl``, its own lock,
``shard.json`` saying what it ran); :func:`merge_shards` (``eval --merge``) checks that the shards cover the pair
list exactly once with one config and writes ``<out>/results.jsonl`` and ``<out>/summary.json``, the same as one
process writes (timings apart), plus ``<out>/merge.json``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import socket
import time
import traceback
from pathlib import Path
from typing import Optional

from .errors import InputError, NumericalError
from .fourdmatch import find_pairs, manifest_hash, read_manifest, select_by_manifest
from .fsutil import LOCK_NAME, append_jsonl, folder_lock, write_json, write_text
from .metrics import mean_over_pairs
from .pipeline import Pipeline, ensure_writable_dir, evaluate, pair_run_seed

__all__ = ["read_results", "RowCache", "row_key", "defaults_digest", "summarize", "identity_metrics", "run_eval",
           "METRIC_KEYS", "HEADLINE_RULE", "parse_shard", "shard_from_env", "shard_folder", "shard_refs", "merge_shards"]

METRIC_KEYS = ("EPE", "AccS", "AccR", "Outlier")


def _good_rows(fh) -> tuple[list[dict], int]:
    rows, good_bytes = [], 0
    fh.seek(0)
    for raw in fh:
        try:
            row = json.loads(raw)
        except json.JSONDecodeError:
            break
        if not raw.endswith(b"\n"):
            break
        rows.append(row)
        good_bytes += len(raw)
    return rows, good_bytes


def read_results(path: Path) -> list[dict]:
    """Rows of a results.jsonl; a torn last line (the process was killed mid-write) is dropped and cut off.

    Read under a shared ``flock`` and cut under an exclusive one, the lock ``nonrigid.fsutil.append_jsonl`` holds
    while it writes: a line another process is writing is never taken for a torn one."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, "rb") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_SH)
        rows, good_bytes = _good_rows(fh)
        torn = good_bytes != os.fstat(fh.fileno()).st_size
    if torn:  # cut the torn tail so the next append starts clean (read again under the writers' lock)
        with open(path, "r+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            rows, good_bytes = _good_rows(fh)
            fh.truncate(good_bytes)
    return rows


class RowCache:
    """Finished rows in ``<folder>/rows.jsonl`` (one JSON object a line, appended and fsynced as each finishes).

    ``get(key)`` returns a stored row (counted as reused), ``put(row)`` stores one with a ``"key"`` (counted as
    computed) and a ``"measured"`` stamp (:meth:`stamp`: when; a subclass may add where). Rows whose status is not
    "ok" are never stored: a rerun retries them. A torn last line (a kill mid-write) is dropped on reading.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "rows.jsonl"
        self.rows = {r["key"]: r for r in read_results(self.path) if "key" in r}
        self.computed = 0
        self.reused = 0

    def stamp(self) -> dict:
        return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}

    def get(self, key: str) -> Optional[dict]:
        row = self.rows.get(key)
        if row is not None:
            self.reused += 1
        return row

    def put(self, row: dict) -> dict:
        self.computed += 1
        row.setdefault("measured", self.stamp())
        if row.get("status") == "ok":
            self.rows[row["key"]] = row
            append_jsonl(self.path, row)
        return row


def row_key(**parts) -> str:
    """The key of a cached row: the SHA-256 (24 hex digits) of ``parts`` as sorted JSON (``str`` for other types)."""
    import hashlib

    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:24]


def defaults_digest() -> str:
    """Changes whenever a code default that decides a pipeline result changes (the NDP config's defaults and its
    presets, the pruner's settings, the Diff-PCR matcher plugins' options, the pipeline's defaults): part of every
    cached row's key. The NDP defaults were missing from it until 2026-12-23 (a change of a dataclass default alone,
    the choice's ratios, kept the cached rows of the old one), the matcher's options until 2026-12-25 (those that
    decide the matches: ``MatcherOptions.decisive``)."""
    import dataclasses
    import hashlib

    from diffpcr import matcher as diffpcr_matcher
    from ndp.config import PRESETS, NDPConfig

    from .pipeline import DEFAULT_CONFIG
    from .pruners import ConsistencyConfig

    text = json.dumps({"presets": PRESETS, "ndp": NDPConfig().to_dict(),
                       "pruner": dataclasses.asdict(ConsistencyConfig()),
                       "matcher": diffpcr_matcher.MatcherOptions().decisive(),
                       "pipeline": DEFAULT_CONFIG}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


def identity_metrics_or_none(pair, eval_cfg) -> Optional[dict]:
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
    return identity_metrics_or_none(pair, pipeline.eval_cfg)


def _select_pairs(data: str, manifest: str | None, limit: int | None) -> tuple[list, dict]:
    """The sorted pair list of ``eval`` (``--data``, then ``--manifest``, then ``--limit``) and the summary's
    ``data`` / ``manifest`` / ``manifest_hash`` keys."""
    refs = find_pairs(data)
    extra: dict = {"data": str(data)}
    if manifest is not None:
        names = read_manifest(manifest)
        refs = select_by_manifest(refs, names, manifest)
        extra["manifest"] = str(manifest)
        extra["manifest_hash"] = manifest_hash(names)
    if limit is not None:
        refs = refs[:limit]
    return refs, extra


def run_eval(data: str, config: dict, out_dir: str | os.PathLike, manifest: str | None = None,
             retry_failed: bool = False, progress: bool = True, limit: int | None = None,
             shard: tuple[int, int] | None = None) -> dict:
    """Evaluate every pair under ``data`` (folder, glob or file); returns the summary dict.

    The folder's lock is held throughout: a second ``eval`` (or ``run``) on the same ``out_dir``
    gets InputError at once instead of running every pair again beside this one.

    ``shard=(i, n)``: only the pairs ``refs[i::n]`` of the sorted pair list, into ``out_dir/shard-i-of-n/``
    (locked on its own, so shards run side by side in one ``out_dir``); the summary returned (and written
    there as ``shard_summary.json``) covers that shard alone. :func:`merge_shards` makes the benchmark's.
    """
    refs, extra = _select_pairs(data, manifest, limit)
    out_dir = ensure_writable_dir(out_dir)
    if shard is None:
        with folder_lock(out_dir, "eval"):  # a second eval on this --out is refused, not interleaved
            return _run_eval_locked(refs, config, out_dir, extra, retry_failed, progress)
    index, count = shard
    if (out_dir / "results.jsonl").exists() and not (out_dir / MERGE_RECORD).exists():
        raise InputError(out_dir, "holds the results.jsonl of an eval without --shard; its merge would overwrite "
                                  "them: give the shards another --out")
    shard_dir = ensure_writable_dir(out_dir / shard_folder(index, count))
    with folder_lock(shard_dir, f"eval --shard {index}/{count}"):  # shards lock their own folders, not --out
        _claim_shard(shard_dir, _shard_record(refs, index, count, config, extra, limit))
        return _run_eval_locked(shard_refs(refs, index, count), config, shard_dir, extra, retry_failed, progress,
                                summary_name=SHARD_SUMMARY)


def _run_eval_locked(refs: list, config: dict, out_dir: Path, extra: dict, retry_failed: bool,
                     progress: bool, summary_name: str = "summary.json") -> dict:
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
            row["identity_metrics"] = identity_metrics_or_none(pair, pipeline.eval_cfg)
        row["wall_s"] = time.perf_counter() - t0
        append_jsonl(results_path, row)
        if row["status"] == "ok" and row.get("EPE") is not None:
            bar.set_postfix(EPE=f"{row['EPE']:.4f}")
    rows = [r for r in read_results(results_path) if r["pair"] in wanted]
    by_name = {r.name: r.path for r in refs}
    for row in rows:  # error rows written before identity_metrics existed: score them from the file now
        if row.get("status") != "ok" and "identity_metrics" not in row:
            row["identity_metrics"] = _identity_from_file(pipeline, by_name[row["pair"]])
    summary = summarize(rows, config["matcher"]["name"], config["backend"]["name"], config, extra)
    write_json(out_dir / summary_name, summary)
    return summary



# ------------------------------------------------------------------------------------------- sharding

SHARD_RECORD = "shard.json"
SHARD_SUMMARY = "shard_summary.json"
MERGE_RECORD = "merge.json"
ASSIGNMENT_RULE = "pair k of the sorted pair list (k from 0) goes to shard k % N"
_SHARD_TEXT = re.compile(r"\s*(\d+)\s*/\s*(\d+)\s*")
_SHARD_DIR = re.compile(r"shard-(\d+)-of-(\d+)")
_UNSET = object()


def parse_shard(text: str, source: str = "--shard") -> tuple[int, int]:
    """``"I/N"`` as ``(I, N)``; shards are numbered from 0, so 0 <= I < N. InputError naming ``source`` otherwise."""
    match = _SHARD_TEXT.fullmatch(str(text))
    if match and 0 <= int(match.group(1)) < int(match.group(2)):
        return int(match.group(1)), int(match.group(2))
    raise InputError(source, f"expected I/N with 0 <= I < N (shards are numbered from 0: 0/4, 1/4, 2/4, 3/4), "
                             f"got {text!r}")


def shard_from_env(environ=None) -> tuple[int, int] | None:
    """The shard ``(RANK, WORLD_SIZE)`` of a process started by ``torchrun``, None outside it (or with one process)."""
    env = os.environ if environ is None else environ
    if "WORLD_SIZE" not in env:
        return None
    try:
        count, index = int(env["WORLD_SIZE"]), int(env.get("RANK", ""))
    except ValueError:
        raise InputError("WORLD_SIZE/RANK", f"expected two integers from torchrun, got WORLD_SIZE="
                                            f"{env.get('WORLD_SIZE')!r} RANK={env.get('RANK')!r}") from None
    if count <= 1:
        return None
    if not 0 <= index < count:
        raise InputError("WORLD_SIZE/RANK", f"RANK={index} is not in 0..{count - 1}")
    return index, count


def shard_folder(index: int, count: int) -> str:
    """The folder of shard ``index``/``count`` inside eval's ``--out``."""
    return f"shard-{index}-of-{count}"


def shard_refs(refs: list, index: int, count: int) -> list:
    """Shard ``index``'s pairs of the sorted list ``refs``: every ``count``-th from ``index`` (no timing involved)."""
    return refs[index::count]


def _pair_list_hash(refs: list) -> str:
    return manifest_hash(r.name for r in refs)


def _plain_json(value):
    return json.loads(json.dumps(value))


def _shard_record(refs: list, index: int, count: int, config: dict, extra: dict, limit: int | None) -> dict:
    """What shard.json says: which shard of which pair list, run with which config."""
    return {"shard": f"{index}/{count}", "index": index, "count": count, "assignment": ASSIGNMENT_RULE,
            "pairs_total": len(refs), "pairs_assigned": len(shard_refs(refs, index, count)),
            "pair_list_hash": _pair_list_hash(refs), "manifest_hash": extra.get("manifest_hash"), **extra,
            "limit": limit, "config": _plain_json(config), "host": socket.gethostname()}


def _read_record(folder: Path) -> dict:
    path = folder / SHARD_RECORD
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "not found: this folder was not written by eval --shard") from None
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not readable ({exc})") from None
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
        raise InputError(path, "not a shard record (no config)")
    return record


def _config_differences(a, b, prefix: str = "") -> list[str]:
    """Dotted keys where two configs differ, as ``key=A vs B`` (``(unset)`` where one lacks the key)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b), key=str):
            out += _config_differences(a.get(key, _UNSET), b.get(key, _UNSET), f"{prefix}{key}.")
        return out
    if a == b:
        return []
    show = lambda v: "(unset)" if v is _UNSET else repr(v)  # noqa: E731
    return [f"{prefix[:-1]}={show(a)} vs {show(b)}"]


def _list_briefly(items: list, most: int = 8) -> str:
    shown = ", ".join(str(x) for x in items[:most])
    return shown + (f" and {len(items) - most} more" if len(items) > most else "")


def _record_differences(before: dict, now: dict) -> list[str]:
    """How a shard's earlier record differs from this run's, in words (empty: the same work)."""
    out = []
    if before.get("pair_list_hash") != now["pair_list_hash"]:
        out.append(f"another pair list ({before.get('pairs_total')} pairs, hash {before.get('pair_list_hash')}; "
                   f"now {now['pairs_total']} pairs, hash {now['pair_list_hash']})")
    if before.get("manifest_hash") != now["manifest_hash"]:
        out.append(f"another manifest (hash {before.get('manifest_hash')}; now {now['manifest_hash']})")
    diffs = _config_differences(before["config"], now["config"])
    if diffs:
        out.append(f"another config ({'; '.join(diffs[:5])})")
    return out


def _claim_shard(shard_dir: Path, record: dict) -> None:
    """Write shard.json; a shard folder resumed with other data or another config is refused."""
    if (shard_dir / SHARD_RECORD).exists():
        problems = _record_differences(_read_record(shard_dir), record)
        if problems:
            raise InputError(shard_dir, f"this shard was started with {', '.join(problems)}: resume it with the "
                                        "options it was started with, or give another --out")
    write_json(shard_dir / SHARD_RECORD, record)


def _find_shard_folders(out_dir: Path) -> dict[tuple[int, int], Path]:
    found = {}
    for path in out_dir.iterdir():
        match = _SHARD_DIR.fullmatch(path.name)
        if match and path.is_dir() and int(match.group(1)) < int(match.group(2)):
            found[(int(match.group(1)), int(match.group(2)))] = path
    return found


def _lock_holder(folder: Path) -> str:
    try:
        return (folder / LOCK_NAME).read_text().strip() or "another process"
    except OSError:
        return "another process"


def _without_device(config: dict) -> dict:
    return {k: v for k, v in config.items() if k != "device"}


def merge_shards(data: str, config: dict, out_dir: str | os.PathLike, manifest: str | None = None,
                 limit: int | None = None) -> dict:
    """Merge the shard folders of ``out_dir`` into its ``results.jsonl`` and ``summary.json``; returns the summary.

    ``data``, ``manifest``, ``limit`` and ``config`` are those the shards were run with (the shard command
    with ``--merge`` instead of ``--shard``; the device may differ: the merge computes nothing). Checked
    before anything is written, each failure an InputError naming what is wrong: the shard folders are of one
    split N and none is still running; every shard ran on this pair list (its names' hash), this manifest
    and this config (the shards also with one device); every pair has exactly one row, in the shard it is
    assigned to (the missing shards and pairs are named). The rows are written in the sorted pair order and
    summarised as one process summarises them, so summary.json equals a single process's except
    ``seconds_per_pair``. ``merge.json`` records the shards merged.
    """
    refs, extra = _select_pairs(data, manifest, limit)
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(out_dir, "not found: nothing to merge (give the --out the shards wrote into)")
    ensure_writable_dir(out_dir)
    found = _find_shard_folders(out_dir)
    if not found:
        raise InputError(out_dir, "holds no shard folders (shard-I-of-N, written by eval --shard I/N): nothing "
                                  "to merge")
    counts = sorted({count for _, count in found})
    if len(counts) > 1:
        splits = _list_briefly(sorted(path.name for path in found.values()))
        raise InputError(out_dir, f"holds shards of different splits ({splits}): remove the stale split's folders "
                                  "or merge in another --out")
    if (out_dir / "results.jsonl").exists() and not (out_dir / MERGE_RECORD).exists():
        raise InputError(out_dir / "results.jsonl", "was written by an eval without --shard; a merge would "
                                                    "overwrite it: merge the shards in another --out")
    with folder_lock(out_dir, "eval --merge"), contextlib.ExitStack() as held:
        for (index, count), folder in sorted(found.items()):
            try:
                held.enter_context(folder_lock(folder, "eval --merge"))  # no shard appends while we read
            except InputError:
                raise InputError(folder, f"shard {index}/{count} is still running ({_lock_holder(folder)}): "
                                         "merge once it has finished") from None
        return _merge_locked(refs, extra, config, out_dir, found, counts[0])


def _merge_locked(refs: list, extra: dict, config: dict, out_dir: Path, found: dict, count: int) -> dict:
    names = [r.name for r in refs]
    records = {index: _read_record(folder) for (index, _), folder in sorted(found.items())}
    expected_hash = _pair_list_hash(refs)
    for index, record in records.items():
        folder = found[(index, count)]
        if record.get("pair_list_hash") != expected_hash:
            raise InputError(folder, f"shard {index}/{count} ran on another pair list ({record.get('pairs_total')} "
                                     f"pairs, hash {record.get('pair_list_hash')}) than --data {extra['data']} gives "
                                     f"here ({len(refs)} pairs, hash {expected_hash}): merge with the shards' --data, "
                                     "--manifest and --limit")
        if record.get("manifest_hash") != extra.get("manifest_hash"):
            raise InputError(folder, f"shard {index}/{count} ran with manifest hash {record.get('manifest_hash')}, "
                                     f"this merge has {extra.get('manifest_hash')}: merge with the shards' --manifest")
    first = min(records)
    for index, record in records.items():
        diffs = _config_differences(records[first]["config"], record["config"])
        if diffs:
            raise InputError(found[(index, count)], f"shards {first}/{count} and {index}/{count} ran with different "
                                                    f"configs ({'; '.join(diffs[:5])}): rerun one of them with the "
                                                    "other's options")
    shard_config = records[first]["config"]
    diffs = _config_differences(_without_device(shard_config), _without_device(_plain_json(config)))
    if diffs:
        raise InputError(found[(first, count)], f"the shards ran with another config than this merge has "
                                                f"(shard vs merge: {'; '.join(diffs[:5])}): merge with the shards' "
                                                "--config, --set, --matcher, --pruner, --backend and --seed")

    rows_by_pair: dict = {}
    missing: list[str] = []
    for index in range(count):
        assigned = names[index::count]
        if index not in records:
            if assigned:
                missing.append(f"shard {index}/{count} (no folder {shard_folder(index, count)}): "
                               f"{_list_briefly(assigned)}")
            continue
        path = found[(index, count)] / "results.jsonl"
        seen: dict = {}
        for row in read_results(path):
            if row.get("pair") in seen:
                raise InputError(path, f"has two rows of pair {row.get('pair')}")
            seen[row.get("pair")] = row
        stray = sorted(set(seen) - set(assigned), key=str)
        if stray:
            raise InputError(path, f"has rows of pairs that are not shard {index}/{count}'s: {_list_briefly(stray)}")
        lacking = [name for name in assigned if name not in seen]
        if lacking:
            missing.append(f"shard {index}/{count} ({len(lacking)} of its {len(assigned)} pairs have no row): "
                           f"{_list_briefly(lacking)}")
        rows_by_pair.update(seen)
    if missing:
        raise InputError(out_dir, "not every pair has a row, nothing was merged: " + "; ".join(missing)
                                  + " (run or finish those shards with eval --shard I/N, or copy their folders here)")

    rows = [rows_by_pair[name] for name in names]  # the sorted order one process writes
    write_json(out_dir / MERGE_RECORD, {
        "shards": count, "assignment": ASSIGNMENT_RULE, "pairs": len(rows), "pair_list_hash": expected_hash,
        "folders": [shard_folder(index, count) for index in range(count)],
        "from": {shard_folder(index, count): {key: records[index].get(key)
                                              for key in ("host", "data", "pairs_assigned")}
                 for index in sorted(records)}})
    write_text(out_dir / "results.jsonl", "".join(json.dumps(row) + "\n" for row in rows))
    by_name = {r.name: r.path for r in refs}
    pipeline = None
    for row in rows:  # error rows written before identity_metrics existed: score them from the file, as run_eval does
        if row.get("status") != "ok" and "identity_metrics" not in row:
            pipeline = pipeline or Pipeline(config)
            row["identity_metrics"] = _identity_from_file(pipeline, by_name[row["pair"]])
    summary = summarize(rows, shard_config["matcher"]["name"], shard_config["backend"]["name"], shard_config, extra)
    write_json(out_dir / "summary.json", summary)
    return summary
