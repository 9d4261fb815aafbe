"""Timestep-conditioning ablation at an equal training budget: matcher IR / NFMR of two checkpoints.

    python -m benchmarks.ablation --with-t RUN_A/ckpt.pt --without-t RUN_B/best.pt \
        --data DATA/s4dm --data DATA/s4dlo --pairs 6

RUN_B is trained with ``--set denoiser.use_timestep=false`` and otherwise the same command, data, seed and
number of steps as RUN_A (the paper's g_θ(E^t, t, C) against the official code's g_θ(E^t, C)). Each data folder's
``test`` split is filtered to 4DMatch-F (``nonrigid.fourdmatch.filter_pairs``, default rule) and its first
``--pairs`` pairs are matched with the settings below; prints a markdown table (and writes it with ``--out``).
IR / NFMR are ``nonrigid.pipeline.correspondence_metrics`` with the pipeline's ``eval`` section (``--set
eval.match_thresh=0.02``), as ``nonrigid eval``, training's validation and the results page score matches.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional

SETTINGS = (("oneshot (0 steps)", 0, "gaussian"), ("S=20, Gaussian start", 20, "gaussian"),
            ("S=20, backbone start", 20, "backbone"))
"""(label, reverse steps, start) of each measured row."""


def select_test_pairs(data: str | Path, count: int) -> list:
    """The first ``count`` 4DMatch-F pairs (default filter) of ``data``'s test split, as PairRef."""
    from nonrigid.fourdmatch import FilterConfig, find_pairs, first_kept

    from diffpcr.data import split_root

    return first_kept(find_pairs(split_root(data, "test")), count, FilterConfig())[0]  # as `bench --results`


def measure(weights: str | Path, refs: list, seed: int = 0, eval_cfg=None) -> dict:
    """{label: {"IR", "NFMR", "num_correspondences", "seconds"}} means over ``refs`` for one checkpoint; matches
    scored with ``eval_cfg`` (a ``nonrigid.pipeline.EvalConfig``; None: its defaults)."""
    from nonrigid.io import load_4dmatch_npz, pair_seed
    from nonrigid.pipeline import correspondence_metrics

    from diffpcr.model import load_model, sample_and_extract

    model = load_model(weights)
    out = {}
    for label, steps, init in SETTINGS:
        rows = []
        for ref in refs:
            pair = load_4dmatch_npz(ref.path, max_points=30000, seed=seed, name=ref.name)
            t0 = time.perf_counter()
            match = sample_and_extract(model, pair, steps=steps, init=init, seed=pair_seed(pair.name, seed))
            corr = match.correspondences
            rows.append({**correspondence_metrics(pair, corr, eval_cfg), "seconds": time.perf_counter() - t0})
        out[label] = {k: sum(r[k] for r in rows) / max(1, len(rows))
                      for k in ("IR", "NFMR", "num_correspondences", "seconds")}
    return out


def _eval_config(overrides: list):
    """The pipeline's ``eval`` section with ``--set eval.KEY=VALUE`` overrides (InputError for anything else)."""
    from nonrigid.config import build_dataclass
    from nonrigid.errors import InputError
    from nonrigid.pipeline import EvalConfig, resolve_config

    for item in overrides:
        if not str(item).startswith("eval."):
            raise InputError("--set", f"{item!r}: only eval.* settings apply here")
    return build_dataclass(EvalConfig, resolve_config(overrides=overrides)["eval"], "eval")


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ablation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--with-t", required=True, help="checkpoint trained with timestep conditioning")
    parser.add_argument("--without-t", required=True, help="the same run with denoiser.use_timestep=false")
    parser.add_argument("--data", action="append", required=True, help="4DMatch-format folder (repeatable)")
    parser.add_argument("--pairs", type=int, default=6, help="first N 4DMatch-F test pairs per folder")
    parser.add_argument("--out", default=None, help="also write the table to this markdown file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="eval.KEY=VALUE",
                        help="an eval setting of IR / NFMR, e.g. eval.match_thresh=0.02 (repeatable)")
    args = parser.parse_args(argv)
    from nonrigid.errors import InputError
    from nonrigid.fsutil import write_text

    try:
        eval_cfg = _eval_config(args.overrides)
        lines = ["| data | matcher | with t: IR / NFMR | without t: IR / NFMR | pairs |", "|---|---|---|---|---|"]
        for data in args.data:
            refs = select_test_pairs(data, args.pairs)
            a, b = measure(args.with_t, refs, eval_cfg=eval_cfg), measure(args.without_t, refs, eval_cfg=eval_cfg)
            for label, _, _ in SETTINGS:
                lines.append(f"| {Path(data).name} | {label} | {a[label]['IR']:.1f} / {a[label]['NFMR']:.1f} % | "
                             f"{b[label]['IR']:.1f} / {b[label]['NFMR']:.1f} % | {len(refs)} |")
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = "\n".join(lines) + "\n"
    print(table, end="")
    if args.out:
        write_text(Path(args.out), table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
