"""``bench``: performance benchmarks, as medians over repeats taken in one run, written to bench.json.

- ``ndp``: the NDP back-end (chamfer, no correspondences) on the real cactus5 → cactus13 pair
  (5261 vertices, exact per-vertex ground truth): ``ndp.seconds_per_pair`` (the deform stage,
  median over seeds 0..repeats-1) and ``ndp.epe_m`` (median EPE). Without ../shared/testdata the
  bundled demo pair is used and the row says so.
"""

from __future__ import annotations

import copy
import json
import platform
import statistics
from pathlib import Path

import torch

from .fsutil import write_json
from .pipeline import Pipeline, environment_versions

__all__ = ["run_bench", "default_testdata"]


def default_testdata() -> Path:
    return Path(__file__).resolve().parents[1].parent / "shared" / "testdata"


def _bench_ndp(config: dict, repeats: int, testdata: Path, quiet: bool) -> dict:
    cfg = copy.deepcopy(config)
    cfg["matcher"] = {"name": "none"}
    cfg["backend"] = dict(cfg["backend"]) if cfg["backend"]["name"] == "ndp" else {"name": "ndp"}
    pipeline = Pipeline(cfg)
    cactus = testdata / "cactus"
    if (cactus / "cactus5.ply").is_file():
        pair = pipeline.load(cactus / "cactus5.ply", cactus / "cactus13.ply")
        label = "cactus5.ply -> cactus13.ply"
    else:
        from .demo import demo_pair_path

        pair = pipeline.load(pair=demo_pair_path())
        label = "bundled demo pair (../shared/testdata not found)"
    seconds, epes = [], []
    for seed in range(repeats):
        result = pipeline.run(pair, seed=seed)
        seconds.append(result.timings["deform"])
        epes.append(result.metrics["EPE"])
        if not quiet:
            print(f"ndp seed {seed}: {result.timings['deform']:.2f} s, EPE {result.metrics['EPE'] * 1000:.2f} mm")
    return {
        "pair": label,
        "seconds_per_pair": statistics.median(seconds),
        "epe_m": statistics.median(epes),
        "seconds_all": seconds,
        "epe_all_m": epes,
        "seeds": list(range(repeats)),
        "epe_before_m": float(pair.gt_flow.norm(dim=1).mean()),
    }


BENCHMARKS = {"ndp": _bench_ndp}


def _all_benchmarks() -> dict:
    """Built-ins plus ``nonrigid.benchmarks`` entry points: ``fn(config, repeats, testdata, quiet) -> dict``."""
    from importlib import metadata

    found = dict(BENCHMARKS)
    for ep in metadata.entry_points(group="nonrigid.benchmarks"):
        try:
            found[ep.name] = ep.load()
        except ImportError:
            continue
    return found


def _accepts_options(fn) -> bool:
    import inspect

    try:
        return "options" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def run_bench(config: dict, out: Path, repeats: int = 3, testdata: str | None = None, only=(),
              quiet: bool = False, options: dict | None = None) -> dict:
    """Run the benchmarks named in ``only`` (default: every one not marked ``on_request``) into ``out/bench.json``.

    A benchmark is ``fn(config, repeats, testdata, quiet) -> dict``; one that also takes ``options`` gets the
    data options of the command line (``data``, ``pairs``, ``cactus_pairs``, ``split``, ``out``, ``cache``), and
    one with the attribute ``on_request = True`` (long, data-driven) runs only when named in ``only``.
    """
    testdata_path = Path(testdata) if testdata else default_testdata()
    benchmarks = _all_benchmarks()
    names = list(only) or [n for n, fn in benchmarks.items() if not getattr(fn, "on_request", False)]
    unknown = [n for n in names if n not in benchmarks]
    if unknown:
        from .errors import InputError

        raise InputError("--only", f"unknown benchmark(s) {', '.join(unknown)}; available: {', '.join(benchmarks)}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / "bench.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    for name in names:
        fn = benchmarks[name]
        if _accepts_options(fn):
            results[name] = fn(config, repeats, testdata_path, quiet, options=dict(options or {}))
        else:
            results[name] = fn(config, repeats, testdata_path, quiet)
    results["machine"] = {"device": config["device"], "torch_threads": torch.get_num_threads(),
                          "cpu": platform.processor() or platform.machine(), "versions": environment_versions()}
    write_json(path, results)
    return results
