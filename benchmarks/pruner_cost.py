"""``bench --only pruner``: what the pruning stage costs at 4DMatch size, against the NDP fit it feeds.

The pair: 30 000 points sampled on the real cactus5 mesh and 30 000 on cactus13 (independent samples,
exact ground truth through the shared triangles' barycentric coordinates); without ../shared/testdata a
synthetic smooth deformation of a sampled sphere. 1 000 ground-truth matches, half of them given uniformly
drawn wrong targets. ``pruner.seconds_per_pair`` is the median over repeats of the default pruner's
``prune``; ``pruner.ndp_seconds`` the default back-end's fit on the pruned matches (median over seeds);
``pruner.ratio`` their quotient (the target: at most 0.1).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from nonrigid.types import PointCloudPair

__all__ = ["bench_pruner", "sampled_pair"]

NUM_POINTS = 30_000
NUM_MATCHES = 1_000


def sampled_pair(testdata: Path, num_points: int = NUM_POINTS, seed: int = 0) -> tuple[PointCloudPair, str]:
    """(pair with exact ground truth, description) of num_points per cloud."""
    folder = testdata / "cactus"
    rng = np.random.default_rng(seed)
    if (folder / "cactus5.ply").is_file():
        import trimesh

        mesh_a = trimesh.load(folder / "cactus5.ply", process=False)
        mesh_b = trimesh.load(folder / "cactus13.ply", process=False)

        def sample(count: int) -> tuple[np.ndarray, np.ndarray]:
            faces = rng.choice(len(mesh_a.faces), size=count, p=mesh_a.area_faces / mesh_a.area)
            bary = rng.dirichlet(np.ones(3), size=count)
            return faces, bary

        def place(mesh, faces, bary) -> np.ndarray:
            return np.einsum("nk,nkd->nd", bary, mesh.vertices[mesh.faces[faces]])

        faces, bary = sample(num_points)
        src = place(mesh_a, faces, bary)
        flow = place(mesh_b, faces, bary) - src
        tgt = place(mesh_b, *sample(num_points))
        label = f"{num_points} points sampled on cactus5.ply and cactus13.ply (exact barycentric ground truth)"
    else:
        v = rng.normal(size=(num_points, 3))
        src = 0.4 * v / np.linalg.norm(v, axis=1, keepdims=True)
        flow = 0.05 * np.stack([np.sin(2 * src[:, 2]), np.cos(2 * src[:, 0]), np.sin(3 * src[:, 1])], 1)
        w = rng.normal(size=(num_points, 3))
        w = 0.4 * w / np.linalg.norm(w, axis=1, keepdims=True)
        tgt = w + 0.05 * np.stack([np.sin(2 * w[:, 2]), np.cos(2 * w[:, 0]), np.sin(3 * w[:, 1])], 1)
        label = f"{num_points} points on a deformed sphere (../shared/testdata not found)"
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    pair = PointCloudPair(as_t(src), as_t(tgt), name="pruner-bench", gt_s2t_flow=as_t(flow))
    return pair, label


def bench_pruner(config: dict, repeats: int, testdata: Path, quiet: bool) -> dict:
    from nonrigid.pipeline import Pipeline, resolve_config

    from .contamination import contaminate

    pipeline = Pipeline(resolve_config(base={"matcher": {"name": "gt", "max_matches": NUM_MATCHES},
                                             "export": {"preview": False}}, seed=config["seed"],
                                       device=config["device"]))
    pair, label = sampled_pair(testdata)
    pair = pair.to(pipeline.device)
    clean = pipeline.matcher.match(pair)
    corr, _ = contaminate(pair, clean, 0.5, "uniform", torch.Generator().manual_seed(0))
    prune_seconds, ndp_seconds, epes = [], [], []
    pruned = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        pruned = pipeline.pruner.prune(pair, corr)
        prune_seconds.append(time.perf_counter() - t0)
    for seed in range(max(1, repeats)):
        result = pipeline.register(pair, corr, seed=seed)
        ndp_seconds.append(result.timings["deform"])
        epes.append(result.metrics["EPE"])
    out = {
        "pair": label, "num_matches": len(corr), "kept": len(pruned), "pruner": pipeline.pruner_name,
        "seconds_per_pair": statistics.median(prune_seconds), "seconds_all": prune_seconds,
        "ndp_seconds": statistics.median(ndp_seconds), "ndp_seconds_all": ndp_seconds,
        "ratio": statistics.median(prune_seconds) / statistics.median(ndp_seconds),
        "epe_m": statistics.median(epes), "torch_threads": torch.get_num_threads(),
    }
    if not quiet:
        print(f"pruner: {out['seconds_per_pair']:.3f} s for {len(corr)} matches ({len(pruned)} kept); NDP fit "
              f"{out['ndp_seconds']:.2f} s; ratio {out['ratio']:.3f}")
    return out
