"""Training throughput of the Diff-PCR matcher: where one step's time goes, and steps per hour.

    python -m benchmarks.train profile --data DATA/s4dm_train_small --steps 6 [--loader] --out docs/train_profile.json
    python -m benchmarks.train machine --data DATA/s4dm_train_small [--rounds 2] --out docs/train_machine.json
    nonrigid bench --only train [--data-4dmatch DIR] [--repeats N]

Both run training steps of the ``small`` preset (batch 2, augmentation on, one torch thread) through the code
``nonrigid train`` runs (``FourDMatchPairs.__getitem__``, ``data.collate``, ``train.train_step``) on three
paths (:data:`PATHS`), interleaved step by step in one process on the same samples, so that the machine's load
hits them alike: the code before the throughput work ("before"), the default path ("after") and the default
path with ``train.cache_preprocessing`` in its steady state ("after+cache"). The first step of each path is a
warm-up, not counted.

``profile`` times the sections of every step with perf_counter around the existing functions: loading and
augmenting the pairs, grid subsampling and radius neighbours inside ``collate`` (the rest of ``collate`` apart:
with the cache, assembling the batch), the backbone, the ground truth E⁰, the Lepard head (transformer +
matching), the denoiser, the losses, the optimiser, and backward (with gradient clipping: what ``train_step``
spends outside the forward and the optimiser). The JSON also holds every step's row, torch.profiler's heaviest
operators of one step per path and, with ``--loader``, ``nonrigid train`` itself with 0 and 1 loader workers.

``machine`` uses every core (:func:`measure_machine`): the code before in one process with a torch thread per
core, against ``nonrigid train`` itself with the cache, in one process with as many threads and under torchrun
with one rank per core, on the same pairs at every step of one epoch.

``bench --only train`` (on request) reports ``train.steps_per_hour`` of the default path and its ratio to the
"before" path (and the same for the cached path). The data: the ``train`` split of ``--data-4dmatch`` (its ``val``
split when it has no ``train``), else ``DATA/s4dm_train_small``; only the cloud sizes matter for the timing.
"""

from __future__ import annotations

import dataclasses

import argparse
import contextlib
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Optional

import torch

__all__ = ["PATHS", "SECTIONS", "epoch_plan", "measure_paths", "measure_loader", "measure_machine", "bench_train",
           "main"]

SECTIONS = ("load", "grid_subsample", "neighbours", "collate_other", "backbone", "gt", "lepard", "denoiser",
            "losses", "forward_other", "backward", "optimizer")
"""Sections of one step, in the order of the breakdown table (seconds each)."""


class _Clock:
    """Accumulates perf_counter seconds per section name."""

    def __init__(self) -> None:
        self.seconds: dict = {}

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(name, time.perf_counter() - t0)

        return timed

    def take(self) -> dict:
        out, self.seconds = self.seconds, {}
        return out


@contextlib.contextmanager
def _instrumented(model, optimizer, clock: _Clock):
    """perf_counter sections around the functions one training step calls (module docstring); undone on exit."""
    import diffpcr.model as model_module
    import diffpcr.preprocess as preprocess

    patched = [(preprocess, "batch_grid_subsample"), (preprocess, "radius_neighbours"),
               (model_module, "lepard_loss"), (model_module, "focal_loss"), (model_module, "total_loss")]
    names = {"batch_grid_subsample": "grid_subsample", "radius_neighbours": "neighbours", "lepard_loss": "losses",
             "focal_loss": "losses", "total_loss": "losses"}
    saved = [(mod, attr, getattr(mod, attr)) for mod, attr in patched]
    handles = []
    starts: dict = {}

    def pre(name):
        def hook(*_):
            starts[name] = time.perf_counter()
        return hook

    def post(name):
        def hook(*_):
            clock.add(name, time.perf_counter() - starts.pop(name))
        return hook

    try:
        for mod, attr, fn in saved:
            setattr(mod, attr, clock.wrap(names[attr], fn))
        model.gt_targets = clock.wrap("gt", model.gt_targets)  # an instance attribute: training_step calls it
        for name, module in (("forward", model), ("backbone", model.backbone), ("lepard", model.lepard),
                             ("denoiser", model.denoiser)):
            handles.append(module.register_forward_pre_hook(pre(name)))
            handles.append(module.register_forward_hook(post(name)))
        handles.append(optimizer.register_step_pre_hook(pre("optimizer")))
        handles.append(optimizer.register_step_post_hook(post("optimizer")))
        yield
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)
        del model.gt_targets
        for handle in handles:
            handle.remove()


PATHS = ("before", "after", "after+cache")
"""The training paths a measurement compares: the code before the throughput work ("before": float64 kernel
influences, the amax max-pool, the lexsort neighbour order, every upsample level searched, no row groups, the input
convolution by gather and bmm, Adam and the gradient clipping by their loops over the parameters, and glibc's
default allocator: the harness never calls
``diffpcr.train.keep_freed_memory``, which ``nonrigid train`` does), the default path
now ("after"), and that path with ``train.cache_preprocessing`` ("after+cache", its cache filled beforehand: the
steady state from the second epoch on)."""


def _legacy_influence(query_points, support_points, neighbours, kernel_points, extent, *, shadow_distance=1e6,
                      max_gather_elements=2**25, groups=None):
    """``kpconv.kernel_influence`` as it was: one float64 (c·K, 5) @ (5, P) product per chunk (no row groups)."""
    from diffpcr.kpconv import _chunk_rows

    if groups is not None:
        raise ValueError("the code before had no row groups")
    num_q, width = neighbours.shape
    num_kp = kernel_points.shape[0]
    with torch.no_grad():
        f64 = torch.float64
        kp = kernel_points.detach().to(dtype=f64, device=support_points.device)
        rhs = torch.cat([-2.0 * kp.T, kp.new_ones(1, num_kp), (kp * kp).sum(dim=1)[None]])
        shadow_pt = support_points.new_full((1, support_points.shape[1]), float(shadow_distance))
        s_pad = torch.cat([support_points.detach(), shadow_pt]).to(f64)
        q_all = query_points.detach().to(f64)
        chunk = _chunk_rows(width, 2 * num_kp + 8, 0, max_gather_elements)
        out = []
        for start in range(0, num_q, chunk):
            nbr = neighbours[start:start + chunk]
            rel = (s_pad.index_select(0, nbr.reshape(-1)).view(-1, width, 3)
                   - q_all[start:start + chunk, None, :]).reshape(-1, 3)
            lhs = torch.cat([rel, (rel * rel).sum(dim=1, keepdim=True), rel.new_ones(rel.shape[0], 1)], dim=1)
            dist = (lhs @ rhs).clamp_min_(0.0).sqrt_()
            infl = dist.mul_(-1.0 / extent).add_(1.0).clamp_min_(0.0)
            out.append(infl.to(support_points.dtype).view(nbr.shape[0], width, num_kp))
        if not out:
            return support_points.new_zeros(0, width, num_kp)
        return out[0] if len(out) == 1 else torch.cat(out)


def _legacy_max_pool(features, neighbours):
    """``kpconv.max_pool`` as it was: the amax of the gathered (n, K, C) tensor."""
    x_pad = torch.cat([features, features.new_zeros(1, features.shape[1])])
    return x_pad[neighbours].amax(dim=1)


def _legacy_sort(sq, local):
    """``preprocess._sort_by_distance_then_index`` as it was: a lexsort and two gathers."""
    import numpy as np

    order = np.lexsort((local, sq), axis=1)
    return np.take_along_axis(local, order, axis=1), np.isfinite(np.take_along_axis(sq, order, axis=1))


@contextlib.contextmanager
def _path(name: str):
    """Run the code of training path ``name`` (:data:`PATHS`) inside the block."""
    import diffpcr.data as data_module
    import diffpcr.kpconv as kpconv
    import diffpcr.preprocess as preprocess
    import diffpcr.train as train_module

    swaps = []
    if name == "before":
        swaps = [(kpconv, "kernel_influence", _legacy_influence), (kpconv, "max_pool", _legacy_max_pool),
                 (kpconv, "row_groups", lambda *args, **kwargs: None), (kpconv, "UNIT_FEATURE_SHORTCUT", False),
                 (train_module, "_fused_ok", lambda params: False),
                 (preprocess, "_sort_by_distance_then_index", _legacy_sort),
                 (data_module, "used_upsample_levels", lambda cfg: None)]
    saved = [(mod, attr, getattr(mod, attr)) for mod, attr, _ in swaps]
    try:
        for mod, attr, fn in swaps:
            setattr(mod, attr, fn)
        yield
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)


def _small_setup(data: Path, seed: int = 0):
    """The small preset as a fresh ``nonrigid train`` run on ``data`` builds it: neighbour limits calibrated on the
    unaugmented split in name order."""
    from diffpcr.config import preset
    from diffpcr.data import FourDMatchPairs
    from diffpcr.preprocess import calibrate_neighbour_limits

    cfg = preset("small", train={"seed": int(seed)})
    calib = FourDMatchPairs(data, cfg, augment=False, seed=cfg.train.seed)
    limits = calibrate_neighbour_limits(calib.clouds(), cfg.backbone)
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, neighbour_limits=limits))


def _training_split(folder: Path) -> tuple[Path, str]:
    """The split folder a throughput measurement reads: DIR/train, else DIR/val, else DIR itself."""
    for split in ("train", "val"):
        if (folder / split).is_dir():
            return folder / split, split
    return folder, "flat"


class _Runner:
    """One training path's model, optimiser and dataset (every path starts from the same weights)."""

    def __init__(self, name: str, cfg, root: Path) -> None:
        from diffpcr.data import FourDMatchPairs
        from diffpcr.train import build_training

        self.name, self.cfg = name, cfg
        self.dataset = FourDMatchPairs(root, cfg, augment=True, seed=cfg.train.seed,
                                       cache_preprocessing=name.endswith("+cache"))
        with _path(name):  # the optimiser of the path's code
            self.model, self.optimizer, _ = build_training(cfg, torch.device("cpu"))
        self.model.train()
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.clip = float(cfg.train.grad_clip_norm or float("inf"))

    def step(self, items: list, k: int, clock: Optional[_Clock]) -> dict:
        """One step on ``items`` through ``FourDMatchPairs``, ``collate`` and ``train_step``; its sections."""
        from diffpcr.data import collate
        from diffpcr.train import _step_seed, train_step

        tc = self.cfg.train
        with _path(self.name), (_instrumented(self.model, self.optimizer, clock) if clock is not None
                                else contextlib.nullcontext()):
            t0 = time.perf_counter()
            samples = [self.dataset[item] for item in items]
            t1 = time.perf_counter()
            batch = collate(samples, self.cfg.backbone)
            t2 = time.perf_counter()
            gen = torch.Generator().manual_seed(_step_seed(tc.seed, 0, k))
            train_step(self.model, batch, self.optimizer, self.params, self.clip, gen, tc.skip_nonfinite_grad)
            t3 = time.perf_counter()
        row = {"total": t3 - t0, "level_points": [int(p.shape[0]) for p in batch.kp.points]}
        if clock is None:
            return row
        sec = clock.take()
        forward = sec.pop("forward", 0.0)
        row.update({"load": t1 - t0, "grid_subsample": sec.get("grid_subsample", 0.0),
                    "neighbours": sec.get("neighbours", 0.0)})
        row["collate_other"] = (t2 - t1) - row["grid_subsample"] - row["neighbours"]
        for name in ("backbone", "gt", "lepard", "denoiser", "losses"):
            row[name] = sec.get(name, 0.0)
        row["forward_other"] = forward - sum(row[n] for n in ("backbone", "gt", "lepard", "denoiser", "losses"))
        row["optimizer"] = sec.get("optimizer", 0.0)
        row["backward"] = (t3 - t2) - forward - row["optimizer"]
        return row


def epoch_plan(count: int, batch_size: int, seed: int, epoch: int) -> list:
    """The steps of epoch ``epoch`` of one-process ``nonrigid train`` on ``count`` pairs, each a list of (epoch,
    index) items: the order of DistributedSampler(shuffle, ``seed``) in batches of ``batch_size``. A run of R ranks
    with ``batch_size / R`` pairs each takes the same pairs at every full step (rank r the step's items r, r + R,
    ...; the permutation does not depend on the number of ranks, only the padding of a last partial batch
    does)."""
    from torch.utils.data.distributed import DistributedSampler

    sampler = DistributedSampler(range(int(count)), num_replicas=1, rank=0, shuffle=True, seed=int(seed))
    sampler.set_epoch(int(epoch))
    order = [int(i) for i in sampler]
    return [[(int(epoch), i) for i in order[k:k + batch_size]] for k in range(0, len(order), batch_size)]


def measure_paths(data: Path, steps: int = 6, seed: int = 0, paths=PATHS, sections: bool = True,
                  torch_profile: bool = False, plan: Optional[list] = None, threads: int = 1) -> dict:
    """``steps`` training steps of the small preset on every path of ``paths``, interleaved: step k of each path
    on the same two samples (epoch 1's augmentation of pairs 2k, 2k + 1, or the k-th step of ``plan``, lists of
    (epoch, index) items), ``threads`` torch threads, after one warm-up step per path that is not counted.
    ``sections``: time the parts of each step (module docstring)."""
    torch.set_num_threads(int(threads))
    cfg = _small_setup(data, seed)
    runners = [_Runner(name, cfg, data) for name in paths]
    batch_size = cfg.train.batch_size
    if plan is None:
        count = min(int(steps) + 1, len(runners[0].dataset) // batch_size)
        plan = [[(1, k * batch_size + i) for i in range(batch_size)] for k in range(count)]
    else:
        plan = [list(items) for items in plan[:int(steps) + 1]]
    for runner in runners:  # the cached path's steady state: its cache filled as by an earlier epoch
        if runner.dataset.cache_preprocessing:
            for items in plan:
                for item in items:
                    runner.dataset._topology(item[1], runner.dataset.load_pair(item[1], item[0]))
    clock = _Clock() if sections else None
    rows = {runner.name: [] for runner in runners}
    for k, items in enumerate(plan):
        for runner in runners:
            rows[runner.name].append(runner.step(items, k, clock))
    keys = (*SECTIONS, "total") if sections else ("total",)
    out = {"paths": list(paths), "sections": list(keys[:-1]), "steps": max(0, len(plan) - 1), "warmup_steps": 1,
           "batch_size": batch_size,
           "neighbour_limits": list(cfg.backbone.neighbour_limits), "torch_threads": torch.get_num_threads(),
           "per_path": {}}
    for name, path_rows in rows.items():
        timed = path_rows[1:] or path_rows
        mean = {key: statistics.fmean(r[key] for r in timed) for key in keys}
        entry = {"mean_s": mean, "steps_per_hour": 3600.0 / mean["total"], "rows": path_rows}
        if sections:
            entry["share"] = {key: mean[key] / mean["total"] for key in SECTIONS}
        out["per_path"][name] = entry
    base = out["per_path"].get("before")
    if base is not None:
        out["speedup_vs_before"] = {name: base["mean_s"]["total"] / entry["mean_s"]["total"]
                                    for name, entry in out["per_path"].items()}
    if torch_profile:
        out["top_ops"] = {runner.name: _top_ops(runner, plan[0]) for runner in runners}
    return out


def _top_ops(runner: _Runner, items: list, rows: int = 12) -> list:
    """torch.profiler's heaviest operators (self CPU time) of one step of ``runner`` on ``items``."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        runner.step(items, 0, None)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:rows]
    return [{"op": e.key, "self_cpu_s": e.self_cpu_time_total / 1e6, "calls": e.count} for e in events]


def _machine() -> dict:
    import os

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average": list(load) if load else None, "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}


def measure_loader(data: Path, steps: int = 6, rounds: int = 2, seed: int = 0) -> dict:
    """Steps per hour of ``nonrigid train`` itself (small preset, one torch thread in the training process,
    the preprocessing cache on) with 0 and 1 loader workers, from the ``seconds`` column of ``train_log.jsonl``
    (the first step of each run left out), the two alternated ``rounds`` times."""
    import tempfile

    from diffpcr.config import preset
    from diffpcr.train import TrainOptions, train

    base = _small_setup(data, seed)
    seconds = {0: [], 1: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(int(rounds)):
            for workers in (0, 1):
                cfg = preset("small", backbone={"neighbour_limits": list(base.backbone.neighbour_limits)},
                             train={"cache_preprocessing": True})
                out = Path(tmp) / f"w{workers}_{r}"
                train(cfg, TrainOptions(data=data, out=out, max_steps=int(steps) + 1, progress=False, threads=1,
                                        workers=workers, val_steps=0))
                rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
                seconds[workers] += [row["seconds"] for row in rows[1:]]
    out = {f"workers_{w}": {"mean_step_s": statistics.fmean(v), "steps_per_hour": 3600.0 / statistics.fmean(v),
                            "steps": len(v)} for w, v in seconds.items()}
    out["note"] = ("the first epoch of a run: the cache fills as it goes, so these steps include the topology "
                   "computation that later epochs skip")
    return out


def _train_run_seconds(data: Path, ranks: int, batch_size: int, seed: int, steps: int, threads: int = 1) -> list:
    """Seconds of the timed steps of ``nonrigid train`` itself on ``data`` (small preset, the preprocessing cache on,
    ``threads`` torch threads per process, no loader worker, no validation), under torchrun with ``ranks`` processes
    of ``batch_size`` pairs each when ``ranks`` > 1: two epochs, and the ``seconds`` of epoch 1's steps 1 to ``steps``
    from ``train_log.jsonl`` (epoch 0 fills the cache; epoch 1's first row also holds the end of epoch 0)."""
    import os
    import subprocess
    import tempfile

    repo = Path(__file__).resolve().parents[1]
    launch = ([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={int(ranks)}"]
              if ranks > 1 else [sys.executable])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [*launch, "-m", "diffpcr.train", "--preset", "small", "--data", str(data), "--out", str(out),
               "--epochs", "2", "--set", f"train.batch_size={int(batch_size)}", "--set",
               "train.cache_preprocessing=true", "--set", f"train.seed={int(seed)}", "--threads", str(int(threads)),
               "--workers", "0", "--val-steps", "0", "--quiet"]
        env = dict(os.environ, OMP_NUM_THREADS=str(int(threads)), PYTHONPATH=str(repo))
        done = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr[-2000:]}")
        rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    second = [row["seconds"] for row in rows if row["epoch"] == 1]
    return second[1:int(steps) + 1]


def measure_machine(data: Path, processes: Optional[int] = None, rounds: int = 2, seed: int = 0) -> dict:
    """Steps per hour of the small preset with the whole machine, on the same pairs at every step (one epoch of
    ``data`` in training order, :func:`epoch_plan`; epoch 1's augmentation; the first step a warm-up):

    - "before": the code before the throughput work in one process with ``processes`` torch threads (intra-op
      threads were its only way to use more cores), through :func:`measure_paths`, so without a loader;
    - "after+cache": ``nonrigid train`` with the preprocessing cache, one process, ``processes`` torch threads;
    - "after+cache, torchrun": the same under torchrun with ``processes`` ranks of one torch thread and
      ``batch_size / processes`` pairs each (the same pairs per step; t and ε drawn per rank, and the instance norm
      over each rank's stack of clouds, as at inference, where the stack is one pair).

    ``processes`` defaults to min(CPUs, batch size) and must divide the batch size. The paths run one after the
    other, ``rounds`` times in turn, so a change of the machine's load shows as a spread between rounds
    (``rounds_s``); ``ratio`` is the faster "after+cache" path's (``fastest``) speed over "before", from the means
    over rounds (``ratio_one_process``, ``ratio_torchrun``: each path's).
    """
    import os

    from diffpcr.data import FourDMatchPairs

    cfg = _small_setup(data, seed)
    batch_size = int(cfg.train.batch_size)
    procs = int(processes or max(1, min(os.cpu_count() or 1, batch_size)))
    if procs < 1 or batch_size % procs:
        raise ValueError(f"processes must divide the batch size {batch_size}, got {procs}")
    count = len(FourDMatchPairs(data, cfg, augment=False, seed=cfg.train.seed))
    if count < 2 * batch_size:
        raise ValueError(f"{data}: needs at least {2 * batch_size} pairs, has {count}")
    # whole batches only: the sampler's permutation does not depend on the number of ranks, its padding of a
    # last partial batch does
    plan = epoch_plan(count, batch_size, cfg.train.seed, 1)[:count // batch_size]
    steps = len(plan) - 1
    names = ("before", "after+cache", "after+cache, torchrun")
    seconds = {name: [] for name in names}
    for _ in range(int(rounds)):
        before = measure_paths(data, steps=steps, seed=seed, paths=("before",), sections=False, plan=plan,
                               threads=procs)
        seconds["before"].append(before["per_path"]["before"]["mean_s"]["total"])
        seconds["after+cache"].append(statistics.fmean(_train_run_seconds(data, 1, batch_size, cfg.train.seed,
                                                                          steps, threads=procs)))
        seconds["after+cache, torchrun"].append(statistics.fmean(_train_run_seconds(
            data, procs, batch_size // procs, cfg.train.seed, steps)))
    torch.set_num_threads(1)
    mean = {name: statistics.fmean(v) for name, v in seconds.items()}
    fastest = min(("after+cache", "after+cache, torchrun"), key=mean.get)
    per_path = {name: {"mean_s": mean[name], "steps_per_hour": 3600.0 / mean[name], "rounds_s": seconds[name]}
                for name in names}
    per_path["before"]["torch_threads"] = procs
    per_path["after+cache"].update(processes=1, torch_threads=procs)
    per_path["after+cache, torchrun"].update(processes=procs, torch_threads=1,
                                             batch_size_per_process=batch_size // procs)
    return {"processes": procs, "pairs": count, "steps": steps, "warmup_steps": 1, "rounds": int(rounds),
            "batch_size": batch_size, "per_path": per_path, "fastest": fastest,
            "ratio": mean["before"] / mean[fastest],
            "ratio_one_process": mean["before"] / mean["after+cache"],
            "ratio_torchrun": mean["before"] / mean["after+cache, torchrun"],
            "ratio_rounds": [b / min(o, t) for b, o, t in zip(seconds["before"], seconds["after+cache"],
                                                                 seconds["after+cache, torchrun"])]}


def bench_train(config: dict, repeats: int, testdata: Path, quiet: bool, options: Optional[dict] = None) -> dict:
    """Entry point ``nonrigid.benchmarks: train`` (``nonrigid bench --only train``; module docstring).

    Returns {"steps_per_hour" (the default path), "steps_per_hour_cached", "steps_per_hour_before", "ratio"
    (default / before), "ratio_cached", "steps", "data", "machine", "per_path"} at one torch thread, and the same
    with the whole machine (:func:`measure_machine`, one round): "steps_per_hour_machine" (the faster of one
    process with every core's thread and torchrun, the cache on; "machine_path" says which),
    "steps_per_hour_machine_before" (the code before, intra-op threads), "ratio_machine", "machine_paths".
    """
    options = dict(options or {})
    folder = Path(options.get("data_4dmatch") or "DATA/s4dm_train_small")
    split, name = _training_split(folder)
    if not split.exists():
        return {"skipped": f"no training data at {folder} (pass --data-4dmatch DIR)"}
    steps = max(4, int(repeats) * 2)
    result = measure_paths(split, steps=steps, sections=False)
    per = result["per_path"]
    out = {"steps_per_hour": per["after"]["steps_per_hour"],
           "steps_per_hour_cached": per["after+cache"]["steps_per_hour"],
           "steps_per_hour_before": per["before"]["steps_per_hour"],
           "ratio": result["speedup_vs_before"]["after"],
           "ratio_cached": result["speedup_vs_before"]["after+cache"],
           "steps": result["steps"], "data": str(split), "split": name, "preset": "small",
           "machine": _machine(), "per_path": {k: v["mean_s"] for k, v in per.items()},
           "note": ("paths interleaved step by step in one process on the same samples; 'before' is the code "
                    "before the throughput work, 'cached' the steady state of train.cache_preprocessing")}
    if not quiet:
        print(f"train: {out['steps_per_hour']:.0f} steps/h (before {out['steps_per_hour_before']:.0f}, ratio "
              f"{out['ratio']:.2f}; with the preprocessing cache {out['steps_per_hour_cached']:.0f}, ratio "
              f"{out['ratio_cached']:.2f}); small preset, {out['steps']} steps per path, {split}", flush=True)
    whole = measure_machine(split, rounds=1)
    per = whole["per_path"]
    best = whole["fastest"]
    out.update(steps_per_hour_machine=per[best]["steps_per_hour"], machine_path=best,
               steps_per_hour_machine_before=per["before"]["steps_per_hour"], ratio_machine=whole["ratio"],
               machine_paths=whole)
    if not quiet:
        print(f"train, the whole machine ({whole['processes']} cores): {out['steps_per_hour_machine']:.0f} "
              f"steps/h ({best}; before, {whole['processes']} threads: "
              f"{out['steps_per_hour_machine_before']:.0f}; ratio {whole['ratio']:.2f}); {whole['steps']} steps "
              "per path", flush=True)
    return out


bench_train.on_request = True


def _measured(measure, split: Path, name: str, argv: Optional[list]) -> dict:
    """``measure()``'s result with the command, date, data, machine (its load average before and after) and wall
    time in front: what both subcommands write."""
    t0 = time.perf_counter()
    load_before = _machine()["load_average"]
    result = measure()
    argv_text = " ".join(argv if argv is not None else sys.argv[1:])
    return {"command": f"python -m benchmarks.train {argv_text}",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "data": str(split), "split": name,
            "machine": {**_machine(), "load_average_at_start": load_before}, "wall_s": time.perf_counter() - t0,
            **result}


def _write(out: Optional[str], result: dict) -> None:
    if out:
        from nonrigid.fsutil import write_json

        write_json(Path(out), result)
        print(f"wrote {out}")


def _main_machine(args, split: Path, name: str, argv: Optional[list]) -> int:
    result = _measured(lambda: measure_machine(split, processes=args.processes, rounds=args.rounds, seed=args.seed),
                       split, name, argv)
    for path, entry in result["per_path"].items():
        rounds = ", ".join(f"{v:.3f}" for v in entry["rounds_s"])
        print(f"{path:>24}: {entry['mean_s']:.3f} s/step ({rounds}), {entry['steps_per_hour']:.0f} steps/h")
    print(f"ratio over before: {result['ratio']:.2f} (rounds " + ", ".join(f"{r:.2f}" for r in result["ratio_rounds"])
          + f"); one process {result['ratio_one_process']:.2f}, torchrun {result['ratio_torchrun']:.2f}")
    _write(args.out, result)
    return 0


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.train", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("profile", help="the per-section breakdown of training steps on every path (JSON)")
    p.add_argument("--data", default="DATA/s4dm_train_small", help="a 4DMatch-format folder (its train split)")
    p.add_argument("--steps", type=int, default=6, help="timed steps per path (one more is a warm-up)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--loader", action="store_true", help="also time `nonrigid train` with 0 and 1 loader workers")
    p.add_argument("--out", default=None, help="JSON to write (default: print only)")
    m = sub.add_parser("machine", help="steps per hour with the whole machine: torchrun against the code before")
    m.add_argument("--data", default="DATA/s4dm_train_small", help="a 4DMatch-format folder (its train split)")
    m.add_argument("--processes", type=int, default=None, help="ranks / threads (default: min(CPUs, batch size))")
    m.add_argument("--rounds", type=int, default=2, help="times the three paths run in turn")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--out", default=None, help="JSON to write (default: print only)")
    args = parser.parse_args(argv)
    split, name = _training_split(Path(args.data))
    if args.what == "machine":
        return _main_machine(args, split, name, argv)

    def profile() -> dict:
        result = measure_paths(split, steps=args.steps, seed=args.seed, torch_profile=True)
        if args.loader:
            result["loader"] = measure_loader(split, steps=args.steps, seed=args.seed)
        return result

    result = _measured(profile, split, name, argv)
    print(f"{'section':>16}" + "".join(f"{n:>14}" for n in result["paths"]))
    for section in (*SECTIONS, "total"):
        print(f"{section:>16}" + "".join(f"{result['per_path'][n]['mean_s'][section]:13.3f}s"
                                         for n in result["paths"]))
    print(f"{'steps/hour':>16}" + "".join(f"{result['per_path'][n]['steps_per_hour']:14.0f}"
                                          for n in result["paths"]))
    if "loader" in result:
        print("loader: " + ", ".join(f"{k} {v['steps_per_hour']:.0f} steps/h" for k, v in result["loader"].items()
                                     if isinstance(v, dict)))
    _write(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
