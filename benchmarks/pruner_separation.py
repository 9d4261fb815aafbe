"""How well the consistency pruner's support separates correct from wrong matches, per setting (validation only).

``python -m benchmarks.pruner_separation --data-4dmatch DATA/s4dm --data-4dlomatch DATA/s4dlo --out
docs/pruner_separation_val.json``: on the first ``--pairs`` 4DMatch-F pairs of each folder's ``val`` split,
``NUM_MATCHES`` ground-truth matches contaminated as in the contamination benchmark, the support
(``nonrigid.pruners.clique_support``) of the correct and of the wrong matches for every (radius, tol_abs,
tol_rel) of ``SETTINGS``. No NDP fit: seconds per pair. This is the run that chose the pruner's tolerances.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from nonrigid.errors import InputError
from nonrigid.fsutil import write_json
from nonrigid.io import load_4dmatch_npz, pair_seed

__all__ = ["SETTINGS", "CASES", "separation", "main"]

SETTINGS = ((0.5, 0.03, 0.15), (0.5, 0.01, 0.05), (0.3, 0.01, 0.1), (1.0, 0.01, 0.1), (0.3, 0.005, 0.05))
CASES = (("uniform", 0.8), ("uniform", 0.95), ("structured", 0.5))
NUM_MATCHES = 300


def _quantiles(values: torch.Tensor, qs: tuple[float, ...]) -> list[float]:
    if values.numel() == 0:
        return [float("nan")] * len(qs)
    return [float(v) for v in values.float().quantile(torch.tensor(qs))]


def separation(pair, clean, seed: int = 0) -> list[dict]:
    """Rows {case, fraction, radius, tol_abs, tol_rel, correct_p10_p50, wrong_p50_p90_p99, compatible_share}."""
    from nonrigid.pruners import clique_support, cloud_extent, length_compatibility

    from .contamination import contaminate

    extent = cloud_extent(pair.src)
    rows = []
    for kind, fraction in CASES:
        gen = torch.Generator().manual_seed(pair_seed(f"{pair.name}:{kind}:{fraction}", seed))
        corr, wrong = contaminate(pair, clean, fraction, kind, gen)
        for radius, tol_abs, tol_rel in SETTINGS:
            graph = length_compatibility(corr.src_points.float(), corr.tgt_points.float(), radius * extent,
                                         tol_abs * extent, tol_rel)
            support = clique_support(graph.compatible)
            rows.append({"case": kind, "fraction": fraction, "radius": radius, "tol_abs": tol_abs, "tol_rel": tol_rel,
                         "correct_p10_p50": _quantiles(support[~wrong], (0.1, 0.5)),
                         "wrong_p50_p90_p99": _quantiles(support[wrong], (0.5, 0.9, 0.99)),
                         "compatible_share": float(graph.compatible.sum() / graph.neighbours.sum().clamp(min=1))})
    return rows


def main(argv: list[str] | None = None) -> int:
    from nonrigid.pipeline import Pipeline, resolve_config

    from .contamination import _synthetic_sets

    parser = argparse.ArgumentParser(prog="python -m benchmarks.pruner_separation", description=__doc__.split("\n")[0])
    parser.add_argument("--data-4dmatch")
    parser.add_argument("--data-4dlomatch")
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--out", default="docs/pruner_separation_val.json")
    args = parser.parse_args(argv)
    data = {k: v for k, v in (("4dmatch", args.data_4dmatch), ("4dlomatch", args.data_4dlomatch)) if v}
    try:
        if not data:
            raise InputError("--data-4dmatch", "give at least one 4DMatch-format folder")
        sets = _synthetic_sets(data, "val", args.pairs)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    matcher = Pipeline(resolve_config(base={"matcher": {"name": "gt", "max_matches": NUM_MATCHES}})).matcher
    command = " ".join(["python", "-m", "benchmarks.pruner_separation"] + (argv if argv is not None else sys.argv[1:]))
    out = {"command": command, "num_matches": NUM_MATCHES, "sets": {}}
    for name, spec in sets.items():
        out["sets"][name] = {"info": spec["info"], "pairs": {}}
        for pair_name, path in spec["pairs"]:
            pair = load_4dmatch_npz(path, max_points=30000, seed=0, name=pair_name)
            out["sets"][name]["pairs"][pair_name] = separation(pair, matcher.match(pair))
            print(f"{name} {pair_name}: done", flush=True)
    write_json(Path(args.out), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
