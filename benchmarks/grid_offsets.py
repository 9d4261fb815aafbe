"""More matches from shifted grids: the matcher's ``grid_offsets`` option against the number of copies, on validation.

    python -m benchmarks.grid_offsets --data DATA/mix/val --offsets 1,2,4,6 --out docs/grid_offsets.json
    python -m benchmarks.grid_offsets --data DATA/mix/val --offsets 4,8,12,16 --support 0,0.3,0.45,0.6 \
        --support-radius 0.5 --out docs/grid_support.json

Every ``.npz`` pair under ``--data`` (a validation folder: nothing here may read a test split) is matched by the
``diffpcr`` plugin with its stored defaults and ``grid_offsets`` K for each K of ``--offsets``
(``diffpcr.model.match_with_offsets``: K copies of the pair translated by sub-voxel offsets of the coarse grid, the
matches put together), seeded by the pair's name as ``nonrigid run`` seeds it. IR, NFMR and the number of matches
are scored as ``nonrigid eval`` scores them (``nonrigid.pipeline.correspondence_metrics``), with the matcher's
seconds. With ``--support`` each K is also scored with the matches that at least that fraction of the other
copies repeat within ``--support-radius`` coarse voxels (the plugin's ``grid_support``, ``diffpcr.model.merge_copies``).
The copies of a pair are matched once, for the largest K (``diffpcr.model.offset_copies``): the offsets are a
sequence, so the first K of them are the copies of every smaller K, and a K's seconds are its copies' own. The
summary is the mean per setting (``K``, or ``K/qQ`` with a support) over the pairs of each group (the first folder under ``--data`` of a pair,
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


def _setting(k: int, q: float) -> str:
    return str(int(k)) if not q else f"{int(k)}/q{q:g}"


def evaluate(root: str | Path, offsets: list, weights: Optional[str] = None, seed: int = 0,
             limit: Optional[int] = None, quiet: bool = False, supports: tuple = (0.0,),
             support_radius: float = 0.5) -> list:
    """One row per (pair, K, q): {pair, group, offsets, support, setting, IR, NFMR, num_correspondences,
    offset_counts, seconds}."""
    from diffpcr.model import coarse_voxel_size, merge_copies, offset_copies
    from nonrigid.io import load_4dmatch_npz
    from nonrigid.pipeline import correspondence_metrics
    from nonrigid.registry import build_matcher

    root = Path(root)
    pairs = sorted(root.rglob("*.npz"))[:limit]
    if not pairs:
        from nonrigid.errors import InputError
        raise InputError(root, "no .npz pairs found")
    options = {} if weights is None else {"weights": str(weights)}
    matcher = build_matcher("diffpcr", {**options, "grid_offsets": 1}, seed=seed)
    radius = float(support_radius) * coarse_voxel_size(matcher.model)
    rows = []
    for path in pairs:
        pair = load_4dmatch_npz(path)
        parts, seconds = [], []
        for k in range(max(offsets)):  # copy k alone: the k-th offset of the sequence
            t0 = time.perf_counter()
            parts += offset_copies(matcher.model, pair, k + 1, start=k, **matcher.match_kwargs(pair))
            seconds.append(time.perf_counter() - t0)
        for k in offsets:
            for q in (supports if k > 1 else (0.0,)):  # one copy: no other grid to repeat a match
                t0 = time.perf_counter()
                corr = parts[0] if k == 1 else merge_copies(parts[:k], support=float(q), support_radius=radius)
                took = sum(seconds[:k]) + time.perf_counter() - t0
                row = {"pair": str(path.relative_to(root)), "group": _group(root, path), "offsets": int(k),
                       "support": float(q), "setting": _setting(k, q), **correspondence_metrics(pair, corr),
                       "offset_counts": corr.meta.get("offset_counts"), "seconds": took}
                rows.append(row)
                if not quiet:
                    print(f"  {row['pair']} K={k} q={q:g}: IR {row['IR']:.1f}% NFMR {row['NFMR']:.1f}% "
                          f"{row['num_correspondences']} matches ({took:.2f} s)", flush=True)
    return rows


def summarise(rows: list) -> dict:
    """{group or "all": {setting: {IR, NFMR, num_correspondences, seconds, pairs}}} (means over the pairs; the
    setting is ``K``, or ``K/qQ`` with a support test, in the order of K and then q)."""
    out: dict = {}
    for group in sorted({r["group"] for r in rows}) + ["all"]:
        chosen = [r for r in rows if group in ("all", r["group"])]
        per = {}
        for k, q in sorted({(r["offsets"], r.get("support", 0.0)) for r in chosen}):
            at = [r for r in chosen if r["offsets"] == k and r.get("support", 0.0) == q]
            key = _setting(k, q)
            per[key] = {m: statistics.fmean(r[m] for r in at) for m in ("IR", "NFMR", "num_correspondences",
                                                                         "seconds")}
            per[key]["pairs"] = len(at)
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
    parser.add_argument("--support", default="0",
                        help="grid_support fractions to score each K > 1 with (0: every match)")
    parser.add_argument("--support-radius", type=float, default=0.5, help="grid_support_radius, in coarse voxels")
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
    try:
        supports = [float(x) for x in args.support.split(",") if x.strip()]
        if not supports or not all(0.0 <= q <= 1.0 for q in supports) or not args.support_radius > 0:
            raise ValueError
    except ValueError:
        print(f"error: --support: expected comma-separated fractions in [0, 1] and a --support-radius > 0, got "
              f"{args.support!r}, {args.support_radius!r}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        rows = evaluate(args.data, offsets, args.weights, args.seed, args.limit, args.quiet, tuple(supports),
                        args.support_radius)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from diffpcr.matcher import default_weights

    weights = Path(args.weights) if args.weights else default_weights()
    result = {"command": "python -m benchmarks.grid_offsets " + " ".join(argv if argv is not None else sys.argv[1:]),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "data": str(args.data),
              "weights": str(weights), "weights_sha256": file_sha256(weights), "seed": args.seed,
              "offsets": offsets, "supports": supports, "support_radius_voxels": args.support_radius,
              "wall_s": time.perf_counter() - t0, "summary": summarise(rows), "rows": rows}
    write_json(Path(args.out), result)
    for group, per in result["summary"].items():
        print(f"{group}:")
        for key, v in per.items():
            print(f"  K={key}: IR {v['IR']:.1f} NFMR {v['NFMR']:.1f} n {v['num_correspondences']:.0f} "
                  f"{v['seconds']:.2f} s")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
