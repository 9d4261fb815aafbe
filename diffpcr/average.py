"""Uniform weight averages of checkpoints of one training run (stochastic weight averaging).

    python -m diffpcr.average OUT.pt RUN/epochs/epoch_28.pt RUN/epochs/epoch_29.pt RUN/epochs/epoch_30.pt

Izmailov et al. 2018 ("Averaging Weights Leads to Wider Optima and Better Generalization"): the mean of the
weights along the end of a run often generalises better than any one of them. The inputs must be the same network
(``diffpcr.model.architecture_differences`` empty, the same state keys and shapes); every floating-point tensor of
the model state is averaged, every other one (integer buffers) must be equal in all inputs. A network with
BatchNorm (``backbone.norm = "batch"``) is refused: its running statistics would need recomputing on training
data, which this command does not do. The other norms keep no statistics, so the average is complete.

The output is a checkpoint ``load_checkpoint`` / ``python -m diffpcr.export`` read like one written by ``train``:
the first input's config, the averaged state, the last input's position (``epoch``, ``step``, ``train_state``,
``data``, so that an export of it continues the lineage's schedule from there) and ``averaged_from`` (path,
sha256, step and epoch of each input), without optimiser or scheduler state. It is a candidate like any other:
it replaces the shipped weights only through the export's gate.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

import torch

from nonrigid.errors import InputError
from nonrigid.fsutil import atomic_path, file_sha256

from .model import architecture_differences, load_checkpoint

__all__ = ["average_states", "average_checkpoints", "main"]


def average_states(states: list) -> dict:
    """The uniform mean of model state dicts with the same keys and shapes: floating tensors averaged (in float64,
    returned in their own dtype), other tensors required equal. Raises ValueError naming the first mismatch."""
    if not states:
        raise ValueError("nothing to average")
    keys = list(states[0])
    out = {}
    for i, state in enumerate(states[1:], start=1):
        if set(state) != set(keys):
            diff = sorted(set(state) ^ set(keys))
            raise ValueError(f"input {i} has other state keys than input 0 ({diff[:3]})")
    for key in keys:
        tensors = [s[key] for s in states]
        first = tensors[0]
        for i, t in enumerate(tensors[1:], start=1):
            if t.shape != first.shape or t.dtype != first.dtype:
                raise ValueError(f"{key}: input {i} is {tuple(t.shape)} {t.dtype}, input 0 {tuple(first.shape)} "
                                 f"{first.dtype}")
        if first.is_floating_point():
            total = torch.zeros(first.shape, dtype=torch.float64)
            for t in tensors:
                total += t.detach().to("cpu", torch.float64)
            out[key] = (total / len(tensors)).to(first.dtype)
        else:
            for i, t in enumerate(tensors[1:], start=1):
                if not torch.equal(t, first):
                    raise ValueError(f"{key}: the non-floating tensor differs between input 0 and input {i}")
            out[key] = first.detach().to("cpu").clone()
    return out


def average_checkpoints(paths: list, out: str | Path) -> dict:
    """Write the average of the checkpoints ``paths`` to ``out`` (atomically); returns its ``averaged_from``
    list. Raises InputError naming the file that is unreadable, another network, or has BatchNorm."""
    if not paths:
        raise InputError("checkpoints", "give at least one checkpoint to average")
    ckpts = [load_checkpoint(p, "cpu") for p in paths]
    base = ckpts[0]
    if base.config.backbone.norm == "batch":
        raise InputError(paths[0], "backbone.norm is 'batch': averaged BatchNorm statistics would need recomputing")
    for p, ck in zip(paths[1:], ckpts[1:]):
        diffs = architecture_differences(ck.config, base.config)
        if diffs:
            raise InputError(p, f"another network than {paths[0]} ({'; '.join(diffs[:3])})")
    try:
        state = average_states([ck.model_state for ck in ckpts])
    except ValueError as exc:
        raise InputError(paths[-1], f"cannot average: {exc}") from None
    sources = [{"path": str(p), "sha256": file_sha256(p), "step": ck.payload.get("step"),
                "epoch": ck.payload.get("epoch")} for p, ck in zip(paths, ckpts)]
    last = ckpts[-1].payload
    payload = {k: base.payload[k] for k in ("format", "version", "config", "neighbour_limits", "torch_version")
               if k in base.payload}
    payload["model"] = state
    payload.update({k: last[k] for k in ("epoch", "step", "train_state", "data", "eval") if k in last})
    payload["averaged_from"] = sources
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        torch.save(payload, tmp)
    return sources


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffpcr.average", description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="the averaged checkpoint to write")
    parser.add_argument("checkpoints", nargs="+", help="checkpoints of one network (train's last.pt / best.pt)")
    args = parser.parse_args(argv)
    try:
        sources = average_checkpoints(args.checkpoints, args.out)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    steps = ", ".join(str(s["step"]) for s in sources)
    print(f"wrote {args.out}: the mean of {len(sources)} checkpoints (steps {steps}), sha256 "
          f"{file_sha256(args.out)[:12]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
