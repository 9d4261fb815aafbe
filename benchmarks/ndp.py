"""``nonrigid bench --only ndp``: the NDP back-end (chamfer, no correspondences) on the real pair.

On cactus5 → cactus13 (5261 vertices, exact per-vertex ground truth): ``ndp.seconds_per_pair`` (the
deform stage, median over seeds 0..repeats-1) and ``ndp.epe_m`` (median EPE). Without ../shared/testdata
the bundled demo pair is used and the row says so.

``nonrigid bench --only ndp_warp``: the cost of warping dense points through a pyramid of the configured shape
(the interpolate stage of a large scan), without autograd in chunks of ``warp_chunk`` (the path ``warp`` takes
under ``torch.no_grad``) against the layer-by-layer path in chunks of 4 096 (the path with autograd on, taken here
with every parameter frozen so that no graph is built: what warping cost before the no-grad path). Timings are
the best of ``repeats`` runs, interleaved; the two outputs are compared.
"""

from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import torch

from nonrigid.pipeline import Pipeline

__all__ = ["bench_ndp", "bench_ndp_warp"]

WARP_POINTS = 400_000
"""Points warped by ``bench --only ndp_warp`` (a 1.35 M-vertex mesh takes about 3.4x as long)."""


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


def bench_ndp_warp(config: dict, repeats: int, testdata: Path, quiet: bool) -> dict:
    from ndp.config import NDPConfig
    from ndp.pyramid import NeuralDeformationPyramid

    backend = config["backend"] if config["backend"]["name"] == "ndp" else {}
    fields = {k: v for k, v in backend.items() if k in NDPConfig.__dataclass_fields__}
    pyramid = NeuralDeformationPyramid(NDPConfig(**fields))
    generator = torch.Generator().manual_seed(0)
    pyramid.reset_parameters(generator)
    pyramid.set_trainable(None)
    points = torch.randn(WARP_POINTS, 3, generator=generator) * 0.3
    chunk = pyramid.config.warp_chunk
    times: dict = {"no_grad": [], "layers": []}
    out = {}
    for _ in range(max(1, repeats)):
        for name in times:
            pyramid.config = pyramid.config.replace(warp_chunk=chunk if name == "no_grad" else 4096)
            with torch.set_grad_enabled(name == "layers"):
                t0 = time.perf_counter()
                out[name] = pyramid.warp(points)
                times[name].append(time.perf_counter() - t0)
    best = {name: min(values) for name, values in times.items()}
    if not quiet:
        print(f"ndp_warp {WARP_POINTS} points: no-grad path {best['no_grad']:.2f} s (chunks of {chunk}), "
              f"layer path {best['layers']:.2f} s (chunks of 4096)")
    return {
        "points": WARP_POINTS,
        "levels": pyramid.num_levels,
        "width": pyramid.config.width,
        "no_grad_seconds": best["no_grad"],
        "no_grad_chunk": chunk,
        "layers_seconds": best["layers"],
        "layers_chunk": 4096,
        "no_grad_over_layers": best["no_grad"] / best["layers"],
        "max_abs_difference": float((out["no_grad"] - out["layers"]).abs().max()),
        "seconds_all": times,
        "threads": torch.get_num_threads(),
    }
