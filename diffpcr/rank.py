"""Rank checkpoints by the export's comparison, best first, before the (much longer) gate.

    python -m diffpcr.rank --val-data DATA/mix --set sampler.init=backbone RUN/epochs/*.pt RUN/avg_26_30.pt

Each checkpoint is scored as ``python -m diffpcr.export --only-if-better`` scores a candidate
(``diffpcr.export.validation_score``: IR + NFMR on the validation pairs, 5 reverse steps, seed 0, with the ``--set``
inference options applied), so the shipped file's own score, when it is among them (no ``--set`` applies to it
then: pass it as ``--shipped FILE``), is the bar a candidate has to clear. Nothing is written but ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

from nonrigid.errors import InputError

from .export import rank_checkpoints

__all__ = ["main"]


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffpcr.rank", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of `nonrigid train` or diffpcr.average")
    parser.add_argument("--val-data", required=True, help="validation pairs (DIR/val or DIR)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="inference option applied to every checkpoint, e.g. sampler.init=backbone")
    parser.add_argument("--shipped", default=None, help="the shipped file, scored as it is (its stored settings)")
    parser.add_argument("--val-steps", type=int, default=5, help="reverse steps (default 5, the export's)")
    parser.add_argument("--val-limit", type=int, default=None, help="at most this many validation pairs")
    parser.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    try:
        rows = rank_checkpoints(args.checkpoints, args.val_data, args.overrides, args.val_steps, args.val_limit)
        if args.shipped:
            shipped = rank_checkpoints([args.shipped], args.val_data, [], args.val_steps, args.val_limit)[0]
            rows = sorted(rows + [{**shipped, "shipped": True}], key=lambda r: -r["score"])
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for row in rows:
        mark = "  (shipped)" if row.get("shipped") else ""
        print(f"{row['score']:6.1f}  IR {row['IR']:5.1f}  NFMR {row['NFMR']:5.1f}  step {row['step']}  "
              f"{row['path']}{mark}")
    if args.out:
        from pathlib import Path

        from nonrigid.fsutil import write_json

        write_json(Path(args.out), {"val_data": args.val_data, "overrides": args.overrides,
                                    "val_steps": args.val_steps, "val_limit": args.val_limit, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
