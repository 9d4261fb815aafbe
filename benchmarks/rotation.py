"""Matcher inlier ratio against the rotation between the two views, without and with the rigid initialisation.

    python -m benchmarks.rotation --data DATA/s4dm --out docs/rotation_ir.json [--png docs/img/rotation_ir.png]
                                  [--pairs 6] [--axes 2] [--angles 0,30,60,90,120,150,180] [--weights W]
    nonrigid bench --only rotation [--data-4dmatch DIR] [--pairs N]

Pairs: ``--pairs`` validation pairs of each ``--data`` folder's ``val`` split, evenly spaced in name order (the
``val`` split only: no test pair is read). Each stored pair is in two camera frames (its ground-truth rotation
is the cameras' relative rotation: 3–174°, median 53° on the synthetic val splits). For every pair, angle θ and
axis (``--axes`` axes per pair, uniform on the sphere, drawn from (seed, pair, axis) so that every angle uses the
same axes) the target is first brought into the source's frame by the ground-truth rigid motion, q = Rᵀ(t_pc −
t), then turned by θ about its centroid c, q' = A(q − c) + c, with the ground truth following (R' = A,
t' = c − A c): the same non-rigid problem with exactly θ between the two views.

Two variants, both the ``diffpcr`` matcher plugin with the shipped weights (or ``--weights``) and its stored
defaults, on the pair's own grid (``grid_offsets`` 1: the shifted grids add matches, not a different ratio of
good ones, and cost four times the time; kept at 1 so figures from every shipped file compare), scored by ``nonrigid.pipeline.correspondence_metrics`` (IR and NFMR, as ``nonrigid eval``):
- ``matcher``: the matcher on the turned pair as is;
- ``rigid_init``: first ``nonrigid.pose.rigid_init`` with ``method = auto`` (what the pipeline runs for two
  geometry files, and for .npz pairs with ``--set rigid_init.method=auto``), the target moved into the source's
  frame by ``nonrigid.normalize.move_target`` as ``Pipeline._frame`` does, then the matcher. IR is scored in that
  frame, where the ground truth was moved along: the pipeline maps the matches back rigidly, which changes no
  distance. ``residual_angle_deg`` is the rotation angle of the ground-truth motion left after the stage.
A pair without matches counts IR = NFMR = 0.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

__all__ = ["ANGLES", "view_at_angle", "evaluate_pairs", "summarise", "plot", "bench_rotation", "main"]

ANGLES = (0, 30, 60, 90, 120, 150, 180)
VARIANTS = ("matcher", "rigid_init")


def _axis_angle(axis: np.ndarray, degrees: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    th = math.radians(float(degrees))
    return np.eye(3) + math.sin(th) * k + (1.0 - math.cos(th)) * (k @ k)


def _rotation_angle_deg(rot: np.ndarray):
    """Rotation angle in degrees of a (3, 3) rotation matrix (a float), or of each of a stack (..., 3, 3)."""
    rot = np.asarray(rot, dtype=np.float64)
    angle = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)))
    return float(angle) if angle.ndim == 0 else angle


def view_at_angle(pair, axis: np.ndarray, degrees: float):
    """The pair with its target in the source's frame turned by ``degrees`` about ``axis`` through the target's
    centroid (module docstring): the rotation between the two views is then exactly ``degrees``."""
    from nonrigid.types import PointCloudPair

    rot, trans = pair.gt_rigid()
    rot, trans = rot.to(pair.tgt), trans.to(pair.tgt).reshape(3)
    aligned = (pair.tgt - trans) @ rot  # Rᵀ(q − t), row-wise
    a = torch.from_numpy(_axis_angle(axis, degrees)).to(pair.tgt)
    c = aligned.mean(0)
    return PointCloudPair(src=pair.src, tgt=(aligned - c) @ a.T + c, name=pair.name, gt_s2t_flow=pair.gt_s2t_flow,
                          gt_rot=a, gt_trans=c - a @ c, gt_correspondences=pair.gt_correspondences,
                          metric_index=pair.metric_index, meta=dict(pair.meta))


def _val_pairs(folders: list, count: int) -> list:
    """(folder label, PairRef) of ``count`` evenly spaced pairs of each folder's val split."""
    from diffpcr.data import split_root
    from nonrigid.fourdmatch import find_pairs

    chosen = []
    for folder in folders:
        refs = find_pairs(split_root(folder, "val"))
        if not refs:
            continue
        picks = sorted({int(round(i)) for i in np.linspace(0, len(refs) - 1, min(int(count), len(refs)))})
        chosen += [(Path(folder).name, refs[i]) for i in picks]
    return chosen


def _axes(seed: int, pair_index: int, count: int) -> list:
    out = []
    for j in range(int(count)):
        v = np.random.default_rng([int(seed), int(pair_index), j]).normal(size=3)
        out.append(v / np.linalg.norm(v))
    return out


def evaluate_pairs(folders: list, pairs: int = 6, axes: int = 2, angles=ANGLES, weights: Optional[str] = None,
                   seed: int = 0, quiet: bool = False) -> dict:
    """Every (pair, angle, axis, variant) row (module docstring) and the run's settings."""
    from diffpcr.matcher import DiffPCRMatcher
    from nonrigid.io import load_4dmatch_npz
    from nonrigid.normalize import move_target
    from nonrigid.pipeline import correspondence_metrics
    from nonrigid.pose import RigidInitConfig, rigid_init

    torch.set_num_threads(1)
    options = {"grid_offsets": 1, **({"weights": str(weights)} if weights else {})}
    matcher = DiffPCRMatcher(options, device=torch.device("cpu"), seed=seed)
    rigid_cfg = RigidInitConfig(method="auto")
    chosen = _val_pairs(folders, pairs)
    rows = []
    for p_index, (label, ref) in enumerate(chosen):
        pair = load_4dmatch_npz(ref.path, max_points=matcher.max_points, seed=seed, name=f"{label}/{ref.name}")
        stored = _rotation_angle_deg(pair.gt_rigid()[0].double().numpy())
        for degrees in angles:
            for a_index, axis in enumerate(_axes(seed, p_index, axes)):
                turned = view_at_angle(pair, axis, degrees)
                for variant in VARIANTS:
                    t0 = time.perf_counter()
                    inner, init = turned, {}
                    if variant == "rigid_init":
                        pose, diag = rigid_init(turned.src, turned.tgt, rigid_cfg, seed=seed, method="auto")
                        if pose is not None:
                            inner = move_target(turned, *pose)
                        init = {"rigid_init": diag["chosen"], "rigid_init_s": diag.get("seconds")}
                    torch.manual_seed(seed)
                    with torch.no_grad():
                        corr = matcher.match(inner)
                    m = correspondence_metrics(inner, corr)
                    rot, _ = inner.gt_rigid()
                    row = {"pair": turned.name, "angle_deg": float(degrees), "axis": [float(x) for x in axis],
                           "axis_index": a_index, "variant": variant, "IR": float(m["IR"] or 0.0),
                           "NFMR": float(m["NFMR"] or 0.0), "num_correspondences": int(m["num_correspondences"]),
                           "residual_angle_deg": _rotation_angle_deg(rot.double().cpu().numpy()),
                           "stored_angle_deg": stored,
                           "seconds": time.perf_counter() - t0, **init}
                    rows.append(row)
                    if not quiet:
                        print(f"rotation: {row['pair']} {degrees:5.0f} deg axis {a_index} {variant:>10}: IR "
                              f"{row['IR']:5.1f} % NFMR {row['NFMR']:5.1f} % ({row['num_correspondences']} matches, "
                              f"residual {row['residual_angle_deg']:.0f} deg, {row['seconds']:.1f} s)", flush=True)
    return {"pairs": [f"{label}/{ref.name}" for label, ref in chosen], "angles_deg": [float(a) for a in angles],
            "axes_per_pair": int(axes), "seed": int(seed), "weights": str(matcher.weights),
            "weights_sha256": matcher.weights_sha256, "sampler": {"steps": matcher.sampler.steps,
                                                                  "init": matcher.sampler.init},
            "grid_offsets": int(matcher.options.grid_offsets),
            "rows": rows}


def summarise(rows: list) -> dict:
    """{variant: {angle: {IR, IR_std, NFMR, NFMR_std, residual_angle_deg, cases}}} (means over pairs and axes)."""
    out: dict = {}
    for variant in VARIANTS:
        per = {}
        for angle in sorted({r["angle_deg"] for r in rows}):
            sel = [r for r in rows if r["variant"] == variant and r["angle_deg"] == angle]
            if not sel:
                continue

            def stats(key):
                values = [r[key] for r in sel]
                return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)

            ir, ir_sd = stats("IR")
            nf, nf_sd = stats("NFMR")
            per[f"{angle:g}"] = {"IR": ir, "IR_std": ir_sd, "NFMR": nf, "NFMR_std": nf_sd,
                                 "residual_angle_deg": stats("residual_angle_deg")[0], "cases": len(sel)}
        out[variant] = per
    return out


def plot(summary: dict, path: Path, title: str) -> None:
    """IR and NFMR (mean ± std over pairs and axes) against the angle, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"matcher": "matcher as is", "rigid_init": "rigid init (auto) + matcher"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
    for ax, key in zip(axes, ("IR", "NFMR")):
        for variant, per in summary.items():
            x = [float(a) for a in per]
            y = np.array([v[key] for v in per.values()])
            sd = np.array([v[f"{key}_std"] for v in per.values()])
            ax.plot(x, y, marker="o", label=labels.get(variant, variant))
            ax.fill_between(x, y - sd, y + sd, alpha=0.15)
        ax.set_xlabel("rotation between the views (degrees)")
        ax.set_ylabel(f"{key} (%)")
        ax.set_xticks([0, 30, 60, 90, 120, 150, 180])
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _run(folders: list, pairs: int, axes: int, angles, weights, seed: int, quiet: bool, command: str) -> dict:
    t0 = time.perf_counter()
    result = evaluate_pairs(folders, pairs=pairs, axes=axes, angles=angles, weights=weights, seed=seed, quiet=quiet)
    import os

    return {"command": command, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "load_average": list(os.getloadavg())},
            "wall_s": time.perf_counter() - t0, "data": [str(f) for f in folders],
            "summary": summarise(result["rows"]), **result}


def bench_rotation(config: dict, repeats: int, testdata: Path, quiet: bool, options: Optional[dict] = None) -> dict:
    """Entry point ``nonrigid.benchmarks: rotation`` (on request): the summary over the val split of
    ``--data-4dmatch`` (default DATA/s4dm), ``--pairs`` pairs (default 3), one axis per pair."""
    options = dict(options or {})
    folder = Path(options.get("data_4dmatch") or "DATA/s4dm")
    if not folder.exists():
        return {"skipped": f"no data at {folder} (pass --data-4dmatch DIR)"}
    weights = (config.get("matcher") or {}).get("weights")
    result = _run([folder], int(options.get("pairs") or 3), 1, ANGLES, weights, int(config.get("seed", 0)), quiet,
                  "nonrigid bench --only rotation")
    return {k: result[k] for k in ("summary", "pairs", "weights", "wall_s")}


bench_rotation.on_request = True


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.rotation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", action="append", required=True, help="4DMatch-format folder (its val split)")
    parser.add_argument("--pairs", type=int, default=6, help="validation pairs per folder (evenly spaced)")
    parser.add_argument("--axes", type=int, default=2, help="random rotation axes per pair")
    parser.add_argument("--angles", default=",".join(str(a) for a in ANGLES), help="angles in degrees")
    parser.add_argument("--weights", default=None, help="Diff-PCR checkpoint (default: the shipped weights)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON to write")
    parser.add_argument("--png", default="docs/img/rotation_ir.png", help="plot to write ('' for none)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    angles = [float(a) for a in args.angles.split(",") if a.strip()]
    command = "python -m benchmarks.rotation " + " ".join(argv if argv is not None else sys.argv[1:])
    result = _run(args.data, args.pairs, args.axes, angles, args.weights, args.seed, args.quiet, command)
    from nonrigid.fsutil import write_json

    write_json(Path(args.out), result)
    if args.png:
        plot(result["summary"], Path(args.png),
             f"Diff-PCR matcher ({Path(result['weights']).name}) vs view rotation: {len(result['pairs'])} val pairs "
             f"x {args.axes} random axes")
    for variant, per in result["summary"].items():
        print(f"{variant:>10}: " + "  ".join(f"{a}° {v['IR']:.1f}/{v['NFMR']:.1f}" for a, v in per.items()))
    print(f"wrote {args.out}" + (f" and {args.png}" if args.png else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
