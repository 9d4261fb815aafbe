"""``nonrigid bench --only ndp``: the NDP back-end (chamfer, no correspondences) on the real pair.

On cactus5 → cactus13 (5261 vertices, exact per-vertex ground truth): ``ndp.seconds_per_pair`` (the
deform stage, median over seeds 0..repeats-1) and ``ndp.epe_m`` (median EPE). Without ../shared/testdata
the bundled demo pair is used and the row says so.
"""

from __future__ import annotations

import copy
import statistics
from pathlib import Path

from nonrigid.pipeline import Pipeline

__all__ = ["bench_ndp"]


def bench_ndp(config: dict, repeats: int, testdata: Path, quiet: bool) -> dict:
    cfg = copy.deepcopy(config)
    cfg["matcher"] = {"name": "none"}
    cfg["backend"] = dict(cfg["backend"]) if cfg["backend"]["name"] == "ndp" else {"name": "ndp"}
    cfg["refine"] = {"name": "none"}  # the back-end's own EPE: the mesh refinement after it is bench --only template
    pipeline = Pipeline(cfg)
    cactus = testdata / "cactus"
    if (cactus / "cactus5.ply").is_file():
        pair = pipeline.load(cactus / "cactus5.ply", cactus / "cactus13.ply")
        label = "cactus5.ply -> cactus13.ply"
    else:
        from nonrigid.demo import demo_pair_path

        pair = pipeline.load(pair=demo_pair_path())
        label = "bundled demo pair (../shared/testdata not found)"
    seconds, epes = [], []
    for seed in range(repeats):
        result = pipeline.run(pair, seed=seed)
        seconds.append(result.timings["deform"])
        epes.append(result.metrics["EPE"])
        if not quiet:
            print(f"ndp seed {seed}: {result.timings['deform']:.2f} s, EPE {result.metrics['EPE'] * 1000:.2f} mm")
    return {
        "pair": label,
        "seconds_per_pair": statistics.median(seconds),
        "epe_m": statistics.median(epes),
        "seconds_all": seconds,
        "epe_all_m": epes,
        "seeds": list(range(repeats)),
        "epe_before_m": float(pair.gt_flow.norm(dim=1).mean()),
    }
