"""More matches from shifted grids: the matcher's ``grid_offsets`` option against the number of copies, on validation.

    python -m benchmarks.grid_offsets --data DATA/mix/val --offsets 1,2,4,6 --out docs/grid_offsets.json

Every ``.npz`` pair under ``--data`` (a validation folder: nothing here may read a test split) is matched by the
``diffpcr`` plugin with its stored defaults and ``grid_offsets`` K for each K of ``--offsets``
(``diffpcr.model.match_with_offsets``: K copies of the pair translated by sub-voxel offsets of the coarse grid, the
matches put together), seeded by the pair's name as ``nonrigid run`` seeds it. IR, NFMR and the number of matches
are scored as ``nonrigid eval`` scores them (``nonrigid.pipeline.correspondence_metrics``), with the matcher's
seconds. The summary is the mean per K over the pairs of each group (the first folder under ``--data`` of a pair,
its prefix before the first ``_``: ``4dm`` and ``4dlo`` for ``DATA/mix/val``) and over all of them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

__all__ = ["evaluate", "summarise", "main"]


def _group(root: Path, path: Path) -> str:
    parts = path.relative_to(root).parts
    return parts[0].split("_", 1)[0] if len(parts) > 1 else "pairs"


def evaluate(root: str | Path, offsets: list, weights: Optional[str] = None, seed: int = 0,
             limit: Optional[int] = None, quiet: bool = False) -> list:
    """One row per (pair, K): {pair, group, offsets, IR, NFMR, num_correspondences, offset_counts, seconds}."""
    from nonrigid.io import load_4dmatch_npz
    from nonrigid.pipeline import correspondence_metrics
    from nonrigid.registry import build_matcher

    root = Path(root)
    pairs = sorted(root.rglob("*.npz"))[:limit]
    if not pairs:
        from nonrigid.errors import InputError

        raise InputError(root, "no .npz pairs found")
    options = {} if weights is None else {"weights": str(weights)}
    matchers = {k: build_matcher("diffpcr", {**options, "grid_offsets": int(k)}, seed=seed) for k in offsets}
    rows = []
    for path in pairs:
        pair = load_4dmatch_npz(path)
        for k, matcher in matchers.items():
            t0 = time.perf_counter()
            corr = matcher.match(pair)
            seconds = time.perf_counter() - t0
            row = {"pair": str(path.relative_to(root)), "group": _group(root, path), "offsets": int(k),
                   **correspondence_metrics(pair, corr), "offset_counts": corr.meta.get("offset_counts"),
                   "seconds": seconds}
            rows.append(row)
            if not quiet:
                print(f"  {row['pair']} K={k}: IR {row['IR']:.1f}% NFMR {row['NFMR']:.1f}% "
                      f"{row['num_correspondences']} matches ({seconds:.2f} s)", flush=True)
    return rows


def summarise(rows: list) -> dict:
    """{group or "all": {K: {IR, NFMR, num_correspondences, seconds, pairs}}} (means over the pairs)."""
    out: dict = {}
    for group in sorted({r["group"] for r in rows}) + ["all"]:
        chosen = [r for r in rows if group in ("all", r["group"])]
        per = {}
        for k in sorted({r["offsets"] for r in chosen}):
            at = [r for r in chosen if r["offsets"] == k]
            per[str(k)] = {m: statistics.fmean(r[m] for r in at) for m in ("IR", "NFMR", "num_correspondences",
                                                                             "seconds")}
            per[str(k)]["pairs"] = len(at)
        out[group] = per
    return out


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.grid_offsets", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a folder of validation pairs (.npz, searched recursively)")
    parser.add_argument("--offsets", default="1,2,4,6", help="the values of grid_offsets to compare")
    parser.add_argument("--weights", default=None, help="Diff-PCR checkpoint (default: the shipped weights)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="at most this many pairs (sorted by path)")
    parser.add_argument("--out", required=True, help="JSON to write")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    from nonrigid.errors import InputError
    from nonrigid.fsutil import file_sha256, write_json

    try:
        offsets = [int(x) for x in args.offsets.split(",") if x.strip()]
        if not offsets or min(offsets) < 1:
            raise ValueError
    except ValueError:
        print(f"error: --offsets: expected comma-separated integers >= 1, got {args.offsets!r}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        rows = evaluate(args.data, offsets, args.weights, args.seed, args.limit, args.quiet)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from diffpcr.matcher import default_weights

    weights = Path(args.weights) if args.weights else default_weights()
    result = {"command": "python -m benchmarks.grid_offsets " + " ".join(argv if argv is not None else sys.argv[1:]),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "data": str(args.data),
              "weights": str(weights), "weights_sha256": file_sha256(weights), "seed": args.seed,
              "offsets": offsets, "wall_s": time.perf_counter() - t0, "summary": summarise(rows), "rows": rows}
    write_json(Path(args.out), result)
    for group, per in result["summary"].items():
        cells = (f"K={k} IR {v['IR']:.1f} NFMR {v['NFMR']:.1f} n {v['num_correspondences']:.0f}" for k, v in per.items())
        print(f"{group:>6}: " + "  ".join(cells))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
