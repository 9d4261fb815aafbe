"""``nonrigid train``: trains the Diff-PCR matcher on 4DMatch-format folders; one process or ``torchrun``.

    nonrigid train --config configs/diffpcr/small.yaml --data DIR [--val-data DIR] [--epochs N] [--max-steps N]
                   [--resume CKPT | --init-weights W [--resume-schedule-from-provenance]] --out RUN_DIR
                   [--set train.lr=0.001 ...]

- Data: the training split is DIR/train (DIR itself when it has no split folders), validation DIR/val (or the
  ``--val-data`` folder), as written by ``nonrigid synth`` (``diffpcr.data``).
- Neighbour limits K_l: calibrated once from the training split at the start of a fresh run
  (``preprocess.calibrate_neighbour_limits``, unaugmented pairs in name order) unless the config already has them;
  stored in the config and so in every checkpoint; never recomputed at test time (docs/DIFFPCR.md §R12 #15).
- Optimisation (§R10): SGD(lr 0.015, momentum 0.93, weight decay 1e-6) or Adam (``train.optimizer``,
  the small preset's choice), ExponentialLR(γ) stepped once per epoch, ``train.batch_size`` pairs per process and
  step; optional global-norm clipping (``train.grad_clip_norm``); a step whose gradient norm is not finite is
  skipped (``train.skip_nonfinite_grad``) and counted in the log.
- Continuing elsewhere: ``--resume RUN/last.pt`` repeats the uninterrupted run exactly (optimizer, RNG and
  position in the epoch included). Without the run folder, ``--init-weights W`` starts from any checkpoint or
  exported weights (their network config and neighbour limits; the rest from ``--config``/``--set``, or from W
  when no ``--config`` is given), with a fresh optimizer; ``--resume-schedule-from-provenance`` also takes the
  step and epoch W records (``provenance`` of an export, or a checkpoint's own) and continues the learning-rate
  schedule, the epoch numbering (hence the augmentation draws) and the cumulative hours from there.
- Compute: every checkpoint's ``train_state`` and every ``val_log.jsonl`` row carry the run's cumulative
  ``cpu_hours`` (this process, its live loader workers through psutil when installed and reaped ones, summed
  over ranks) and ``wall_hours``, carried over by ``--resume`` and ``--resume-schedule-from-provenance``.
- Weight average (``train.ema_decay``): :class:`WeightAverage`, updated after every optimiser step; checkpoints
  hold the average as their weights and the raw weights as ``train_model`` (for ``--resume``).
- Randomness: the model is initialised from ``train.seed``; the epoch order is DistributedSampler(seed, epoch); each
  sample's augmentation is a function of (seed, epoch, index); t and ε of step k are drawn from a generator seeded
  by (seed, rank, k). A resumed run therefore repeats exactly what the uninterrupted run would have done.
- Outputs in RUN_DIR (rank 0 only): ``config.yaml`` (resolved, with the limits and ``eval``),
  ``train_log.jsonl`` (one row per step: step, epoch, losses, lr, grad_norm, skipped, seconds),
  ``val_log.jsonl`` (one row per validation: IR, NFMR in %), ``last.pt`` (every epoch, every ``--save-every``
  steps and at the end) and ``best.pt`` (highest validation IR + NFMR), written atomically. Checkpoints hold
  model, optimizer, scheduler, config, neighbour limits, epoch/step, RNG states and the eval settings, as tensors
  and plain values (``torch.load(weights_only=True)``).
- Validation scores matches as ``nonrigid eval`` does (``nonrigid.pipeline.correspondence_metrics``), with the
  ``eval`` section of ``--config``/``--set`` (the pipeline's: ``--set eval.match_thresh=0.02``; its defaults
  otherwise), kept by a resumed run.
- Distributed: when WORLD_SIZE > 1 (``torchrun --nproc_per_node=K``), ``torch.distributed`` is initialised from
  the environment (gloo on the CPU, nccl on CUDA, one GPU per LOCAL_RANK), the data is split by
  DistributedSampler, the model is wrapped in DistributedDataParallel (``find_unused_parameters`` only where the
  config leaves parameters without gradient), and validation pairs are split across ranks and summed.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nonrigid.errors import InputError
from nonrigid.pipeline import EvalConfig, correspondence_metrics
from nonrigid.fsutil import append_jsonl as _append_jsonl  # flushed and fsynced

from .config import DiffPCRConfig, from_dict, to_dict
from .data import Collate, FourDMatchPairs, split_root
from .model import DiffPCR, load_checkpoint, match_pair, needs_find_unused_parameters, save_checkpoint
from .preprocess import calibrate_neighbour_limits

__all__ = ["TrainOptions", "TrainState", "DistInfo", "init_distributed", "build_optimizer", "build_scheduler",
           "build_training", "resume_training", "start_from_weights", "train_step", "validate",
           "train", "register_cli", "main"]


@dataclass
class TrainOptions:
    """Options of one training run that are not part of the model config.

    Fields:
        data: training data folder (its ``train`` split, or itself); val_data: validation folder (None: DIR/val
            when it exists, else no validation).
        out: run folder; epochs: overrides ``train.epochs``; max_steps: stop after this many steps in total.
        resume: a ``last.pt``/``best.pt`` to continue from (the config then comes from the checkpoint).
        init_weights: start a new run from these weights (a checkpoint or an export) instead of ``train.seed``'s
            initialisation; resume_schedule: also continue step, epoch, learning-rate schedule and hours from
            the step/epoch they record (module docstring).
        device: "cpu" or "cuda"; val_steps: reverse steps of the validation sampler (few, to keep it cheap);
        val_limit: at most this many validation pairs (None = all); workers: DataLoader processes;
        save_every: also write ``last.pt`` every this many steps (0 = per epoch and at the end);
        keep_epochs: also keep every finished epoch's weights as ``epochs/epoch_NNN.pt`` (weights and position only,
            no optimiser: candidates for the export's gate and for ``python -m diffpcr.average``).
        progress: a tqdm bar on rank 0.
        threads: torch threads of the training process (None: torch's default); loader workers use one each.
        keep_freed_memory: have the C library keep freed memory for the next step (:func:`keep_freed_memory`).
        eval: how validation scores the matches: the ``eval`` section of ``nonrigid run``/``eval``
            (``nonrigid.pipeline.EvalConfig``; ``--set eval.match_thresh=...``). None: the settings the resumed
            checkpoint recorded, else the pipeline's defaults.
    """

    data: Path
    out: Path
    val_data: Optional[Path] = None
    epochs: Optional[int] = None
    max_steps: Optional[int] = None
    resume: Optional[Path] = None
    device: str = "cpu"
    val_steps: int = 5
    val_limit: Optional[int] = None
    workers: int = 0
    save_every: int = 0
    keep_epochs: bool = False
    progress: bool = True
    eval: Optional[EvalConfig] = None
    threads: Optional[int] = None
    keep_freed_memory: bool = True
    init_weights: Optional[Path] = None
    resume_schedule: bool = False


@dataclass
class DistInfo:
    """rank, world (number of processes), device of this process, distributed (True under torchrun)."""

    rank: int
    world: int
    device: torch.device
    distributed: bool

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """One process, or ``torch.distributed`` from the torchrun environment when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    want_cuda = str(device).startswith("cuda")
    if want_cuda and not torch.cuda.is_available():
        raise InputError("--device", "CUDA was asked for but torch sees no CUDA device")
    if world <= 1:
        return DistInfo(0, 1, torch.device(device), False)
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if want_cuda:
        torch.cuda.set_device(local_rank)
        dev = torch.device("cuda", local_rank)
    else:
        dev = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if want_cuda else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), dev, True)


def build_optimizer(model: torch.nn.Module, cfg) -> torch.optim.Optimizer:
    """SGD(lr, momentum, weight_decay) or Adam(lr, betas, weight_decay) from a ``TrainConfig``.

    Adam uses torch's fused kernel (one pass over all parameters instead of a loop over 131 tensors; 4x faster
    on this CPU for the ``small`` preset, the same update to float rounding)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay,
                                fused=_fused_ok(params))
    raise ValueError(f"train.optimizer must be 'sgd' or 'adam', got {cfg.optimizer!r}")


def _fused_ok(params: list) -> bool:
    """Whether torch's fused Adam takes these parameters: floating point, all on one CPU or CUDA device."""
    devices = {p.device for p in params}
    return (len(devices) == 1 and next(iter(devices)).type in ("cpu", "cuda")
            and all(p.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64) for p in params))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg) -> torch.optim.lr_scheduler.ExponentialLR:
    """ExponentialLR(γ = ``lr_decay``), stepped once per epoch (§R10)."""
    return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=cfg.lr_decay)


def _step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1)[0])


def validate(model: DiffPCR, dataset: FourDMatchPairs, steps: int, seed: int, dist_info: DistInfo,
             limit: Optional[int] = None, eval_cfg: Optional[EvalConfig] = None) -> dict:
    """Mean IR and NFMR (%) over the validation pairs, each matched with ``steps`` reverse steps (``seed``).

    Each pair is scored by ``nonrigid.pipeline.correspondence_metrics`` with ``eval_cfg`` (a
    ``nonrigid.pipeline.EvalConfig``, as ``nonrigid eval`` scores a matcher; None: its defaults). Pairs are split
    across ranks (index % world) and the sums reduced, so every rank returns the same numbers.
    """
    count = len(dataset) if limit is None else min(len(dataset), int(limit))
    sums = torch.zeros(4, dtype=torch.float64)  # IR, NFMR, correspondences, pairs
    for index in range(dist_info.rank, count, dist_info.world):
        pair = dataset.load_pair(index)
        corr = match_pair(model, pair, steps=steps, seed=seed)
        m = correspondence_metrics(pair, corr, eval_cfg)
        sums += torch.tensor([m["IR"], m["NFMR"], m["num_correspondences"], 1.0], dtype=torch.float64)
    if dist_info.distributed:
        import torch.distributed as dist

        reduced = sums.to(dist_info.device)
        dist.all_reduce(reduced)
        sums = reduced.cpu()
    pairs = max(1.0, float(sums[3]))
    return {"IR": float(sums[0]) / pairs, "NFMR": float(sums[1]) / pairs,
            "num_correspondences": float(sums[2]) / pairs, "pairs": int(sums[3]), "steps": int(steps)}


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    if isinstance(state, dict) and "torch" in state:
        torch.set_rng_state(state["torch"].cpu())
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def _trim_log(path: Path, step: int) -> None:
    """Keep the rows of a jsonl log up to ``step``: a run killed after logging a step but before saving
    it repeats that step on resume (or, killed before its first checkpoint, starts again from step 0),
    and no row may appear twice. A torn last line goes too."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            break
        if isinstance(row, dict) and int(row.get("step", 0)) <= step:
            kept.append(line + "\n")
    from nonrigid.fsutil import write_text

    write_text(path, "".join(kept))


def _broadcast(obj, dist_info: DistInfo):
    if not dist_info.distributed:
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def _val_root(opts: TrainOptions) -> Optional[Path]:
    if opts.val_data is not None:
        return split_root(opts.val_data, "val")
    data = Path(opts.data)
    return data / "val" if (data / "val").is_dir() else None


LOSS_KEYS = ("loss", "matching", "warping", "simple", "recall")
"""The losses of one step, in the order of ``train_log.jsonl``'s columns."""


@dataclass
class TrainState:
    """Where a run stands; saved in every checkpoint as ``train_state`` (plain values) and restored on resume.

    Fields:
        epoch: finished epochs; step: steps taken in all (skipped ones included); batch_in_epoch: batches of
            the current epoch done (a run resumed mid-epoch continues after them); skipped: steps skipped for a
            non-finite gradient; best_score: highest validation IR + NFMR so far (None before any validation);
            last_val: ``{step, score}`` of the latest validation, or None; world: processes of the run that
            wrote it (recorded, never restored); cpu_hours, wall_hours: cumulative compute of the run and of
            the runs it continues (module docstring).
    """

    epoch: int = 0
    step: int = 0
    batch_in_epoch: int = 0
    skipped: int = 0
    best_score: Optional[float] = None
    last_val: Optional[dict] = None
    world: int = 1
    cpu_hours: float = 0.0
    wall_hours: float = 0.0
    ema_updates: int = 0

    def to_dict(self) -> dict:
        """The fields as a plain dict, in declaration order (a checkpoint's ``train_state``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, saved: dict, world: int) -> "TrainState":
        """The state a checkpoint's ``train_state`` records (fields it lacks keep their defaults), in a run of
        ``world`` processes."""
        state = cls(world=world)
        for f in fields(cls):
            if f.name != "world" and f.name in saved:
                setattr(state, f.name, saved[f.name])
        return state


def _run_config(cfg: Optional[DiffPCRConfig], opts: TrainOptions):
    """(config, checkpoint it resumes from or None, weights it starts from or None): a resumed run takes the
    checkpoint's config; a run from ``--init-weights`` takes the weights' network sections and neighbour limits
    (``cfg`` None: their whole config); ``opts.epochs`` overrides ``train.epochs``. InputError for bad
    --epochs/--max-steps or weights whose network differs from ``cfg``."""
    from .model import architecture_differences

    ckpt = init = None
    if opts.resume is not None and opts.init_weights is not None:
        raise InputError("--init-weights", "give --resume (a run folder's checkpoint) or --init-weights, not both")
    if opts.resume_schedule and opts.init_weights is None:
        raise InputError("--resume-schedule-from-provenance", "needs --init-weights")
    if opts.resume is not None:
        ckpt = load_checkpoint(opts.resume, "cpu")
        cfg = ckpt.config
    if opts.init_weights is not None:
        init = load_checkpoint(opts.init_weights, "cpu")
        if cfg is None:
            cfg = init.config
        else:
            differences = architecture_differences(cfg, init.config)
            if differences:
                raise InputError("--init-weights", f"{opts.init_weights} is another network: {'; '.join(differences)}")
            cfg = _with_limits(cfg, init.config.backbone.neighbour_limits)
    if opts.epochs is not None:
        if int(opts.epochs) < 1:
            raise InputError("--epochs", f"must be >= 1, got {opts.epochs}")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=int(opts.epochs)))
    if opts.max_steps is not None and int(opts.max_steps) < 0:
        raise InputError("--max-steps", f"must be >= 0, got {opts.max_steps}")
    return cfg, ckpt, init


def _provenance_position(init) -> dict:
    """{step, epoch, cpu_hours, wall_hours} recorded by weights: an export's ``provenance`` or a checkpoint's own
    position. InputError when they record no step and epoch."""
    payload = init.payload
    prov = payload.get("provenance") or {}
    state = payload.get("train_state") or {}
    step = prov.get("step", payload.get("step"))
    epoch = prov.get("epoch", payload.get("epoch"))
    if step is None or epoch is None:
        raise InputError("--resume-schedule-from-provenance", f"{init.path} records no training step and epoch")
    hours = {key: float(prov.get(key, state.get(key)) or 0.0) for key in ("cpu_hours", "wall_hours")}
    return {"step": int(step), "epoch": int(epoch), **hours}


def start_from_weights(init, model: DiffPCR, scheduler, world: int, resume_schedule: bool) -> TrainState:
    """Load ``init``'s weights into ``model``; with ``resume_schedule`` return the state at the step and epoch
    it records, the scheduler stepped as many epochs (the learning rate the uninterrupted schedule would have),
    else a fresh state. The optimizer stays fresh (exported weights hold none)."""
    import warnings

    model.load_state_dict(init.model_state)
    state = TrainState(world=world)
    if not resume_schedule:
        return state
    position = _provenance_position(init)
    state.step, state.epoch = position["step"], position["epoch"]
    state.cpu_hours, state.wall_hours = position["cpu_hours"], position["wall_hours"]
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": intended here
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(state.epoch):
            scheduler.step()
    return state


def _process_cpu_seconds() -> float:
    """CPU seconds of this process, its reaped children and (with psutil) its live children: the loader
    workers."""
    import resource

    total = time.process_time() + sum(getattr(resource.getrusage(resource.RUSAGE_CHILDREN), f)
                                      for f in ("ru_utime", "ru_stime"))
    try:
        import psutil
    except ImportError:
        return total
    try:
        for child in psutil.Process().children(recursive=True):
            times = child.cpu_times()
            total += times.user + times.system
    except psutil.Error:
        pass
    return total


class _Hours:
    """The run's cumulative CPU and wall hours: those its state held when this process started plus this
    process's (CPU summed over the ranks)."""

    def __init__(self, state: TrainState) -> None:
        self.base_cpu, self.base_wall = float(state.cpu_hours), float(state.wall_hours)
        self.cpu0, self.wall0 = _process_cpu_seconds(), time.perf_counter()

    def update(self, state: TrainState, dist_info: DistInfo) -> None:
        cpu = torch.tensor([(_process_cpu_seconds() - self.cpu0) / 3600.0], dtype=torch.float64)
        if dist_info.distributed:
            import torch.distributed as dist

            reduced = cpu.to(dist_info.device)
            dist.all_reduce(reduced)
            cpu = reduced.cpu()
        state.cpu_hours = self.base_cpu + float(cpu[0])
        state.wall_hours = self.base_wall + (time.perf_counter() - self.wall0) / 3600.0


def _eval_settings(opts: TrainOptions, ckpt) -> EvalConfig:
    """Validation's eval settings: ``opts.eval``, else those the resumed checkpoint recorded, else the defaults."""
    from nonrigid.config import build_dataclass

    if opts.eval is not None:
        return opts.eval
    saved = None if ckpt is None else ckpt.payload.get("eval")
    return build_dataclass(EvalConfig, saved or {}, "eval")


def _with_limits(cfg: DiffPCRConfig, limits) -> DiffPCRConfig:
    """``cfg`` with ``backbone.neighbour_limits`` set (configs are frozen)."""
    limits = None if limits is None else [int(k) for k in limits]
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, neighbour_limits=limits))


def _calibrate_limits(cfg: DiffPCRConfig, train_root: Path, dist_info: DistInfo) -> DiffPCRConfig:
    """``cfg`` with ``backbone.neighbour_limits`` set once, on rank 0, from the unaugmented training pairs in name
    order (§R2), and shared with the other ranks."""
    limits = None
    if dist_info.main:
        pairs = FourDMatchPairs(train_root, cfg, augment=False, seed=cfg.train.seed)
        limits = calibrate_neighbour_limits(pairs.clouds(), cfg.backbone)
    return _with_limits(cfg, _broadcast(limits, dist_info))


def build_training(cfg: DiffPCRConfig, device: torch.device):
    """(model, optimizer, scheduler) of a fresh run: the model initialised from ``train.seed`` on ``device``."""
    torch.manual_seed(cfg.train.seed)
    model = DiffPCR(cfg).to(device)
    optimizer = build_optimizer(model, cfg.train)
    scheduler = build_scheduler(optimizer, cfg.train)
    return model, optimizer, scheduler


class WeightAverage:
    """The exponential moving average of a model's weights (``train.ema_decay`` = d): a frozen copy of the model,
    started at the weights the run starts from, whose parameters follow θ̄ ← θ̄ + (1 − d)(θ − θ̄) after every
    optimiser step (``TrainState.ema_updates`` counts them across resumes); buffers are copied. No warm-up: the
    long runs here continue trained weights, and a run from scratch forgets its start within a few 1/(1 − d)
    steps."""

    def __init__(self, model: DiffPCR, decay: float, state: Optional[dict] = None) -> None:
        self.decay = float(decay)
        self.model = copy.deepcopy(model).eval()
        for param in self.model.parameters():
            param.requires_grad_(False)
        if state is not None:
            self.model.load_state_dict(state)

    @torch.no_grad()
    def update(self, model: DiffPCR) -> None:
        """One update, towards ``model``'s current weights."""
        weight = 1.0 - self.decay
        for average, param in zip(self.model.parameters(), model.parameters()):
            average.lerp_(param.detach(), weight)
        for average, buffer in zip(self.model.buffers(), model.buffers()):
            average.copy_(buffer)


def resume_training(ckpt, model: DiffPCR, optimizer: torch.optim.Optimizer, scheduler, world: int) -> TrainState:
    """Load a checkpoint's model (its raw weights ``train_model`` when it holds a weight average), optimizer and
    scheduler states and RNG states; return its TrainState."""
    model.load_state_dict(ckpt.payload["train_model"] if "train_model" in ckpt.payload else ckpt.model_state)
    if ckpt.payload.get("optimizer") is not None:
        optimizer.load_state_dict(ckpt.payload["optimizer"])
        if optimizer.defaults.get("fused"):  # a checkpoint saved before the fused kernel would keep its loop
            for group in optimizer.param_groups:
                group["fused"] = True
                for p in group["params"]:  # the fused kernel reads its step counts on the parameters' device
                    step = optimizer.state.get(p, {}).get("step")
                    if isinstance(step, torch.Tensor):
                        optimizer.state[p]["step"] = step.to(device=p.device, dtype=torch.float32)
    if ckpt.payload.get("scheduler") is not None:
        scheduler.load_state_dict(ckpt.payload["scheduler"])
    state = TrainState.from_dict(ckpt.payload.get("train_state", {}), world)
    _set_rng_state(ckpt.payload.get("rng"))
    return state


def _prepare_out(out: Path, cfg: DiffPCRConfig, eval_cfg: EvalConfig, step: int) -> None:
    """Rank 0: drop log rows past ``step`` (a fresh start empties an earlier attempt's logs) and write the
    resolved config, with validation's ``eval`` section (``--config`` reads it back)."""
    from nonrigid.config import dump_yaml
    from nonrigid.fsutil import write_text

    for log in ("train_log.jsonl", "val_log.jsonl"):
        _trim_log(out / log, step)
    write_text(out / "config.yaml", dump_yaml({**to_dict(cfg), "eval": asdict(eval_cfg)}))


def _wrap_distributed(model: DiffPCR, cfg: DiffPCRConfig, dist_info: DistInfo) -> torch.nn.Module:
    """The module the steps call: ``model`` itself, or DistributedDataParallel around it under torchrun."""
    if not dist_info.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, find_unused_parameters=needs_find_unused_parameters(cfg))


def train_step(net: torch.nn.Module, batch, optimizer: torch.optim.Optimizer, params: list, clip: float,
               generator: torch.Generator, skip_nonfinite: bool):
    """One optimisation step on ``batch``: losses, backward, gradient clipping to ``clip`` (global norm), then the
    optimizer step, or none when the gradient norm is not finite and ``skip_nonfinite`` is set.

    Returns (losses dict, gradient norm before clipping, skipped).
    """
    losses = net(batch, generator=generator)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, clip, foreach=_fused_ok(params))
    skipped = not bool(torch.isfinite(grad_norm)) and skip_nonfinite
    if skipped:
        optimizer.zero_grad(set_to_none=True)
    else:
        optimizer.step()
    return losses, grad_norm, skipped


def _mean_losses(losses: dict, dist_info: DistInfo) -> list[float]:
    """The step's :data:`LOSS_KEYS` values, averaged over the ranks."""
    values = torch.stack([losses[k].detach().float() for k in LOSS_KEYS])
    if dist_info.distributed:
        import torch.distributed as dist

        dist.all_reduce(values)
        values /= dist_info.world
    return values.tolist()


class _StepLog:
    """Rank 0's ``train_log.jsonl`` rows and progress bar; every rank times its steps."""

    def __init__(self, path: Path, dist_info: DistInfo, total: int, progress: bool) -> None:
        from tqdm import tqdm

        self.path = path
        self.dist_info = dist_info
        self.bar = tqdm(total=total, disable=not (progress and dist_info.main), desc="train", unit="step",
                        dynamic_ncols=True)
        self.last_time = time.perf_counter()

    def step(self, state: TrainState, epoch: int, values: list[float], lr: float, grad_norm, skipped: bool) -> None:
        now = time.perf_counter()
        if self.dist_info.main:
            row = {"step": state.step, "epoch": epoch, "world": self.dist_info.world}
            row.update({k: float(v) for k, v in zip(LOSS_KEYS, values)})
            row.update({"lr": lr, "grad_norm": float(grad_norm), "skipped": skipped, "skipped_total": state.skipped,
                        "seconds": now - self.last_time})
            _append_jsonl(self.path, row)
            self.bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{row['lr']:.2e}", skipped=state.skipped)
        self.last_time = now
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


@dataclass
class _Run:
    """Everything one training run's loop works with (built by :func:`train`)."""

    cfg: DiffPCRConfig
    opts: TrainOptions
    dist_info: DistInfo
    out: Path
    model: DiffPCR
    net: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    state: TrainState
    train_set: FourDMatchPairs
    val_set: Optional[FourDMatchPairs]
    data_record: dict
    sampler: object
    max_steps: int
    log: _StepLog
    eval_cfg: EvalConfig
    items: "_EpochItems"
    loader: object
    hours: _Hours
    ema: Optional[WeightAverage] = None

    @property
    def weights(self) -> DiffPCR:
        """The model a checkpoint holds and validation scores: the weight average when there is one."""
        return self.model if self.ema is None else self.ema.model


def _save(run: _Run, name: str, resumable: bool = True) -> None:
    """Rank 0: write checkpoint ``name`` (relative to the run folder: model, train state, data folders,
    validation's eval settings and, when ``resumable``, optimizer, scheduler and RNG states), with the cumulative
    hours brought up to date (on every rank)."""
    run.hours.update(run.state, run.dist_info)
    if not run.dist_info.main:
        return
    resume = ({"optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(), "rng": _rng_state()}
              if resumable else {})
    if resumable and run.ema is not None:
        resume["train_model"] = run.model.state_dict()
    (run.out / name).parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run.out / name, run.weights, epoch=run.state.epoch, step=run.state.step,
                    train_state=run.state.to_dict(), data=run.data_record, eval=asdict(run.eval_cfg), **resume)


def _validate_and_keep_best(run: _Run) -> None:
    """Validate (when there is a validation set), log the row and save ``best.pt`` on a new best IR + NFMR."""
    if run.val_set is None:
        return
    state = run.state
    metrics = validate(run.weights, run.val_set, run.opts.val_steps, run.cfg.train.seed, run.dist_info,
                       run.opts.val_limit, run.eval_cfg)
    score = metrics["IR"] + metrics["NFMR"]
    state.last_val = {"step": state.step, "score": score}
    run.hours.update(state, run.dist_info)
    if run.dist_info.main:
        row = {"step": state.step, "epoch": state.epoch, **metrics, "score": score, "cpu_hours": state.cpu_hours,
               "wall_hours": state.wall_hours, "device": run.dist_info.device.type, "world": run.dist_info.world}
        if run.ema is not None:
            row["ema_decay"] = run.ema.decay  # the scores are the weight average's
        _append_jsonl(run.out / "val_log.jsonl", row)
    if state.best_score is None or score > state.best_score:
        state.best_score = score
        _save(run, "best.pt")


class _EpochItems:
    """The loader's sampler: the current epoch's remaining ``(epoch, index)`` items, refilled every epoch. The
    items carry their epoch, so one DataLoader with persistent workers serves the whole run and the workers keep
    their preprocessing cache (``train.cache_preprocessing``) from epoch to epoch."""

    def __init__(self) -> None:
        self.items: list = []

    def __iter__(self):
        return iter(list(self.items))

    def __len__(self) -> int:
        return len(self.items)


def _worker_init(_worker_id: int) -> None:
    """One torch thread per loader worker: the workers' numpy/scipy preprocessing should not fight the training
    step for the cores."""
    torch.set_num_threads(1)


def _make_loader(train_set: FourDMatchPairs, items: _EpochItems, batch_size: int, collate_fn, workers: int):
    from torch.utils.data import DataLoader

    return DataLoader(train_set, batch_size=batch_size, sampler=items, collate_fn=collate_fn,
                      num_workers=int(workers), persistent_workers=int(workers) > 0,
                      worker_init_fn=_worker_init if int(workers) > 0 else None)


def _train_epoch(run: _Run) -> bool:
    """The current epoch's remaining batches, one step each; True when ``max_steps`` ends the run inside it."""
    tc, state, device = run.cfg.train, run.state, run.dist_info.device
    params = [p for p in run.model.parameters() if p.requires_grad]
    clip = float("inf") if tc.grad_clip_norm is None else float(tc.grad_clip_norm)
    epoch = state.epoch
    run.sampler.set_epoch(epoch)
    run.train_set.set_epoch(epoch)
    run.items.items = [(epoch, int(i)) for i in list(run.sampler)[state.batch_in_epoch * tc.batch_size:]]
    for batch in run.loader:
        if state.step >= run.max_steps:
            return True
        batch = batch.to(device)
        gen = torch.Generator(device=device).manual_seed(_step_seed(tc.seed, run.dist_info.rank, state.step))
        losses, grad_norm, skipped = train_step(run.net, batch, run.optimizer, params, clip, gen,
                                                tc.skip_nonfinite_grad)
        state.skipped += int(skipped)
        if run.ema is not None and not skipped:
            run.ema.update(run.model)
            state.ema_updates += 1
        state.step += 1
        state.batch_in_epoch += 1
        values = _mean_losses(losses, run.dist_info)
        run.log.step(state, epoch, values, run.optimizer.param_groups[0]["lr"], grad_norm, skipped)
        if run.opts.save_every and state.step % int(run.opts.save_every) == 0:
            _save(run, "last.pt")
    return state.batch_in_epoch * tc.batch_size < len(run.sampler)  # max_steps reached inside the epoch


def _finish_distributed(dist_info: DistInfo) -> None:
    if dist_info.distributed:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()


# glibc mallopt(3) parameters
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep the memory a training step frees, for the next step to reuse (process-wide).

    A step allocates and frees hundreds of MB of temporaries (gathered neighbour features, kernel influences,
    their gradients). By default glibc serves every block above its mmap threshold (at most 32 MB) with a fresh
    mmap and unmaps it when freed, so the next step's block of the same size is zero-filled again by the kernel,
    page by page: 35-55 thousand page faults a step of the ``small`` preset. With mmap off and a 2 GB trim
    threshold, freed blocks stay in the heap and are reused; the process keeps its peak footprint (50 MB more at
    this size). Returns False, changing nothing, where the C library has no ``mallopt`` (not glibc)."""
    import ctypes

    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def train(cfg: DiffPCRConfig, opts: TrainOptions) -> dict:
    """Run (or resume) a training run; returns a summary {step, epoch, skipped, best_score, last_val, out}.

    ``cfg`` is ignored when ``opts.resume`` is set (the checkpoint's config is used, with ``opts.epochs``).
    Raises InputError for bad data folders or checkpoints.
    """
    from torch.utils.data.distributed import DistributedSampler

    dist_info = init_distributed(opts.device)
    if opts.threads is not None:
        if int(opts.threads) < 1:
            raise InputError("--threads", f"must be >= 1, got {opts.threads}")
        torch.set_num_threads(int(opts.threads))
    if opts.keep_freed_memory:
        keep_freed_memory()
    out = Path(opts.out)
    cfg, ckpt, init = _run_config(cfg, opts)
    eval_cfg = _eval_settings(opts, ckpt)
    tc = cfg.train

    train_root = split_root(opts.data, "train")
    if ckpt is None and cfg.backbone.neighbour_limits is None:
        cfg = _calibrate_limits(cfg, train_root, dist_info)
    train_set = FourDMatchPairs(train_root, cfg, augment=True, seed=tc.seed,
                                cache_preprocessing=tc.cache_preprocessing)
    val_root = _val_root(opts)
    val_set = FourDMatchPairs(val_root, cfg, augment=False, seed=tc.seed) if val_root is not None else None
    if dist_info.main:
        out.mkdir(parents=True, exist_ok=True)

    model, optimizer, scheduler = build_training(cfg, dist_info.device)
    if ckpt is not None:
        state = resume_training(ckpt, model, optimizer, scheduler, dist_info.world)
    elif init is not None:
        state = start_from_weights(init, model, scheduler, dist_info.world, opts.resume_schedule)
        if opts.resume_schedule and state.epoch >= tc.epochs:
            raise InputError("--epochs", f"{opts.init_weights} is at epoch {state.epoch}: give --epochs above it "
                                         "(the total, counted from the first run)")
    else:
        state = TrainState(world=dist_info.world)
    if dist_info.main:
        _prepare_out(out, cfg, eval_cfg, state.step)
    ema = None
    if tc.ema_decay is not None:  # a resumed average goes on; otherwise it starts at the weights the run starts from
        resumed = ckpt is not None and "train_model" in ckpt.payload
        ema = WeightAverage(model, tc.ema_decay, ckpt.model_state if resumed else None)
    net = _wrap_distributed(model, cfg, dist_info)

    sampler = DistributedSampler(train_set, num_replicas=dist_info.world, rank=dist_info.rank, shuffle=True,
                                 seed=tc.seed, drop_last=False)
    batches_per_epoch = math.ceil(len(sampler) / tc.batch_size)
    max_steps = opts.max_steps if opts.max_steps is not None else tc.epochs * batches_per_epoch
    data_record = {"data": str(opts.data), "val_data": None if opts.val_data is None else str(opts.val_data),
                   "train_split": str(train_root), "val_split": None if val_root is None else str(val_root)}
    if init is not None:  # the lineage: which weights this run continues, and from where
        from nonrigid.fsutil import file_sha256

        data_record["init_weights"] = {"path": str(opts.init_weights), "sha256": file_sha256(opts.init_weights),
                                       "schedule_resumed": bool(opts.resume_schedule), "step": state.step,
                                       "epoch": state.epoch}
    elif ckpt is not None and (ckpt.payload.get("data") or {}).get("init_weights"):
        data_record["init_weights"] = ckpt.payload["data"]["init_weights"]
    collate_fn = Collate(cfg.backbone)
    model.train()
    log = _StepLog(out / "train_log.jsonl", dist_info,
                   total=max(0, min(max_steps, tc.epochs * batches_per_epoch) - state.step), progress=opts.progress)
    items = _EpochItems()
    loader = _make_loader(train_set, items, tc.batch_size, collate_fn, opts.workers)
    run = _Run(cfg, opts, dist_info, out, model, net, optimizer, scheduler, state, train_set, val_set, data_record,
               sampler, max_steps, log, eval_cfg, items, loader, _Hours(state), ema)
    while state.epoch < tc.epochs and state.step < max_steps:
        if _train_epoch(run):
            break
        scheduler.step()
        state.epoch += 1
        state.batch_in_epoch = 0
        _validate_and_keep_best(run)
        _save(run, "last.pt")
        if opts.keep_epochs:  # weights and position only: a candidate to export or average, not to resume
            _save(run, f"epochs/epoch_{state.epoch:03d}.pt", resumable=False)
    log.close()
    if state.last_val is None or state.last_val["step"] != state.step:
        _validate_and_keep_best(run)
    _save(run, "last.pt")
    _finish_distributed(dist_info)
    return {"step": state.step, "epoch": state.epoch, "skipped": state.skipped, "best_score": state.best_score,
            "last_val": state.last_val, "out": str(out), "neighbour_limits": list(cfg.backbone.neighbour_limits),
            "cpu_hours": state.cpu_hours, "wall_hours": state.wall_hours}


# ---------------------------------------------------------------------------------------------------------------
# command line


def _resolve_config(args) -> tuple[DiffPCRConfig, EvalConfig]:
    """The model config and validation's eval settings (its ``eval`` section) of ``--config``/``--preset``/``--set``
    (with ``--init-weights`` and neither ``--config`` nor ``--preset``: the weights' config, ``--set`` on top)."""
    from nonrigid.config import apply_overrides, build_dataclass, load_yaml

    if args.init_weights and not args.config and args.preset is None:
        values = to_dict(load_checkpoint(args.init_weights, "cpu").config)
    else:
        values = load_yaml(args.config) if args.config else {}
    if args.preset is not None:
        if args.config and values.get("preset", args.preset) != args.preset:
            raise InputError("--preset", f"{args.config} is preset {values.get('preset')!r}, not {args.preset!r}")
        values["preset"] = args.preset
    apply_overrides(values, args.overrides)
    if args.seed is not None:
        values.setdefault("train", {})["seed"] = int(args.seed)
    eval_values = values.pop("eval", None) or {}
    if not isinstance(eval_values, dict):
        raise InputError("--config/--set", f"eval must be a mapping, got {eval_values!r}")
    return from_dict(values), build_dataclass(EvalConfig, eval_values, "eval")


def _handler(args) -> int:
    if args.resume is not None and (args.config or args.overrides or args.preset):
        raise InputError("--resume", "a resumed run takes its config from the checkpoint; drop --config/--set/--preset")
    if args.resume is not None and args.init_weights is not None:
        raise InputError("--init-weights", "give --resume (a run folder's checkpoint) or --init-weights, not both")
    if args.data is None and args.resume is None:
        raise InputError("--data", "give the training data folder (DIR/train, or a folder of .npz pairs)")
    cfg, eval_cfg = _resolve_config(args) if args.resume is None else (None, None)
    data, val_data = args.data, args.val_data
    if data is None:  # resume without --data: the folders recorded in the checkpoint
        recorded = load_checkpoint(args.resume, "cpu").payload.get("data") or {}
        if not recorded.get("data"):
            raise InputError("--data", "the checkpoint does not record its data folder; pass --data")
        data = recorded["data"]
        val_data = val_data or recorded.get("val_data")
    out = args.out or (str(Path(args.resume).parent) if args.resume else "out/train")
    opts = TrainOptions(
        data=Path(data), out=Path(out), val_data=Path(val_data) if val_data else None,
        epochs=args.epochs, max_steps=args.max_steps, resume=Path(args.resume) if args.resume else None,
        device=args.device or "cpu", val_steps=args.val_steps, val_limit=args.val_limit, workers=args.workers,
        save_every=args.save_every, keep_epochs=bool(args.keep_epochs), progress=not args.quiet, eval=eval_cfg,
        threads=args.threads, keep_freed_memory=bool(args.keep_freed_memory),
        init_weights=Path(args.init_weights) if args.init_weights else None,
        resume_schedule=bool(args.resume_schedule_from_provenance),
    )
    if opts.val_steps < 0:
        raise InputError("--val-steps", f"must be >= 0, got {opts.val_steps}")
    summary = train(cfg, opts)
    if not args.quiet and int(os.environ.get("RANK", "0")) == 0:
        val = summary["last_val"]
        score = "no validation" if val is None else f"val IR+NFMR {val['score']:.1f}"
        print(f"train: {summary['step']} steps ({summary['epoch']} epochs done, {summary['skipped']} skipped); "
              f"{score}; wrote {summary['out']}/")
    return 0


def register_cli(subparsers, parents: list) -> None:
    """Add the ``train`` command to ``nonrigid``'s sub-parsers (entry point ``nonrigid.commands: train``)."""
    p = subparsers.add_parser("train", parents=list(parents), conflict_handler="resolve",
                              help="train the Diff-PCR matcher (runs under torchrun for several processes)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="diffpcr config YAML, e.g. configs/diffpcr/small.yaml")
    p.add_argument("--preset", default=None, help="preset when no --config is given (paper, small)")
    p.add_argument("--data", default=None, help="training data: DIR/train, or DIR itself without split folders")
    p.add_argument("--val-data", default=None, help="validation folder (default: DIR/val when it exists)")
    p.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in total")
    p.add_argument("--resume", default=None, help="continue from a checkpoint (last.pt)")
    p.add_argument("--init-weights", default=None,
                   help="start from these weights (a checkpoint or an export, e.g. diffpcr/weights/diffpcr_small.pt)")
    p.add_argument("--resume-schedule-from-provenance", action="store_true",
                   help="with --init-weights: continue step, epoch, LR schedule and hours from the weights' record")
    p.add_argument("--val-steps", type=int, default=5, help="reverse steps of the validation sampler (default 5)")
    p.add_argument("--val-limit", type=int, default=None, help="validate on at most this many pairs")
    p.add_argument("--workers", type=int, default=0,
                   help="DataLoader worker processes (default 0); each uses one torch thread")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of the training process (default: torch's; 1 is faster on a loaded machine)")
    p.add_argument("--keep-freed-memory", action=argparse.BooleanOptionalAction, default=True,
                   help="keep the memory a step frees for the next (glibc; default on, about 1.15x faster on this "
                        "project's 2-core machine)")
    p.add_argument("--save-every", type=int, default=0, help="also write last.pt every N steps")
    p.add_argument("--keep-epochs", action="store_true",
                   help="also keep each finished epoch's weights as OUT/epochs/epoch_NNN.pt (about 9 MB each)")
    p.set_defaults(func=_handler)


def main(argv: Optional[list] = None) -> int:
    """``python -m diffpcr.train ARGS`` == ``nonrigid train ARGS`` (what torchrun launches)."""
    from nonrigid.cli import main as cli_main

    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
