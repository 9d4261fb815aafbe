"""The data options of the benchmarks and of the results page, added to ``nonrigid bench``.

``nonrigid`` itself declares only the options every benchmark shares (``--repeats``, ``--testdata``,
``--only``, ``--results``); this package contributes the rest through the ``nonrigid.bench_options``
entry point, and receives them back as a plain dict (``vars(args)``, argparse's attribute names).
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Optional

__all__ = ["add_bench_options", "cactus_view_pair", "data_folders", "kept_fit", "repeat_seeds", "weights_override"]


def add_bench_options(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("data benchmarks (--results: the results page; --only contamination)")
    g.add_argument("--weights", default=None, help="Diff-PCR checkpoint (default: the shipped weights)")
    g.add_argument("--ablation-weights", default=None,
                   help="checkpoint trained with denoiser.use_timestep=false (the timestep-conditioning row)")
    g.add_argument("--data-4dmatch", default=None, help="4DMatch-format folder; its test split is used")
    g.add_argument("--data-4dlomatch", default=None, help="4DLoMatch-format folder; its test split is used")
    g.add_argument("--pairs", type=int, default=None,
                   help="first N pairs after 4DMatch-F filtering (sorted; default 12 for --results, 3 for contamination)")
    g.add_argument("--split", default=None, choices=["val", "test"],
                   help="contamination: split of the --data-* folders (default test; val writes no page)")
    g.add_argument("--docs", default=None, help="contamination: folder of its page, JSON and plot (default docs)")
    g.add_argument("--steps-list", default="1,2,3,10,20,50,100", help="reverse-step counts of the matcher table")
    g.add_argument("--cactus-pairs", type=int, default=None,
                   help="cactus pose pairs rendered as partial views (default 6 for --results, 3 for contamination)")
    g.add_argument("--cactus-extent", type=float, default=1.5, help="largest side of the rescaled cactus (metres)")
    g.add_argument("--sections", default=None,
                   help="comma list of 4dmatch,4dlomatch,cactus,moose to (re)measure; others are kept from "
                        "OUT/results.json")
    g.add_argument("--cache", default=None,
                   help="folder of rendered inputs and finished rows, reused by reruns (default out/results_cache)")


def data_folders(options: dict) -> dict:
    """``{"4dmatch": folder, "4dlomatch": folder}`` for the ``--data-*`` options that were given."""
    return {name: options[key] for name, key in (("4dmatch", "data_4dmatch"), ("4dlomatch", "data_4dlomatch"))
            if options.get(key)}


def weights_override(options: Optional[dict]) -> Optional[str]:
    """The ``--weights`` checkpoint as an absolute path, for benchmarks that run ``nonrigid run`` (variants, large
    inputs) and pass it on as ``matcher.weights``; None for the shipped weights. A missing file is an InputError."""
    given = (options or {}).get("weights")
    if not given:
        return None
    path = Path(given).resolve()
    if not path.is_file():
        from nonrigid.errors import InputError

        raise InputError(given, "weights file not found")
    return str(path)


def repeat_seeds(config: dict, repeats: int) -> list[int]:
    """The seeds of ``--repeats R`` for benchmarks that rerun a case per seed: ``seed .. seed + R - 1`` (at least one)."""
    return [int(config.get("seed", 0)) + r for r in range(max(1, int(repeats)))]


def kept_fit(report: dict):
    """Which NDP fit a ``report.json`` kept: "matched", "chamfer" or "refit" (the back-end's choice against
    chamfer-only, and the refit of a kept chamfer-only fit), "fallback" (too few trusted matches: chamfer-only
    without a choice), or None (no correspondences, another back-end): ``ndp.backend.kept_fit`` of its
    ``diagnostics.backend``."""
    from ndp.backend import kept_fit as backend_kept_fit

    return backend_kept_fit((report.get("diagnostics") or {}).get("backend") or {})


def cactus_view_pair(folder: Path, a: int, b: int, path: Path, seed: int, extent: float) -> str:
    """Render cactus pose ``a`` -> ``b`` of ``folder`` (``cactus{a}.ply``, ``cactus{b}.ply``) as a 4DMatch-style pair
    of partial views to ``path`` unless it is there already; returns the ``nonrigid convert meshes`` command that
    makes the same file. Raises ``nonrigid.errors.InputError`` where a view cannot be rendered."""
    import warnings

    from nonrigid.convert import convert_meshes

    source, target = Path(folder) / f"cactus{a}.ply", Path(folder) / f"cactus{b}.ply"
    if not Path(path).is_file():
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            convert_meshes(source, target, Path(path), views=True, preset="4dmatch", seed=seed, extent=extent)
    return " ".join(shlex.quote(part) for part in [
        "nonrigid", "convert", "meshes", str(source), str(target), "--views", "--preset", "4dmatch", "--seed",
        str(seed), "--extent", f"{extent:g}", "--out", str(path)])
