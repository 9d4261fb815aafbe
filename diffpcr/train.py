"""``nonrigid train``: trains the Diff-PCR matcher on 4DMatch-format folders; one process or ``torchrun``.

    nonrigid train --config configs/diffpcr/small.yaml --data DIR [--val-data DIR] [--epochs N] [--max-steps N]
                   [--resume CKPT] --out RUN_DIR [--set train.lr=0.001 ...]

- Data: the training split is DIR/train (DIR itself when it has no split folders), validation DIR/val (or the
  ``--val-data`` folder), as written by ``nonrigid synth`` (``diffpcr.data``).
- Neighbour limits K_l: calibrated once from the training split at the start of a fresh run
  (``preprocess.calibrate_neighbour_limits``, unaugmented pairs in name order) unless the config already has them;
  stored in the config and so in every checkpoint; never recomputed at test time (diffpcr.md §12 #15).
- Optimisation (diffpcr.md §10): SGD(lr 0.015, momentum 0.93, weight decay 1e-6) or Adam (``train.optimizer``,
  the small preset's choice), ExponentialLR(γ) stepped once per epoch, ``train.batch_size`` pairs per process and
  step; optional global-norm clipping (``train.grad_clip_norm``); a step whose gradient norm is not finite is
  skipped (``train.skip_nonfinite_grad``) and counted in the log.
- Randomness: the model is initialised from ``train.seed``; the epoch order is DistributedSampler(seed, epoch); each
  sample's augmentation is a function of (seed, epoch, index); t and ε of step k are drawn from a generator seeded
  by (seed, rank, k). A resumed run therefore repeats exactly what the uninterrupted run would have done.
- Outputs in RUN_DIR (rank 0 only): ``config.yaml`` (resolved, with the limits), ``train_log.jsonl`` (one row per
  step: step, epoch, losses, lr, grad_norm, skipped, seconds), ``val_log.jsonl`` (one row per validation: IR,
  NFMR in %), ``last.pt`` (every epoch, every ``--save-every`` steps and at the end) and ``best.pt`` (highest
  validation IR + NFMR), written atomically. Checkpoints hold model, optimizer, scheduler, config, neighbour
  limits, epoch/step and RNG states, as tensors and plain values (``torch.load(weights_only=True)``).
- Distributed: when WORLD_SIZE > 1 (``torchrun --nproc_per_node=K``), ``torch.distributed`` is initialised from
  the environment (gloo on the CPU, nccl on CUDA, one GPU per LOCAL_RANK), the data is split by
  DistributedSampler, the model is wrapped in DistributedDataParallel (``find_unused_parameters`` only where the
  config leaves parameters without gradient), and validation pairs are split across ranks and summed.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nonrigid.errors import InputError
from nonrigid.fsutil import append_jsonl as _append_jsonl  # flushed and fsynced

from .config import DiffPCRConfig, from_dict, to_dict
from .data import Collate, FourDMatchPairs, split_root
from .model import DiffPCR, load_checkpoint, match_pair, needs_find_unused_parameters, save_checkpoint
from .preprocess import calibrate_neighbour_limits

__all__ = ["TrainOptions", "DistInfo", "init_distributed", "build_optimizer", "build_scheduler", "matcher_metrics",
           "validate", "train", "register_cli", "main"]


@dataclass
class TrainOptions:
    """Options of one training run that are not part of the model config.

    Fields:
        data: training data folder (its ``train`` split, or itself); val_data: validation folder (None: DIR/val
            when it exists, else no validation).
        out: run folder; epochs: overrides ``train.epochs``; max_steps: stop after this many steps in total.
        resume: a ``last.pt``/``best.pt`` to continue from (the config then comes from the checkpoint).
        device: "cpu" or "cuda"; val_steps: reverse steps of the validation sampler (few, to keep it cheap);
        val_limit: at most this many validation pairs (None = all); workers: DataLoader processes;
        save_every: also write ``last.pt`` every this many steps (0 = per epoch and at the end);
        progress: a tqdm bar on rank 0.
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
    progress: bool = True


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
    """SGD(lr, momentum, weight_decay) or Adam(lr, betas, weight_decay) from a ``TrainConfig``."""
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay)
    raise ValueError(f"train.optimizer must be 'sgd' or 'adam', got {cfg.optimizer!r}")


def build_scheduler(optimizer: torch.optim.Optimizer, cfg) -> torch.optim.lr_scheduler.ExponentialLR:
    """ExponentialLR(γ = ``lr_decay``), stepped once per epoch (diffpcr.md §10)."""
    return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=cfg.lr_decay)


def _step_seed(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1)[0])


def matcher_metrics(pair, corr) -> dict:
    """IR and NFMR (%) of correspondences on a pair with ground truth, as ``nonrigid.pipeline.evaluate`` computes
    them (thresholds of ``EvalConfig``: 0.04 m, NFMR radius 0.1 m; superpoints as the matched points)."""
    from nonrigid.metrics import coarse_gt_target, inlier_ratio, nfmr
    from nonrigid.pipeline import EvalConfig

    ec = EvalConfig()
    rot, trans = pair.gt_rigid()
    gt_tgt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
    ir = inlier_ratio(corr.src_points, corr.tgt_points, gt_tgt, thresh=ec.match_thresh)
    idx = pair.metric_index if pair.metric_index is not None else torch.arange(pair.src.shape[0])
    query = pair.src[idx]
    score = nfmr(corr.src_points, corr.tgt_points, query, pair.gt_warp(query, pair.gt_s2t_flow[idx]),
                 thresh=ec.match_thresh, radius=ec.nfmr_radius)
    return {"IR": ir, "NFMR": score, "num_correspondences": len(corr)}


def validate(model: DiffPCR, dataset: FourDMatchPairs, steps: int, seed: int, dist_info: DistInfo,
             limit: Optional[int] = None) -> dict:
    """Mean IR and NFMR (%) over the validation pairs, each matched with ``steps`` reverse steps (``seed``).

    Pairs are split across ranks (index % world) and the sums reduced, so every rank returns the same numbers.
    """
    count = len(dataset) if limit is None else min(len(dataset), int(limit))
    sums = torch.zeros(4, dtype=torch.float64)  # IR, NFMR, correspondences, pairs
    for index in range(dist_info.rank, count, dist_info.world):
        pair = dataset.load_pair(index)
        corr = match_pair(model, pair, steps=steps, seed=seed)
        m = matcher_metrics(pair, corr)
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


def train(cfg: DiffPCRConfig, opts: TrainOptions) -> dict:
    """Run (or resume) a training run; returns a summary {step, epoch, skipped, best_score, last_val, out}.

    ``cfg`` is ignored when ``opts.resume`` is set (the checkpoint's config is used, with ``opts.epochs``).
    Raises InputError for bad data folders or checkpoints.
    """
    from tqdm import tqdm

    dist_info = init_distributed(opts.device)
    device = dist_info.device
    out = Path(opts.out)
    ckpt = None
    if opts.resume is not None:
        ckpt = load_checkpoint(opts.resume, "cpu")
        cfg = ckpt.config
    if opts.epochs is not None:
        if int(opts.epochs) < 1:
            raise InputError("--epochs", f"must be >= 1, got {opts.epochs}")
        cfg.train.epochs = int(opts.epochs)
    if opts.max_steps is not None and int(opts.max_steps) < 0:
        raise InputError("--max-steps", f"must be >= 0, got {opts.max_steps}")
    tc = cfg.train

    train_root = split_root(opts.data, "train")
    train_set = FourDMatchPairs(train_root, cfg, augment=True, seed=tc.seed)
    val_root = _val_root(opts)
    val_set = FourDMatchPairs(val_root, cfg, augment=False, seed=tc.seed) if val_root is not None else None

    if dist_info.main:
        out.mkdir(parents=True, exist_ok=True)
    if ckpt is None and cfg.backbone.neighbour_limits is None:
        limits = None
        if dist_info.main:  # once, from the unaugmented training pairs in name order (diffpcr.md §2)
            limits = calibrate_neighbour_limits(FourDMatchPairs(train_root, cfg, augment=False, seed=tc.seed).clouds(),
                                                cfg.backbone)
        cfg.backbone.neighbour_limits = [int(k) for k in _broadcast(limits, dist_info)]

    torch.manual_seed(tc.seed)
    model = DiffPCR(cfg).to(device)
    optimizer = build_optimizer(model, tc)
    scheduler = build_scheduler(optimizer, tc)
    state = {"epoch": 0, "step": 0, "batch_in_epoch": 0, "skipped": 0, "best_score": None, "last_val": None,
             "world": dist_info.world}
    if ckpt is not None:
        model.load_state_dict(ckpt.model_state)
        if ckpt.payload.get("optimizer") is not None:
            optimizer.load_state_dict(ckpt.payload["optimizer"])
        if ckpt.payload.get("scheduler") is not None:
            scheduler.load_state_dict(ckpt.payload["scheduler"])
        saved = ckpt.payload.get("train_state", {})
        state.update({k: saved[k] for k in state if k in saved and k != "world"})
        _set_rng_state(ckpt.payload.get("rng"))
    if dist_info.main:  # a fresh start (step 0) empties an earlier attempt's logs
        for log in ("train_log.jsonl", "val_log.jsonl"):
            _trim_log(out / log, state["step"])
    if dist_info.main:
        from nonrigid.config import dump_yaml
        from nonrigid.fsutil import write_text

        write_text(out / "config.yaml", dump_yaml(to_dict(cfg)))

    net = model
    if dist_info.distributed:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, find_unused_parameters=needs_find_unused_parameters(cfg))

    from torch.utils.data import DataLoader
    from torch.utils.data.distributed import DistributedSampler

    sampler = DistributedSampler(train_set, num_replicas=dist_info.world, rank=dist_info.rank, shuffle=True,
                                 seed=tc.seed, drop_last=False)
    batches_per_epoch = math.ceil(len(sampler) / tc.batch_size)
    max_steps = opts.max_steps if opts.max_steps is not None else tc.epochs * batches_per_epoch
    params = [p for p in model.parameters() if p.requires_grad]
    clip = float("inf") if tc.grad_clip_norm is None else float(tc.grad_clip_norm)

    def save(name: str) -> None:
        if not dist_info.main:
            return
        save_checkpoint(out / name, model, optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
                        epoch=state["epoch"], step=state["step"], train_state=dict(state), rng=_rng_state(),
                        data={"data": str(opts.data), "val_data": None if opts.val_data is None else str(opts.val_data),
                              "train_split": str(train_root), "val_split": None if val_root is None else str(val_root)})

    def run_validation() -> None:
        if val_set is None:
            return
        metrics = validate(model, val_set, opts.val_steps, tc.seed, dist_info, opts.val_limit)
        score = metrics["IR"] + metrics["NFMR"]
        state["last_val"] = {"step": state["step"], "score": score}
        if dist_info.main:
            _append_jsonl(out / "val_log.jsonl", {"step": state["step"], "epoch": state["epoch"], **metrics,
                                                   "score": score})
        if state["best_score"] is None or score > state["best_score"]:
            state["best_score"] = score
            save("best.pt")

    total_to_run = max(0, min(max_steps, tc.epochs * batches_per_epoch) - state["step"])
    bar = tqdm(total=total_to_run, disable=not (opts.progress and dist_info.main), desc="train", unit="step",
               dynamic_ncols=True)
    collate_fn = Collate(cfg.backbone)
    model.train()
    last_time = time.perf_counter()
    while state["epoch"] < tc.epochs and state["step"] < max_steps:
        epoch = state["epoch"]
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        indices = list(sampler)[state["batch_in_epoch"] * tc.batch_size:]
        loader = DataLoader(train_set, batch_size=tc.batch_size, sampler=indices, collate_fn=collate_fn,
                            num_workers=opts.workers)
        stopped = False
        for batch in loader:
            if state["step"] >= max_steps:
                stopped = True
                break
            batch = batch.to(device)
            gen = torch.Generator(device=device).manual_seed(_step_seed(tc.seed, dist_info.rank, state["step"]))
            losses = net(batch, generator=gen)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, clip)
            finite = bool(torch.isfinite(grad_norm))
            skipped = not finite and tc.skip_nonfinite_grad
            if skipped:
                optimizer.zero_grad(set_to_none=True)
                state["skipped"] += 1
            else:
                optimizer.step()
            state["step"] += 1
            state["batch_in_epoch"] += 1
            values = torch.stack([losses[k].detach().float() for k in ("loss", "matching", "warping", "simple",
                                                                        "recall")])
            if dist_info.distributed:
                import torch.distributed as dist

                dist.all_reduce(values)
                values /= dist_info.world
            now = time.perf_counter()
            if dist_info.main:
                row = {"step": state["step"], "epoch": epoch, "world": dist_info.world}
                row.update({k: float(v) for k, v in zip(("loss", "matching", "warping", "simple", "recall"),
                                                        values.tolist())})
                row.update({"lr": optimizer.param_groups[0]["lr"], "grad_norm": float(grad_norm),
                            "skipped": skipped, "skipped_total": state["skipped"], "seconds": now - last_time})
                _append_jsonl(out / "train_log.jsonl", row)
                bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{row['lr']:.2e}", skipped=state["skipped"])
            last_time = now
            bar.update(1)
            if opts.save_every and state["step"] % int(opts.save_every) == 0:
                save("last.pt")
        if stopped or state["batch_in_epoch"] * tc.batch_size < len(sampler):
            break  # max_steps reached inside the epoch
        scheduler.step()
        state["epoch"] += 1
        state["batch_in_epoch"] = 0
        run_validation()
        save("last.pt")
    bar.close()
    if state["last_val"] is None or state["last_val"]["step"] != state["step"]:
        run_validation()
    save("last.pt")
    if dist_info.distributed:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return {"step": state["step"], "epoch": state["epoch"], "skipped": state["skipped"],
            "best_score": state["best_score"], "last_val": state["last_val"], "out": str(out),
            "neighbour_limits": list(cfg.backbone.neighbour_limits)}


# ---------------------------------------------------------------------------------------------------------------
# command line


def _resolve_config(args) -> DiffPCRConfig:
    from nonrigid.config import apply_overrides, load_yaml

    values = load_yaml(args.config) if args.config else {}
    if args.preset is not None:
        if args.config and values.get("preset", args.preset) != args.preset:
            raise InputError("--preset", f"{args.config} is preset {values.get('preset')!r}, not {args.preset!r}")
        values["preset"] = args.preset
    apply_overrides(values, args.overrides)
    if args.seed is not None:
        values.setdefault("train", {})["seed"] = int(args.seed)
    cfg = from_dict(values)
    return cfg


def _handler(args) -> int:
    if args.resume is not None and (args.config or args.overrides or args.preset):
        raise InputError("--resume", "a resumed run takes its config from the checkpoint; drop --config/--set/--preset")
    if args.data is None and args.resume is None:
        raise InputError("--data", "give the training data folder (DIR/train, or a folder of .npz pairs)")
    cfg = _resolve_config(args) if args.resume is None else None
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
        save_every=args.save_every, progress=not args.quiet,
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
    p.add_argument("--val-steps", type=int, default=5, help="reverse steps of the validation sampler (default 5)")
    p.add_argument("--val-limit", type=int, default=None, help="validate on at most this many pairs")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--save-every", type=int, default=0, help="also write last.pt every N steps")
    p.set_defaults(func=_handler)


def main(argv: Optional[list] = None) -> int:
    """``python -m diffpcr.train ARGS`` == ``nonrigid train ARGS`` (what torchrun launches)."""
    from nonrigid.cli import main as cli_main

    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
