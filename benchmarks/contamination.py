"""Contamination benchmark: ground-truth matches with a fraction f of them replaced by wrong targets.

``nonrigid bench --only contamination --data-4dmatch DATA/s4dm --data-4dlomatch DATA/s4dlo`` (and the
cactus partial views from ``--testdata``) writes ``docs/contamination.json``, ``docs/CONTAMINATION.md``
and ``docs/img/contamination.png`` (``--docs`` picks another folder) and a ``contamination`` section of
``bench.json``. ``--split val`` runs the same on the validation splits (no cactus, no page: the data
that chose the defaults).

Per pair: ``NUM_MATCHES`` oracle matches (``matcher gt``: visible source points and their true
positions in the target), then for every f of ``FRACTIONS`` and every kind of error:

- ``uniform``: f · K matches get a target drawn uniformly among the target cloud's points;
- ``structured``: the f · K matches whose source points are nearest to a random match's (one region)
  all move by one vector of length ``SHIFT`` · extent (random direction), snapped to the nearest target
  point: a consistent, on-surface error like a matcher that confuses two parts.

Each contaminated set is registered by the methods of ``METHODS`` (the default pruner + back-end, no
pruner, LNDP) and compared with ``--matcher none`` (chamfer-only NDP) on the same pair. The **oracle pruner**
(``ORACLE``) hands the default back-end exactly the matches that were not replaced: the best any pruner could do
for that back-end, which says whether a failed check is the pruner's or the back-end's. Rows are cached
in ``<cache>/rows.jsonl`` (``--cache``), so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import datetime
import hashlib
import math
import platform
import shlex
import time
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nonrigid.errors import InputError
from nonrigid.evaluation import row_key
from nonrigid.fsutil import write_json, write_text
from nonrigid.io import load_4dmatch_npz, pair_seed
from nonrigid.types import Correspondences, PointCloudPair

from .options import data_folders

__all__ = ["FRACTIONS", "KINDS", "METHODS", "ORACLE", "contaminate", "summarize", "check_criteria", "render",
           "bench_contamination"]

FRACTIONS = (0.0, 0.5, 0.8, 0.9, 0.95)
KINDS = ("uniform", "structured")
NUM_MATCHES = 300
SHIFT = 0.25
"""Length of the structured error's shift, as a fraction of the source's bounding-box diagonal."""
METHODS = {
    "default": {"pruner": {"name": "consistency"}, "backend": {"name": "ndp"}},
    "no_pruner": {"pruner": {"name": "none"}, "backend": {"name": "ndp"}},
    "lndp": {"pruner": {"name": "none"}, "backend": {"name": "ndp", "preset": "lndp"}},
}
ORACLE = "oracle"
"""Row method of the oracle pruner: the ``no_pruner`` pipeline (the default back-end) on the right matches only."""
METHOD_LABELS = {"default": "default (consistency pruner + ndp robust)", "no_pruner": "no pruner (ndp robust)",
                 "lndp": "LNDP (no pruner, L2 landmarks)", ORACLE: "oracle pruner (right matches only, ndp robust)",
                 "chamfer": "chamfer only (--matcher none)"}
SUMMARY_METHODS = (*METHODS, ORACLE)


def contaminate(pair: PointCloudPair, corr: Correspondences, fraction: float, kind: str,
                generator: torch.Generator, shift: float = SHIFT) -> tuple[Correspondences, torch.Tensor]:
    """Replace round(fraction · K) targets of ``corr`` by wrong ones; returns (new matches, (K,) bool wrong).

    kind "uniform": each wrong target is a target point drawn uniformly; "structured": the wrong matches are
    the ones nearest (in the source) to a random match, all shifted by one vector of length
    shift · extent(src) and snapped to the nearest target point.
    """
    from nonrigid.matchers import nearest_indices
    from nonrigid.pruners import cloud_extent

    num = len(corr)
    count = int(round(fraction * num))
    wrong = torch.zeros(num, dtype=torch.bool)
    if count == 0 or num == 0:
        return corr, wrong
    tgt_idx = corr.tgt_idx.cpu().clone()
    if kind == "uniform":
        picked = torch.randperm(num, generator=generator)[:count]
        tgt_idx[picked] = torch.randint(0, pair.tgt.shape[0], (count,), generator=generator)
    elif kind == "structured":
        anchor = int(torch.randint(0, num, (1,), generator=generator))
        dists = (corr.src_points.cpu() - corr.src_points[anchor].cpu()).norm(dim=1)
        picked = dists.argsort(stable=True)[:count]
        direction = torch.randn(3, generator=generator, dtype=torch.float64)
        offset = (direction / direction.norm() * shift * cloud_extent(pair.src.cpu())).to(corr.tgt_points.dtype)
        moved = corr.tgt_points.cpu()[picked] + offset
        tgt_idx[picked] = nearest_indices(moved, pair.tgt.cpu())
    else:
        raise ValueError(f"unknown contamination kind {kind!r}; expected uniform or structured")
    wrong[picked] = True
    tgt_points = pair.tgt.cpu()[tgt_idx]
    out = Correspondences(corr.src_idx.cpu(), tgt_idx, corr.src_points.cpu(), tgt_points,
                          torch.ones(num, dtype=corr.confidence.dtype),
                          {"matcher": "gt-contaminated", "fraction": fraction, "kind": kind})
    return out, wrong


# ------------------------------------------------------------------------------------------------- data
def _synthetic_sets(data: dict, split: str, pairs: int) -> dict:
    from nonrigid.fourdmatch import FilterConfig, find_pairs, first_kept

    from diffpcr.data import split_root

    sets = {}
    for name, folder in data.items():
        root = split_root(folder, split)
        refs, counts = first_kept(find_pairs(root), pairs, FilterConfig())
        sets[name] = {"pairs": [(ref.name, ref.path) for ref in refs],
                      "info": {"root": str(root), "split": split, **counts}}
    return sets


def _cactus_set(testdata: Path, cache: Path, pairs: int) -> Optional[dict]:
    from .options import cactus_view_pair
    from .results import CACTUS_EXTENT, cactus_pose_pairs

    folder = testdata / "cactus"
    if pairs == 0 or not (folder / "cactus0.ply").is_file():
        return None
    out, commands = [], []
    for i, (a, b) in enumerate(cactus_pose_pairs(pairs)):
        path = cache / "cactus" / f"cactus{a}_cactus{b}_seed{i}_extent{CACTUS_EXTENT:g}.npz"
        commands.append(cactus_view_pair(folder, a, b, path, i, CACTUS_EXTENT))
        out.append((f"cactus/cactus{a}_cactus{b}.npz", path))
    return {"pairs": out, "info": {"root": str(folder), "split": "real test pairs", "commands": commands}}


# ------------------------------------------------------------------------------------------------- runs
def _pipelines(config: dict) -> dict:
    from nonrigid.pipeline import Pipeline, resolve_config

    base = {"io": config.get("io", {}), "eval": config.get("eval", {}), "export": {"preview": False}}
    gt = {"name": "gt", "max_matches": NUM_MATCHES}
    out = {}
    for method, sections in METHODS.items():
        out[method] = Pipeline(resolve_config(base={**base, "matcher": gt, **sections}, seed=config["seed"],
                                              device=config["device"]))
    out["chamfer"] = Pipeline(resolve_config(base={**base, "matcher": {"name": "none"}, "pruner": {"name": "none"},
                                                   "backend": {"name": "ndp"}},
                                             seed=config["seed"], device=config["device"]))
    return out


def _measure(pipeline, pair, corr, seed: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        result = pipeline.register(pair, corr, seed=seed) if corr is not None else pipeline.run(pair, seed=seed)
        seconds = time.perf_counter() - t0
    backend = result.diagnostics.get("backend", {})
    prune = result.diagnostics.get("prune", {})
    return {"EPE": result.metrics["EPE"], "AccS": result.metrics["AccS"], "AccR": result.metrics["AccR"],
            "Outlier": result.metrics["Outlier"], "seconds": seconds,
            "kept": prune.get("kept"), "in": prune.get("in"), "fallback": backend.get("fallback")}


def _run_pair(pipelines: dict, name: str, path: Path, config: dict, cache, settings_hash: str,
              log) -> list[dict]:
    seed = int(config["seed"])
    pair = load_4dmatch_npz(path, max_points=config.get("io", {}).get("max_points", 30000), seed=seed, name=name)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    rows = []

    def cached(method: str, kind: str, fraction: float, fn) -> dict:
        key = row_key(pair=name, digest=digest, method=method, kind=kind, fraction=fraction, seed=seed,
                       settings=settings_hash)
        row = cache.get(key)
        if row is None:
            row = {"key": key, "status": "ok", "pair": name, "method": method, "kind": kind, "fraction": fraction,
                   **fn()}
            cache.put(row)
            log(f"  {name} {method:9s} {kind:10s} f={fraction:.2f}: EPE {row['EPE'] * 1000:7.1f} mm, "
                f"AccR {row['AccR']:5.1f} %, kept {row.get('kept')}, {row['seconds']:.1f} s")
        rows.append(row)
        return row

    cached("chamfer", "none", 0.0, lambda: _measure(pipelines["chamfer"], pair, None, seed))
    clean = pipelines["default"].matcher.match(pair)
    for kind in ("clean",) + KINDS:
        fractions = (0.0,) if kind == "clean" else FRACTIONS[1:]
        for fraction in fractions:
            gen = torch.Generator().manual_seed(pair_seed(f"{name}:{kind}:{fraction}", seed))
            corr, wrong = contaminate(pair, clean, fraction, "uniform" if kind == "clean" else kind, gen)
            for method in METHODS:
                cached(method, kind, fraction, lambda m=method, c=corr: _measure(pipelines[m], pair, c, seed))
            if wrong.any():  # the oracle pruner: the same back-end on the matches that were not replaced
                right = corr.select(~wrong)
                cached(ORACLE, kind, fraction, lambda c=right: _measure(pipelines["no_pruner"], pair, c, seed))
    return rows


def _settings_hash() -> str:
    """Changes whenever a default that decides the rows changes (the results page's digest of the NDP presets,
    the pruner settings and the pipeline defaults) or this benchmark's own settings do."""
    from nonrigid.evaluation import defaults_digest

    return row_key(defaults=defaults_digest(), num=NUM_MATCHES, shift=SHIFT, methods=METHODS)


# ------------------------------------------------------------------------------------------------- summary
def _mean(values: list[float]) -> Optional[float]:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarize(rows: list[dict]) -> dict:
    """{kind: {fraction: {method: {EPE, AccR, kept, fallbacks, pairs}}}} plus {"chamfer": {...}}; means over pairs.
    Methods: ``SUMMARY_METHODS`` (the oracle pruner has no rows at f = 0, where nothing was replaced)."""
    out: dict = {"chamfer": {}}
    chamfer = [r for r in rows if r["method"] == "chamfer"]
    out["chamfer"] = {"EPE": _mean([r["EPE"] for r in chamfer]), "AccR": _mean([r["AccR"] for r in chamfer]),
                      "pairs": len(chamfer)}
    for kind in KINDS:
        out[kind] = {}
        for fraction in FRACTIONS:
            source_kind = "clean" if fraction == 0 else kind
            cell = {}
            for method in SUMMARY_METHODS:
                sel = [r for r in rows if r["method"] == method and r["kind"] == source_kind
                       and r["fraction"] == fraction]
                cell[method] = {"EPE": _mean([r["EPE"] for r in sel]), "AccR": _mean([r["AccR"] for r in sel]),
                                "kept": _mean([r["kept"] for r in sel if r.get("kept") is not None]),
                                "fallbacks": sum(1 for r in sel if r.get("fallback")), "pairs": len(sel)}
            out[kind][f"{fraction:g}"] = cell
    return out


def check_criteria(summary: dict) -> list[dict]:
    """The acceptance checks of the contamination benchmark on one set's summary: a list of {check, value, limit, ok,
    oracle}; ``oracle``: the oracle pruner's EPE in the same cell (None at f = 0 or without its rows), which is not
    part of the check."""
    checks = []
    chamfer = summary["chamfer"]["EPE"]
    f0 = summary["uniform"]["0"]

    def check(name: str, value: float, limit: float, oracle=None) -> None:
        checks.append({"check": name, "value": value, "limit": limit, "ok": value <= limit, "oracle": oracle})

    if f0["default"]["EPE"] is not None and f0["lndp"]["EPE"] is not None:
        check("f=0: default EPE <= 1.5 x LNDP", f0["default"]["EPE"], 1.5 * f0["lndp"]["EPE"])
    for kind in KINDS:
        for fraction in FRACTIONS[1:]:
            cell = summary[kind][f"{fraction:g}"]
            epe, oracle = cell["default"]["EPE"], cell.get(ORACLE, {}).get("EPE")
            if epe is None or chamfer is None:
                continue
            if fraction <= 0.9:
                check(f"{kind} f={fraction:g}: default EPE <= chamfer-only", epe, chamfer, oracle)
            if fraction == 0.8:
                check(f"{kind} f=0.8: default EPE <= max(chamfer/2, 1.5 x its f=0 EPE)", epe,
                      max(0.5 * chamfer, 1.5 * f0["default"]["EPE"]), oracle)
            if fraction == 0.95:
                check(f"{kind} f=0.95: default EPE <= 1.1 x chamfer-only", epe, 1.1 * chamfer, oracle)
    return checks


# ------------------------------------------------------------------------------------------------- outputs
def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["sets"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4), squeeze=False)
    colors = {"default": "tab:green", "no_pruner": "tab:orange", "lndp": "tab:red", ORACLE: "tab:blue"}
    for ax, name in zip(axes[0], names):
        summary = results["sets"][name]["summary"]
        for kind, style in (("uniform", "-"), ("structured", "--")):
            for method, color in colors.items():
                ys = [summary[kind][f"{f:g}"].get(method, {}).get("EPE") for f in FRACTIONS]
                ax.plot(FRACTIONS, [np.nan if y is None else y * 1000 for y in ys], style, color=color, marker="o",
                        label=f"{METHOD_LABELS[method]}, {kind}")
        chamfer = summary["chamfer"]["EPE"]
        if chamfer is not None:
            ax.axhline(chamfer * 1000, color="k", linestyle=":", label=METHOD_LABELS["chamfer"])
        ax.set_yscale("log")
        ax.set_xlabel("fraction of wrong matches f")
        ax.set_ylabel("EPE (mm, log)")
        ax.set_title(f"{name} ({results['sets'][name]['summary']['chamfer']['pairs']} pairs)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(value: Optional[float], scale: float = 1.0, digits: int = 1) -> str:
    return "–" if value is None else f"{value * scale:.{digits}f}"


def render(results: dict) -> str:
    lines = ["# Contamination benchmark", "",
             f"Generated by `{results['command']}` on {results['date']} ({results['machine']}); numbers in "
             "`contamination.json` beside this page, the plot in `img/contamination.png`.", "",
             f"{NUM_MATCHES} ground-truth matches per pair (`--matcher gt`, visible points), a fraction f replaced "
             "by wrong targets: **uniform** (a target point drawn uniformly) or **structured** (the f·K matches "
             f"nearest one source point, all shifted by {SHIFT:g} x the source's extent and snapped to the target "
             "cloud). EPE in mm and AccR in %, means over pairs; *kept*: matches the pruner kept (of "
             f"{NUM_MATCHES}); *fb*: pairs where the back-end fell back to chamfer-only; *oracle pruner*: the default "
             "back-end given exactly the matches that were not replaced (no pruner), the best any pruner could "
             "hand it.", "",
             "Nothing here chose a setting: the pruner and back-end defaults were chosen on the synthetic "
             "validation split (docs/PRUNING.md).", ""]
    for name, section in results["sets"].items():
        summary = section["summary"]
        info = section["info"]
        lines += [f"## {name}", "", f"Pairs: {', '.join(p for p in section['pair_names'])} "
                  f"({info.get('split')}, {info.get('root')}).", "",
                  f"Chamfer-only NDP (`--matcher none`): EPE {_fmt(summary['chamfer']['EPE'], 1000)} mm, "
                  f"AccR {_fmt(summary['chamfer']['AccR'])} %.", "",
                  "| error | f | default EPE | AccR | kept | fb | oracle pruner EPE | AccR | no pruner EPE | AccR "
                  "| LNDP EPE | AccR |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for kind in KINDS:
            for fraction in FRACTIONS:
                cell = summary[kind][f"{fraction:g}"]
                d, n, lnd = cell["default"], cell["no_pruner"], cell["lndp"]
                o = cell.get(ORACLE, {})
                label = "clean" if fraction == 0 else kind
                lines.append(f"| {label} | {fraction:g} | {_fmt(d['EPE'], 1000)} | {_fmt(d['AccR'])} | "
                             f"{_fmt(d['kept'], digits=0)} | {d['fallbacks']} | {_fmt(o.get('EPE'), 1000)} | "
                             f"{_fmt(o.get('AccR'))} | {_fmt(n['EPE'], 1000)} | "
                             f"{_fmt(n['AccR'])} | {_fmt(lnd['EPE'], 1000)} | {_fmt(lnd['AccR'])} |")
        lines += ["", "Checks (acceptance criteria):", ""]
        for check in section["checks"]:
            mark = "pass" if check["ok"] else "**FAIL**"
            oracle = "" if check.get("oracle") is None else f"; oracle pruner {check['oracle'] * 1000:.1f} mm"
            lines.append(f"- {mark}: {check['check']} ({check['value'] * 1000:.1f} mm vs {check['limit'] * 1000:.1f} mm"
                         f"{oracle})")
        lines.append("")
    return "\n".join(lines) + "\n"


def _command(options: dict) -> str:
    parts = ["nonrigid", "bench", "--only", "contamination"]
    for name, folder in data_folders(options).items():
        parts += [f"--data-{name}", str(folder)]
    for flag in ("pairs", "cactus_pairs", "split", "docs", "cache"):
        if options.get(flag) is not None:
            parts += [f"--{flag.replace('_', '-')}", str(options[flag])]
    return " ".join(shlex.quote(p) for p in parts)


def bench_contamination(config: dict, repeats: int, testdata: Path, quiet: bool, options: Optional[dict] = None) -> dict:
    """The benchmark (module docstring). options: the parsed ``bench`` options (benchmarks.options): data_4dmatch,
    data_4dlomatch, pairs, cactus_pairs, split, docs, cache."""
    options = dict(options or {})
    split = options.get("split") or "test"
    pairs = int(options.get("pairs") or 3)
    cactus_pairs = int(options["cactus_pairs"]) if options.get("cactus_pairs") is not None else pairs
    out = Path(options.get("docs") or "docs")
    cache_dir = Path(options.get("cache") or "out/contamination_cache")
    log = (lambda text: None) if quiet else (lambda text: print(text, flush=True))
    sets = _synthetic_sets(data_folders(options), split, pairs)
    if split == "test":
        cactus = _cactus_set(testdata, cache_dir, cactus_pairs)
        if cactus is not None:
            sets["cactus"] = cactus
    if not sets:
        raise InputError("--data", "no data: give --data 4dmatch=FOLDER (4DMatch-format) and/or --testdata with cactus/")
    from .results import RowCache

    cache = RowCache(cache_dir)
    pipelines = _pipelines(config)
    settings = _settings_hash()
    started = time.time()
    results: dict = {"format": "nonrigid-contamination/1", "command": _command(options),
                     "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                     "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
                                f"device {config['device']}",
                     "num_matches": NUM_MATCHES, "shift": SHIFT, "fractions": list(FRACTIONS), "sets": {}}
    for name, spec in sets.items():
        log(f"contamination: {name} ({len(spec['pairs'])} pairs)")
        rows = []
        for pair_name, path in spec["pairs"]:
            rows += _run_pair(pipelines, pair_name, Path(path), config, cache, settings, log)
        summary = summarize(rows)
        results["sets"][name] = {"info": spec["info"], "pair_names": [p for p, _ in spec["pairs"]],
                                 "summary": summary, "checks": check_criteria(summary), "rows": rows}
    results["seconds"] = time.time() - started
    if split == "test":
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "contamination.json", results)
        write_text(out / "CONTAMINATION.md", render(results))
        _plot(results, out / "img" / "contamination.png")
    else:  # validation runs choose settings; they are not a page
        write_json(cache_dir / f"contamination_{split}.json", results)
    return {name: {"summary": section["summary"], "checks_failed": [c["check"] for c in section["checks"] if not c["ok"]]}
            for name, section in results["sets"].items()}


bench_contamination.on_request = True
