"""``nonrigid bench --only matcher``: cost of one reverse step against the backbone + initial matcher.

On a 4DMatch-size pair (about 2000 superpoints per cloud at the paper's 0.04 m coarse grid):
- the real moose pair of ``../shared/testdata`` (``moose_4dmatch_depth/landmark/moose_match_pred.npz``: its raw clouds
  ``s_pcd_raw`` 19 499 and ``t_pcd_raw`` 18 411 points, Lepard's export of a 4DMatch pair) when present,
- else a procedural pair: ~20 000 points per cloud sampled on a wavy 1.6 m × 1.6 m sheet, the target a bent and
  rigidly moved copy sampled independently.

Timed, on the config's device (CUDA synchronised), medians over ``repeats``, same pair and run:
- ``preprocess_s``: ``build_batch`` (grid subsampling and radius neighbours, numpy on the CPU);
- ``backbone_forward_s``: KPConv backbone + Lepard head (the ``oneshot`` network, the paper's "backbone");
- ``reverse_step_s``: one reverse step (denoiser g_θ + DDIM update), the time of an S-step ``DiffPCR.sample`` from
  Gaussian noise divided by S (``steps_timed``);
- ``ratio`` = reverse_step_s / backbone_forward_s (target ≤ 0.5: "lightweight denoising module").
Without ``matcher.weights`` a randomly initialised paper-preset model is timed: the cost does not depend on the
trained values. Neighbour limits absent from the config are calibrated on the pair itself (as training would).
"""

from __future__ import annotations

import dataclasses

import statistics
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from diffpcr.config import DiffPCRConfig, presets
from diffpcr.model import DiffPCR, load_model
from diffpcr.preprocess import calibrate_neighbour_limits
from nonrigid.devices import synchronize

__all__ = ["bench_matcher", "procedural_pair", "bench_pair", "time_model"]

_MOOSE = Path("moose_4dmatch_depth") / "landmark" / "moose_match_pred.npz"
# Procedural sheet: side length (m) and points per cloud chosen so that the 0.04 m coarse grid holds ≈ 2000 nodes
# and the point spacing (≈ 1.1 cm) is close to a 4DMatch depth cloud's.
_SHEET_SIDE = 1.6
_SHEET_POINTS = 20000
_STEPS_TIMED = 3
_TARGET_RATIO = 0.5  # the target: one reverse step costs at most half of backbone + initial matcher


def procedural_pair(num_points: int = _SHEET_POINTS, side: float = _SHEET_SIDE, seed: int = 0
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """(src (P, 3), tgt (P, 3)) float32: a wavy sheet and an independently sampled, bent, rotated copy."""
    rng = np.random.default_rng(seed)

    def sheet(n):
        uv = (rng.random((n, 2)) - 0.5) * side
        z = 0.08 * np.sin(3.0 * uv[:, 0]) * np.cos(2.0 * uv[:, 1])
        return np.column_stack([uv, z])

    src = sheet(num_points)
    tgt = sheet(num_points)
    tgt[:, 2] += 0.1 * tgt[:, 0] ** 2  # a bend
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tgt = tgt @ rot.T + np.array([0.05, -0.03, 0.02])
    return torch.from_numpy(src).float(), torch.from_numpy(tgt).float()


def bench_pair(testdata: Optional[Path]) -> tuple[torch.Tensor, torch.Tensor, str]:
    """The benchmark pair (module docstring) and a label saying which one it is."""
    path = Path(testdata) / _MOOSE if testdata is not None else None
    if path is not None and path.is_file():
        with np.load(path) as data:
            src = torch.from_numpy(np.asarray(data["s_pcd_raw"], dtype=np.float32).reshape(-1, 3))
            tgt = torch.from_numpy(np.asarray(data["t_pcd_raw"], dtype=np.float32).reshape(-1, 3))
        return src, tgt, f"moose 4DMatch pair ({src.shape[0]} / {tgt.shape[0]} points, {_MOOSE.as_posix()})"
    src, tgt = procedural_pair()
    return src, tgt, f"procedural wavy sheet ({src.shape[0]} / {tgt.shape[0]} points; real test data not found)"


def time_model(model: DiffPCR, src: torch.Tensor, tgt: torch.Tensor, repeats: int, steps: int = _STEPS_TIMED,
               seed: int = 0) -> dict:
    """Median seconds of preprocessing, backbone + Lepard head, and one reverse step (module docstring).

    Args:
        model: the network (any device); src: (N, 3), tgt: (M, 3) clouds; repeats ≥ 1; steps: S of the timed
        sampling; seed: of E^T.

    Returns:
        {"preprocess_s", "backbone_forward_s", "reverse_step_s", "ratio", "num_superpoints_src",
        "num_superpoints_tgt", "steps_timed", "*_all"} (lists of every repeat in "*_all").
    """
    if int(repeats) < 1 or int(steps) < 1:
        raise ValueError(f"time_model needs repeats >= 1 and steps >= 1, got {repeats} and {steps}")
    device = model.device
    model.eval()
    pre, fwd, rev = [], [], []
    coarse = None
    with torch.no_grad():
        for rep in range(int(repeats) + 1):  # the first round warms up kernels and allocators, not counted
            t0 = time.perf_counter()
            batch = model.build_batch([src], [tgt])
            synchronize(device)
            t1 = time.perf_counter()
            coarse = model.encode(batch)
            model.lepard(coarse)
            synchronize(device)
            t2 = time.perf_counter()
            gen = torch.Generator(device=device).manual_seed(int(seed))
            model.sample(coarse, steps=int(steps), generator=gen, init="gaussian")
            synchronize(device)
            t3 = time.perf_counter()
            if rep > 0:
                pre.append(t1 - t0)
                fwd.append(t2 - t1)
                rev.append((t3 - t2) / int(steps))
    backbone = statistics.median(fwd)
    step = statistics.median(rev)
    return {
        "preprocess_s": statistics.median(pre),
        "backbone_forward_s": backbone,
        "reverse_step_s": step,
        "ratio": step / backbone if backbone > 0 else None,
        "num_superpoints_src": int(coarse.src_mask[0].sum()),
        "num_superpoints_tgt": int(coarse.tgt_mask[0].sum()),
        "steps_timed": int(steps),
        "preprocess_all_s": pre,
        "backbone_forward_all_s": fwd,
        "reverse_step_all_s": rev,
    }


def bench_matcher(config: dict, repeats: int, testdata: Path, quiet: bool) -> dict:
    """Entry point ``nonrigid.benchmarks: matcher`` (``nonrigid bench --only matcher``).

    Args:
        config: the resolved pipeline config (``device``; ``matcher.weights`` when the matcher is diffpcr/oneshot).
        repeats: timed rounds (median reported); testdata: ../shared/testdata (may be absent); quiet: no printing.

    Returns:
        {"backbone_forward_s", "reverse_step_s", "ratio", "num_superpoints_src", "num_superpoints_tgt", "preset",
        "device", "pair", "weights", "note", "preprocess_s", "steps_timed", "target_ratio", "meets_target", ...}.
    """
    device = torch.device(config.get("device", "cpu"))
    matcher = config.get("matcher", {}) or {}
    weights = matcher.get("weights") if matcher.get("name") in ("diffpcr", "oneshot") else None
    if weights:
        model = load_model(weights, device)
        note = f"weights {weights}"
    else:
        torch.manual_seed(0)
        cfg: DiffPCRConfig = presets()["paper"]
        model = DiffPCR(cfg).to(device)
        note = "randomly initialised paper-preset model (timing does not depend on the trained values)"
    src, tgt, label = bench_pair(testdata)
    if model.cfg.backbone.neighbour_limits is None:
        model.cfg = dataclasses.replace(model.cfg, backbone=dataclasses.replace(
            model.cfg.backbone, neighbour_limits=calibrate_neighbour_limits([(src, tgt)], model.cfg.backbone)))
        note += f"; neighbour limits calibrated on this pair: {model.cfg.backbone.neighbour_limits}"
    result = time_model(model, src, tgt, max(1, int(repeats)))
    out = {
        "backbone_forward_s": result["backbone_forward_s"],
        "reverse_step_s": result["reverse_step_s"],
        "ratio": result["ratio"],
        "num_superpoints_src": result["num_superpoints_src"],
        "num_superpoints_tgt": result["num_superpoints_tgt"],
        "preset": model.cfg.preset,
        "device": str(device),
        "pair": label,
        "weights": str(weights) if weights else None,
        "note": note,
        "target_ratio": _TARGET_RATIO,
        "meets_target": result["ratio"] is not None and result["ratio"] <= _TARGET_RATIO,
        "torch_threads": torch.get_num_threads(),
        **{k: v for k, v in result.items() if k not in ("backbone_forward_s", "reverse_step_s", "ratio",
                                                          "num_superpoints_src", "num_superpoints_tgt")},
    }
    if not quiet:
        print(f"matcher: backbone + Lepard head {out['backbone_forward_s']:.3f} s, one reverse step "
              f"{out['reverse_step_s']:.3f} s, ratio {out['ratio']:.3f} ({out['num_superpoints_src']} / "
              f"{out['num_superpoints_tgt']} superpoints, {out['preset']}, {out['device']}; {label})")
    return out
