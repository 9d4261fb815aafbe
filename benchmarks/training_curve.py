"""The validation curve of the shipped Diff-PCR weights' training, across runs: a JSON appended to, and its plot.

    python -m benchmarks.training_curve RUN [RUN ...] \
        [--json diffpcr/weights/diffpcr_small_curve.json] [--png diffpcr/weights/diffpcr_small_curve.png] \
        [--start-from diffpcr/weights/diffpcr_small.pt [--start-val-data DIR] [--start-set sampler.init=gaussian]]

Each RUN is a ``nonrigid train`` folder; every row of its ``val_log.jsonl`` (step, epoch, IR, NFMR, score =
IR + NFMR, pairs, reverse steps, cumulative ``cpu_hours`` and ``wall_hours``, device, processes) becomes a point,
unless the JSON already holds that run's step (so a rerun after more training appends only the new rows). The
hours are cumulative over the lineage (``--resume`` and ``--init-weights ... --resume-schedule-from-provenance``
carry them), so points of consecutive runs of a few hours each line up on one axis.

``--start-from W``: when the JSON is new, its first point is weights W at their recorded step and epoch and at
the cumulative hours their provenance records (0 where it records none: the hours then count from W, which is
what a run started with ``--init-weights W --resume-schedule-from-provenance`` counts too). With
``--start-val-data DIR`` that point is validated now as ``nonrigid train`` validates (``diffpcr.train.validate``,
``--start-val-steps`` reverse steps, seed 0, the default eval settings; ``--start-set`` applies inference
options first, e.g. ``sampler.init=gaussian``, the start the training config validates with); otherwise it
carries only the score W's provenance recorded.

The plot: IR, NFMR and their sum against cumulative CPU-hours (``--x wall_hours`` for GPU runs), one marker
style per device. Points are only comparable when they were validated on the same pairs with the same settings:
the JSON keeps each point's pairs and steps, and the plot marks a change of either.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Optional

__all__ = ["load_curve", "add_run", "start_point", "plot_curve", "main"]

_KEYS = ("step", "epoch", "IR", "NFMR", "score", "pairs", "steps", "cpu_hours", "wall_hours", "device", "world")


def load_curve(path: Path) -> dict:
    """The curve JSON at ``path``, or a new empty one."""
    if Path(path).is_file():
        return json.loads(Path(path).read_text())
    return {"format": "diffpcr-training-curve", "version": 1, "points": []}


def start_point(weights: Path, val_data: Optional[Path] = None, overrides: Optional[list] = None,
                val_steps: int = 5) -> dict:
    """The point of weights ``weights`` (module docstring): their provenance, validated on ``val_data`` if given."""
    from diffpcr.model import load_checkpoint
    from nonrigid.fsutil import file_sha256

    ckpt = load_checkpoint(weights, "cpu")
    prov = ckpt.payload.get("provenance") or {}
    last = prov.get("last_val") or {}
    point = {"run": f"weights {Path(weights).name}", "sha256": file_sha256(weights), "step": prov.get("step"),
             "epoch": prov.get("epoch"), "IR": None, "NFMR": None, "score": last.get("score"), "pairs": None,
             "steps": None, "cpu_hours": float(prov.get("cpu_hours") or 0.0),
             "wall_hours": float(prov.get("wall_hours") or 0.0), "device": None, "world": None,
             "hours_recorded": prov.get("cpu_hours") is not None, "source": "provenance"}
    if val_data is not None:
        import torch

        from diffpcr.data import FourDMatchPairs, split_root
        from diffpcr.export import _as_shipped
        from diffpcr.train import DistInfo, validate
        from nonrigid.pipeline import EvalConfig

        model = _as_shipped(weights, list(overrides or []))
        dataset = FourDMatchPairs(split_root(val_data, "val"), model.cfg, augment=False, seed=0)
        with torch.no_grad():
            m = validate(model, dataset, int(val_steps), 0, DistInfo(0, 1, torch.device("cpu"), False), None,
                         EvalConfig())
        point.update({"IR": m["IR"], "NFMR": m["NFMR"], "score": m["IR"] + m["NFMR"], "pairs": m["pairs"],
                      "steps": m["steps"], "source": f"validated {time.strftime('%Y-%m-%d')}",
                      "val_data": str(val_data), "overrides": list(overrides or [])})
    return point


def add_run(curve: dict, run: Path) -> int:
    """Append the rows of ``run``'s ``val_log.jsonl`` the curve lacks; returns how many were added."""
    log = Path(run) / "val_log.jsonl"
    if not log.is_file():
        raise FileNotFoundError(f"{log}: no validation log")
    have = {(p.get("run"), p.get("step")) for p in curve["points"]}
    added = 0
    for line in log.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            break  # a torn last line
        key = (str(run), row.get("step"))
        if key in have:
            continue
        curve["points"].append({"run": str(run), **{k: row.get(k) for k in _KEYS}})
        have.add(key)
        added += 1
    return added


def _branches(points: list, x: str) -> list:
    """One polyline per run, in the order the runs entered the curve: its own points by ``x``, preceded by the
    point it branched from (the last point of an earlier run below its first ``x``: a run continued from shipped
    weights starts where those weights were validated, not at the end of a later run on the same axis)."""
    runs: dict = {}
    for p in points:
        runs.setdefault(str(p.get("run")), []).append(p)
    drawn: list = []
    lines = []
    for run_points in runs.values():
        run_points = sorted(run_points, key=lambda p: (p[x], p.get("step") or 0))
        before = [p for p in drawn if p[x] < run_points[0][x]]
        anchor = [max(before, key=lambda p: (p[x], p.get("step") or 0))] if before else []
        lines.append(anchor + run_points)
        drawn += run_points
    return lines


def plot_curve(curve: dict, path: Path, x: str = "cpu_hours") -> None:
    """IR, NFMR and IR + NFMR against ``x`` (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = [p for p in curve["points"] if p.get(x) is not None]
    points.sort(key=lambda p: (p[x], p.get("step") or 0))
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for key, style, color in (("score", "-", "tab:blue"), ("IR", "--", "tab:orange"), ("NFMR", ":", "tab:green")):
        for i, line in enumerate(_branches([p for p in points if p.get(key) is not None], x)):
            ax.plot([p[x] for p in line], [p[key] for p in line], style, color=color, marker="o", markersize=3,
                    label=(("IR + NFMR" if key == "score" else key) if i == 0 else None))
    for p in points:
        if str(p.get("run", "")).startswith("weights "):
            ax.annotate(p["run"][len("weights "):], (p[x], p.get("score") or 0), fontsize=7,
                        textcoords="offset points", xytext=(4, -14))
    settings = [(p.get("pairs"), p.get("steps")) for p in points if p.get("pairs") is not None]
    for i in range(1, len(settings)):
        if settings[i] != settings[i - 1]:
            ax.axvline([p for p in points if p.get("pairs") is not None][i][x], color="grey", lw=0.5)
    ax.set_xlabel("cumulative CPU-hours" if x == "cpu_hours" else "cumulative wall hours")
    ax.set_xlim(left=0.0, right=max([p[x] for p in points] + [0.0]) * 1.05 or 1.0)
    ax.set_ylabel("validation (%)")
    ax.set_title("diffpcr_small: validation during training (nonrigid train's val_log)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.training_curve", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", help="nonrigid train run folders (with val_log.jsonl)")
    parser.add_argument("--json", default="diffpcr/weights/diffpcr_small_curve.json")
    parser.add_argument("--png", default="diffpcr/weights/diffpcr_small_curve.png", help="'' for no plot")
    parser.add_argument("--start-from", default=None, help="weights whose record starts a new curve")
    parser.add_argument("--start-val-data", default=None, help="validate the start point on these pairs")
    parser.add_argument("--start-set", action="append", default=[], metavar="KEY=VALUE",
                        help="inference option for that validation, e.g. sampler.init=gaussian")
    parser.add_argument("--start-val-steps", type=int, default=5)
    parser.add_argument("--x", default="cpu_hours", choices=["cpu_hours", "wall_hours"])
    args = parser.parse_args(argv)
    from nonrigid.fsutil import write_json

    curve = load_curve(Path(args.json))
    if not curve["points"] and args.start_from:
        curve["points"].append(start_point(Path(args.start_from),
                                           Path(args.start_val_data) if args.start_val_data else None,
                                           args.start_set, args.start_val_steps))
    added = 0
    for run in args.runs:
        added += add_run(curve, Path(run))
    curve["updated"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    write_json(Path(args.json), curve)
    if args.png:
        plot_curve(curve, Path(args.png), args.x)
    print(f"{args.json}: {len(curve['points'])} points ({added} new)" + (f"; plot {args.png}" if args.png else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
