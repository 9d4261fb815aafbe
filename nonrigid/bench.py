"""``bench``: performance benchmarks, as medians over repeats taken in one run, written to bench.json.

The benchmarks themselves are plugins (``nonrigid.benchmarks`` entry points; this repository's are in
the ``benchmarks`` package): nonrigid only finds them, runs the ones asked for and writes bench.json.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path

import torch

from .fsutil import write_json
from .pipeline import environment_versions

__all__ = ["run_bench", "default_testdata"]


def default_testdata() -> Path:
    return Path(__file__).resolve().parents[1].parent / "shared" / "testdata"


def _all_benchmarks() -> dict:
    """The ``nonrigid.benchmarks`` entry points: ``fn(config, repeats, testdata, quiet) -> dict``."""
    from importlib import metadata

    found = {}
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
