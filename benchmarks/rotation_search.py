"""Can the matcher pick the pose itself? Test-time rotation hypotheses scored by the network's own confidence.

    python -m benchmarks.rotation_search --data DATA/s4dm --pairs 6 --out docs/rotation_search.json

An experiment, not a feature: it decides whether a ``rotation_search`` matcher option would pay. The cases are those
of ``benchmarks.rotation`` (its val pairs and the same ``view_at_angle`` turn, one axis per pair and angle). For
every case, the source is turned about its centroid by each of the 24 rotations of the cube
(:func:`cube_rotations`; every rotation lies within about 63° of one of them), the one-shot head (the Lepard
matrix of the shipped weights, mutual matches above the stored threshold) matches each turned pair, and the
matches are turned back into the source's frame and scored as ``nonrigid eval`` does. A score picks one
hypothesis per case:

- ``sum_confidence``: the summed confidence of the matches (the number of right matches the network expects);
- ``mean_confidence``; ``matches``: their number;
- ``consistent``: how many the default pruner keeps (``nonrigid.pruners.ConsistencyPruner``: local length
  preservation, which a rigid turn of the source does not change, so it judges each hypothesis's matches alone);
- ``consistent_confidence``: the summed confidence of those.

Two references bound what any score could do: ``nearest`` (the hypothesis closest to the true rotation, an oracle on
the pose) and ``best`` (the hypothesis with the highest IR, an oracle on the matches). ``identity`` is the matcher
as is. The summary is the mean IR per angle of each.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

import torch

__all__ = ["SCORES", "cube_rotations", "pick", "summarise", "evaluate", "main"]

SCORES = ("sum_confidence", "mean_confidence", "matches", "consistent", "consistent_confidence")
ANGLES = (0, 60, 90, 120, 180)


def cube_rotations(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(24, 3, 3): the rotations of the cube, i.e. the signed permutation matrices of determinant +1, identity first
    (then in lexicographic order of the permutation and the signs)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            mat = torch.zeros(3, 3, dtype=torch.float64)
            mat[torch.arange(3), torch.tensor(perm)] = torch.tensor(signs, dtype=torch.float64)
            if torch.det(mat) > 0:
                out.append(mat)
    return torch.stack(out).to(dtype)


def pick(hypotheses: list, key: str) -> dict:
    """The hypothesis row a selection rule keeps: ``identity`` (the first), ``nearest`` (least ``residual_deg``),
    ``best`` (highest IR) or a score of :data:`SCORES` (highest; ties keep the earlier row)."""
    if key == "identity":
        return hypotheses[0]
    if key == "nearest":
        return min(hypotheses, key=lambda h: h["residual_deg"])
    if key == "best":
        return max(hypotheses, key=lambda h: h["IR"])
    if key not in SCORES:
        raise ValueError(f"unknown selection {key!r}")
    return max(hypotheses, key=lambda h: h[key])


def summarise(cases: list) -> dict:
    """{angle: {rule: {IR, NFMR, residual_deg}, "cases": n}}: means over the cases of each angle."""
    out = {}
    for angle in sorted({c["angle_deg"] for c in cases}):
        sel = [c for c in cases if c["angle_deg"] == angle]
        cell = {"cases": len(sel)}
        for rule in ("identity", *SCORES, "nearest", "best"):
            kept = [pick(c["hypotheses"], rule) for c in sel]
            cell[rule] = {k: statistics.fmean(h[k] for h in kept) for k in ("IR", "NFMR", "residual_deg")}
        out[f"{angle:g}"] = cell
    return out


def markdown(summary: dict) -> str:
    rules = ("identity", *SCORES, "nearest", "best")
    lines = ["| rotation between the views | " + " | ".join(f"{a}°" for a in summary) + " |",
             "|---|" + "---|" * len(summary)]
    for rule in rules:
        lines.append(f"| IR, {rule.replace('_', ' ')} | "
                     + " | ".join(f"{cell[rule]['IR']:.1f} %" for cell in summary.values()) + " |")
    return "\n".join(lines)


def evaluate(folders: list, pairs: int = 6, angles=ANGLES, seed: int = 0, quiet: bool = False) -> dict:
    """Every case and hypothesis (module docstring)."""
    from diffpcr.matcher import DiffPCRMatcher
    from diffpcr.model import sample_and_extract
    from nonrigid.io import load_4dmatch_npz, pair_seed
    from nonrigid.pipeline import correspondence_metrics
    from nonrigid.pruners import ConsistencyPruner
    from nonrigid.types import PointCloudPair

    from .rotation import _axes, _rotation_angle_deg, _val_pairs, view_at_angle

    torch.set_num_threads(1)
    matcher = DiffPCRMatcher({}, device=torch.device("cpu"), seed=seed)
    pruner = ConsistencyPruner({}, device=torch.device("cpu"), seed=seed)
    rotations = cube_rotations()
    cases = []
    for p_index, (label, ref) in enumerate(_val_pairs(folders, pairs)):
        pair = load_4dmatch_npz(ref.path, max_points=matcher.max_points, seed=seed, name=f"{label}/{ref.name}")
        axis = _axes(seed, p_index, 1)[0]
        for degrees in angles:
            t0 = time.perf_counter()
            turned = view_at_angle(pair, axis, degrees)
            settings = dict(steps=0, threshold=matcher.threshold, mutual=matcher.mutual,
                            max_points=matcher.max_points, seed=pair_seed(turned.name, seed), cap="grid",
                            matcher="oneshot")
            centre = turned.src.mean(dim=0)
            truth = turned.gt_rigid()[0].double()
            rows = []
            for index, rot in enumerate(rotations):
                r = rot.to(turned.src)
                hypothesis = PointCloudPair(src=(turned.src - centre) @ r.T + centre, tgt=turned.tgt,
                                            name=turned.name)
                with torch.no_grad():
                    corr = sample_and_extract(matcher.model, hypothesis, **settings).correspondences
                corr = dataclasses.replace(corr, src_points=(corr.src_points - centre) @ r + centre)
                metrics = correspondence_metrics(turned, corr)
                kept = pruner.prune(turned, corr)
                rows.append({"hypothesis": index, "IR": float(metrics["IR"] or 0.0),
                             "NFMR": float(metrics["NFMR"] or 0.0), "matches": len(corr),
                             "sum_confidence": float(corr.confidence.sum()),
                             "mean_confidence": float(corr.confidence.mean()) if len(corr) else 0.0,
                             "consistent": len(kept), "consistent_confidence": float(kept.confidence.sum()),
                             "residual_deg": _rotation_angle_deg((truth @ rot.T).numpy())})
            cases.append({"pair": turned.name, "angle_deg": float(degrees), "axis": [float(x) for x in axis],
                          "seconds": time.perf_counter() - t0, "hypotheses": rows})
            if not quiet:
                got = {rule: pick(rows, rule)["IR"] for rule in ("identity", "sum_confidence", "nearest", "best")}
                print(f"rotation_search: {turned.name} {degrees:5.0f} deg: " +
                      ", ".join(f"{k} {v:.1f} %" for k, v in got.items()), flush=True)
    return {"weights": str(matcher.weights), "weights_sha256": matcher.weights_sha256, "seed": int(seed),
            "pairs": sorted({c["pair"] for c in cases}), "cases": cases}


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.rotation_search",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", action="append", required=True, help="4DMatch-format folder (its val split)")
    parser.add_argument("--pairs", type=int, default=6, help="validation pairs per folder (evenly spaced)")
    parser.add_argument("--angles", default=",".join(str(a) for a in ANGLES), help="angles in degrees")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON to write")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    from nonrigid.fsutil import write_json

    t0 = time.perf_counter()
    angles = [float(a) for a in args.angles.split(",") if a.strip()]
    result = evaluate(args.data, args.pairs, angles, args.seed, args.quiet)
    result["summary"] = summarise(result["cases"])
    result["markdown"] = markdown(result["summary"])
    result["command"] = "python -m benchmarks.rotation_search " + " ".join(argv if argv is not None else sys.argv[1:])
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    result["wall_s"] = time.perf_counter() - t0
    write_json(Path(args.out), result)
    print(result["markdown"])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
