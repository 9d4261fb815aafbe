"""Weights-only copies of training checkpoints, the form the package ships (``diffpcr/weights/``).

    python -m diffpcr.export RUN/best.pt diffpcr/weights/diffpcr_small.pt

A training checkpoint (``train`` writes ``last.pt`` / ``best.pt``) also holds the optimiser and scheduler
states and the RNG (about 3× the weights). The exported file keeps what inference needs: the config with the
neighbour limits, the model state, and a ``provenance`` record (source file and its SHA-256, training step and
epoch, the data folders and the last validation) so that a model card can be checked against the file. It
loads with ``diffpcr.model.load_model`` and the ``diffpcr`` / ``oneshot`` matchers like any checkpoint.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

from nonrigid.fsutil import file_sha256

from .model import DiffPCR, load_checkpoint, save_checkpoint

__all__ = ["sha256", "export_weights", "main"]

_PROVENANCE_KEYS = ("epoch", "step", "data")


sha256 = file_sha256
"""Hex SHA-256 of a file's bytes (``nonrigid.fsutil.file_sha256``)."""


_INFERENCE_SECTIONS = ("sampler", "correspondence")
"""Config sections an export may change: they steer inference only, never the network (so the weights still fit)."""


def export_weights(checkpoint: str | Path, out: str | Path, overrides: Optional[list] = None) -> dict:
    """Write the weights-only copy of ``checkpoint`` to ``out`` (atomically); returns its provenance record.

    Args:
        checkpoint: a file written by ``train``; out: the file to write.
        overrides: "section.key=value" strings for the inference-only sections (``sampler``, ``correspondence``),
            e.g. a correspondence threshold chosen on validation; recorded in the provenance.

    Raises InputError (naming the file or option) when ``checkpoint`` is not a readable Diff-PCR checkpoint or an
    override touches another section.
    """
    from nonrigid.config import apply_overrides
    from nonrigid.errors import InputError

    from .config import from_dict, to_dict

    ckpt = load_checkpoint(checkpoint, "cpu")
    cfg = ckpt.config
    overrides = list(overrides or [])
    if overrides:
        for item in overrides:
            if str(item).split(".", 1)[0] not in _INFERENCE_SECTIONS:
                raise InputError("--set", f"{item!r}: an export may only change {', '.join(_INFERENCE_SECTIONS)}")
        values = to_dict(cfg)
        apply_overrides(values, overrides)
        cfg = from_dict(values)
    model = DiffPCR(cfg)
    model.load_state_dict(ckpt.model_state, strict=True)
    state = ckpt.payload.get("train_state") or {}
    provenance = {
        "source": str(Path(checkpoint).name),
        "source_sha256": sha256(checkpoint),
        **{k: ckpt.payload.get(k) for k in _PROVENANCE_KEYS if ckpt.payload.get(k) is not None},
        "last_val": state.get("last_val"),
        "best_score": state.get("best_score"),
        "skipped_steps": state.get("skipped"),
        "overrides": overrides,
    }
    save_checkpoint(out, model, provenance=provenance)
    return provenance


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffpcr.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint written by `nonrigid train` (last.pt, best.pt)")
    parser.add_argument("out", help="the weights-only file to write")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="inference option to store with the weights, e.g. correspondence.threshold=0.1")
    args = parser.parse_args(argv)
    from nonrigid.errors import InputError

    try:
        provenance = export_weights(args.checkpoint, args.out, args.overrides)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    size = Path(args.out).stat().st_size / 1e6
    print(f"wrote {args.out} ({size:.1f} MB, step {provenance.get('step')}, sha256 {sha256(args.out)[:12]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
