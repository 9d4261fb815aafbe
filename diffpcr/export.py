"""Weights-only copies of training checkpoints, the form the package ships (``diffpcr/weights/``).

    python -m diffpcr.export RUN/best.pt diffpcr/weights/diffpcr_small.pt [--set sampler.init=backbone]
    python -m diffpcr.export RUN/best.pt diffpcr/weights/diffpcr_small.pt --only-if-better --val-data DIR

A training checkpoint (``train`` writes ``last.pt`` / ``best.pt``) also holds the optimiser and scheduler
states and the RNG (about 3× the weights). The exported file keeps what inference needs: the config with the
neighbour limits, the model state, and a ``provenance`` record (source file and its SHA-256, training step and
epoch, the data folders and the last validation, the run's cumulative CPU and wall hours) so that a model card
can be checked against the file, and so that ``nonrigid train --init-weights FILE
--resume-schedule-from-provenance`` can continue its schedule. It loads with ``diffpcr.model.load_model`` and
the ``diffpcr`` / ``oneshot`` matchers like any checkpoint.

``--only-if-better``: the file at OUT is replaced only when the candidate (with its ``--set`` inference options
applied, i.e. as it would be shipped) scores a higher validation IR + NFMR than the file there, both measured
now by ``diffpcr.train.validate`` on the same ``--val-data`` pairs, reverse steps, seed and eval settings (the
defaults of ``nonrigid eval``); a missing OUT counts as beaten. The provenance then records both scores.

``--pipeline-pairs N`` (and ``--pipeline-extra FILE.npz``, repeatable) adds a second test: the whole default
pipeline (``diffpcr`` + the default pruner and back-end, as ``nonrigid eval`` runs it) on N of those validation
pairs (evenly spaced) and the extra pairs, with each file. The candidate must also reach a mean EPE no higher
than the file at OUT (``--pipeline-cache DIR`` keeps its rows for a rerun). Better matches do not always make a
better registration: a candidate of session 25 validated at IR + NFMR 95.2 against 92.9 and made the cactus views
of the results page worse (docs/DIFFPCR.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

import torch

from nonrigid.fsutil import file_sha256

from .model import DiffPCR, load_checkpoint, save_checkpoint

__all__ = ["sha256", "export_weights", "export_if_better", "validation_score", "rank_checkpoints", "pipeline_pairs",
           "pipeline_scores", "main"]

_PROVENANCE_KEYS = ("epoch", "step", "data")


sha256 = file_sha256
"""Hex SHA-256 of a file's bytes (``nonrigid.fsutil.file_sha256``)."""


_INFERENCE_SECTIONS = ("sampler", "correspondence")
"""Config sections an export may change: they steer inference only, never the network (so the weights still fit)."""


def _check_overrides(overrides: Optional[list]) -> None:
    """InputError for an override outside the inference-only sections (an export may not change the network)."""
    from nonrigid.errors import InputError

    for item in overrides or []:
        if str(item).split(".", 1)[0] not in _INFERENCE_SECTIONS:
            raise InputError("--set", f"{item!r}: an export may only change {', '.join(_INFERENCE_SECTIONS)}")


def export_weights(checkpoint: str | Path, out: str | Path, overrides: Optional[list] = None,
                   comparison: Optional[dict] = None) -> dict:
    """Write the weights-only copy of ``checkpoint`` to ``out`` (atomically); returns its provenance record.

    Args:
        checkpoint: a file written by ``train``; out: the file to write.
        overrides: "section.key=value" strings for the inference-only sections (``sampler``, ``correspondence``),
            e.g. a correspondence threshold chosen on validation; recorded in the provenance.
        comparison: the validation that decided the export (``export_if_better``), recorded in the provenance.

    Raises InputError (naming the file or option) when ``checkpoint`` is not a readable Diff-PCR checkpoint or an
    override touches another section.
    """
    from nonrigid.config import apply_overrides

    from .config import from_dict, to_dict

    ckpt = load_checkpoint(checkpoint, "cpu")
    cfg = ckpt.config
    overrides = list(overrides or [])
    _check_overrides(overrides)
    if overrides:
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
        "cpu_hours": state.get("cpu_hours"),
        "wall_hours": state.get("wall_hours"),
        "overrides": overrides,
        **({"averaged_from": ckpt.payload["averaged_from"]} if ckpt.payload.get("averaged_from") else {}),
        **({"comparison": comparison} if comparison else {}),
    }
    save_checkpoint(out, model, provenance=provenance)
    return provenance


def _as_shipped(checkpoint, overrides: list) -> DiffPCR:
    """The model of ``checkpoint`` (a path, or a ``Checkpoint`` already loaded) with the inference ``overrides``
    applied (eval mode, CPU)."""
    from nonrigid.config import apply_overrides

    from .config import from_dict, to_dict

    ckpt = checkpoint if hasattr(checkpoint, "model_state") else load_checkpoint(checkpoint, "cpu")
    values = to_dict(ckpt.config)
    apply_overrides(values, list(overrides or []))
    model = DiffPCR(from_dict(values))
    model.load_state_dict(ckpt.model_state, strict=True)
    return model.eval()


def pipeline_pairs(root: str | Path, count: int, extra: Optional[list] = None) -> list:
    """The pairs of the pipeline test: ``count`` of the ``.npz`` pairs under ``root`` (sorted by path, evenly spaced,
    the first included), then the ``extra`` files. Raises InputError naming a missing or non-.npz extra file."""
    from nonrigid.errors import InputError

    found = sorted(Path(root).rglob("*.npz"))
    count = min(max(0, int(count)), len(found))
    chosen = [found[(i * len(found)) // count] for i in range(count)] if count else []
    for item in extra or []:
        if Path(item).suffix.lower() != ".npz" or not Path(item).is_file():
            raise InputError(item, "--pipeline-extra needs an existing 4DMatch-format .npz pair with ground truth")
        chosen.append(Path(item))
    return chosen


def pipeline_scores(weights: str | Path, pairs: list, seed: int = 0, device: str = "cpu",
                    cache: str | Path | None = None, weights_id: Optional[str] = None) -> dict:
    """The default pipeline with the ``diffpcr`` matcher on ``weights``, as ``nonrigid eval`` runs each pair (its
    per-pair seed, no mesh refinement): {"pairs": [{"pair", "EPE", "AccR", "kept_fit", "reused"}], "EPE", "AccR"}
    (means).

    cache: a folder of finished rows (:class:`nonrigid.evaluation.RowCache`), keyed by ``weights_id`` (default the
    file's SHA-256), the pair file's SHA-256, the seed, the device and the code defaults: a gate run again after a
    stop, or a second candidate gated against the same shipped file, reuses the rows already fitted.
    Raises InputError naming a pair without ground-truth flow."""
    import copy
    import warnings

    from ndp.backend import kept_fit
    from nonrigid.errors import InputError
    from nonrigid import __version__
    from nonrigid.evaluation import RowCache, defaults_digest, row_key
    from nonrigid.pipeline import DEFAULT_CONFIG, Pipeline, pair_run_seed

    cfg = copy.deepcopy(DEFAULT_CONFIG)
    cfg.update(seed=int(seed), device=device)
    cfg["matcher"] = {"name": "diffpcr", "weights": str(weights)}
    cfg["refine"] = {"name": "none"}
    store = RowCache(cache) if cache is not None else None
    ident = weights_id or sha256(weights)
    # a row's key: the weights, the seed and device, the code defaults that decide the fit and the versions (the same
    # for every pair), then the pair file's bytes and its name (the pair's seed derives from the name)
    common = {"weights": ident, "seed": int(seed), "device": str(device), "defaults": defaults_digest(),
              "version": __version__, "torch": torch.__version__} if store is not None else None
    pipe = Pipeline(cfg)
    rows = []
    for path in pairs:
        pair = pipe.load(pair=path)
        if not pair.has_gt:
            raise InputError(path, "no ground-truth flow: the pipeline test needs pairs with ground truth")
        key = row_key(**common, pair=sha256(path), name=pair.name) if store is not None else None
        stored = store.get(key) if store is not None else None
        if stored is not None:
            rows.append({"pair": str(path), **{k: stored[k] for k in ("EPE", "AccR", "kept_fit")}, "reused": True})
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = pipe.run(pair, seed=pair_run_seed(pair.name, int(seed)))
        # no choice recorded and no fallback: the matched fit was kept without a choice (select_against_chamfer off)
        kept = kept_fit(result.diagnostics.get("backend") or {}) or "matched"
        row = {"pair": str(path), "EPE": float(result.metrics["EPE"]), "AccR": float(result.metrics["AccR"]),
               "kept_fit": kept}
        if store is not None:
            store.put({"key": key, "status": "ok", "weights": ident, **row})
        rows.append({**row, "reused": False})
    count = max(1, len(rows))
    return {"pairs": rows, "EPE": sum(r["EPE"] for r in rows) / count, "AccR": sum(r["AccR"] for r in rows) / count}


def validation_score(model: DiffPCR, val_data: str | Path, val_steps: int = 5, val_limit: Optional[int] = None,
                     seed: int = 0, data_cfg=None) -> dict:
    """The export's comparison for one model: ``diffpcr.train.validate`` (IR, NFMR, ...) on the ``val`` split of
    ``val_data`` (or the folder itself), ``val_steps`` reverse steps, ``seed``, the pipeline's default eval
    settings, on the CPU, plus ``score`` = IR + NFMR (%); the pairs are read as ``data_cfg`` (default the model's
    config) caps them. Raises InputError when there are no pairs."""
    from nonrigid.errors import InputError
    from nonrigid.pipeline import EvalConfig

    from .data import FourDMatchPairs, split_root
    from .train import DistInfo, validate

    dataset = FourDMatchPairs(split_root(val_data, "val"), data_cfg or model.cfg, augment=False, seed=seed)
    if len(dataset) == 0:
        raise InputError(val_data, "no validation pairs")
    with torch.no_grad():
        metrics = validate(model.eval(), dataset, val_steps, seed, DistInfo(0, 1, torch.device("cpu"), False),
                           val_limit, EvalConfig())
    return {**metrics, "score": metrics["IR"] + metrics["NFMR"]}


def rank_checkpoints(paths: list, val_data: str | Path, overrides: Optional[list] = None, val_steps: int = 5,
                     val_limit: Optional[int] = None, seed: int = 0) -> list:
    """:func:`validation_score` of each checkpoint with the inference ``overrides`` applied (as
    ``export_if_better`` scores a candidate), best first: [{"path", "sha256", "step", "epoch", "IR", "NFMR",
    "score", ...}]. A cheap first look among a run's kept epochs and their averages before the gate."""
    _check_overrides(overrides)
    rows = []
    for path in paths:
        ckpt = load_checkpoint(path, "cpu")  # read once: its position and its model
        rows.append({"path": str(path), "sha256": sha256(path), "step": ckpt.payload.get("step"),
                     "epoch": ckpt.payload.get("epoch"),
                     **validation_score(_as_shipped(ckpt, overrides or []), val_data, val_steps, val_limit, seed)})
    return sorted(rows, key=lambda r: -r["score"])


def export_if_better(checkpoint: str | Path, out: str | Path, val_data: str | Path, overrides: Optional[list] = None,
                     val_steps: int = 5, val_limit: Optional[int] = None, seed: int = 0, pipeline_count: int = 0,
                     pipeline_extra: Optional[list] = None, pipeline_cache: str | Path | None = None) -> dict:
    """Export ``checkpoint`` to ``out`` only when it validates better than the weights already at ``out``.

    Both are scored now by ``diffpcr.train.validate`` (IR + NFMR, %) on the ``val`` split of ``val_data`` (or the
    folder itself), ``val_steps`` reverse steps, ``seed``, the pipeline's default eval settings. With
    ``pipeline_count`` > 0 or ``pipeline_extra`` files, both are also run through the whole default pipeline on
    :func:`pipeline_pairs` (:func:`pipeline_scores`), and the candidate's mean EPE must not exceed the current
    file's; ``pipeline_cache`` keeps those rows (the candidate's keyed by the checkpoint's SHA-256 and the
    overrides) so that a rerun or another candidate against the same file reuses them. Returns {"written",
    "candidate", "current" (None when ``out`` did not exist), "val_data", "pipeline" (None without that test),
    "provenance" (when written)}.
    """
    from .data import split_root

    _check_overrides(overrides)
    candidate = _as_shipped(checkpoint, overrides or [])
    root = split_root(val_data, "val")

    def score(model: DiffPCR) -> dict:  # both files on the candidate's inputs (its cap and point limit)
        return validation_score(model, val_data, val_steps, val_limit, seed, data_cfg=candidate.cfg)

    pairs = pipeline_pairs(root, pipeline_count, pipeline_extra) if (pipeline_count or pipeline_extra) else []
    cand = score(candidate)
    current = None
    if Path(out).exists():
        current = {**score(_as_shipped(out, [])), "sha256": sha256(out)}
    better = current is None or cand["score"] > current["score"]
    pipeline = None
    if pairs and better and current is not None:  # only a candidate that validates better is worth the fits
        import tempfile

        with tempfile.TemporaryDirectory(prefix="diffpcr-export-") as scratch:
            shipped_as = Path(scratch) / "candidate.pt"
            export_weights(checkpoint, shipped_as, overrides)
            cand_id = f"checkpoint {sha256(checkpoint)} {sorted(overrides or [])}"
            pipeline = {"candidate": pipeline_scores(shipped_as, pairs, seed, cache=pipeline_cache, weights_id=cand_id),
                        "current": pipeline_scores(out, pairs, seed, cache=pipeline_cache)}
        pipeline["passed"] = pipeline["candidate"]["EPE"] <= pipeline["current"]["EPE"]
        better = pipeline["passed"]
    result = {"written": better, "candidate": cand, "current": current, "val_data": str(root), "pipeline": pipeline}
    if result["written"]:
        comparison = {"val_data": str(root), "val_steps": int(val_steps), "val_limit": val_limit, "seed": int(seed),
                      "score": cand["score"], "replaced_score": None if current is None else current["score"],
                      "replaced_sha256": None if current is None else current["sha256"]}
        if pipeline is not None:
            comparison["pipeline"] = {"pairs": [r["pair"] for r in pipeline["candidate"]["pairs"]],
                                      "EPE": pipeline["candidate"]["EPE"], "replaced_EPE": pipeline["current"]["EPE"]}
        result["provenance"] = export_weights(checkpoint, out, overrides, comparison=comparison)
    return result


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffpcr.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint written by `nonrigid train` (last.pt, best.pt)")
    parser.add_argument("out", help="the weights-only file to write")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="inference option to store with the weights, e.g. correspondence.threshold=0.1")
    parser.add_argument("--only-if-better", action="store_true",
                        help="replace OUT only when the checkpoint validates better than it (needs --val-data)")
    parser.add_argument("--val-data", default=None, help="validation pairs of --only-if-better (DIR/val or DIR)")
    parser.add_argument("--val-steps", type=int, default=5, help="reverse steps of that validation (default 5)")
    parser.add_argument("--val-limit", type=int, default=None, help="at most this many validation pairs")
    parser.add_argument("--pipeline-pairs", type=int, default=0, metavar="N",
                        help="--only-if-better also runs the default pipeline on N of the validation pairs with both "
                             "files; the candidate's mean EPE must not be higher (default 0: off)")
    parser.add_argument("--pipeline-extra", action="append", default=[], metavar="PAIR.npz",
                        help="another validation pair (with ground truth) for that pipeline test; repeatable")
    parser.add_argument("--pipeline-cache", default=None, metavar="DIR",
                        help="keep the pipeline test's finished rows here and reuse them (a rerun after a stop, or "
                             "another candidate against the same file, fits only what is missing)")
    args = parser.parse_args(argv)
    from nonrigid.errors import InputError

    try:
        if args.only_if_better:
            if not args.val_data:
                raise InputError("--only-if-better", "needs --val-data: both files are validated on the same pairs")
            result = export_if_better(args.checkpoint, args.out, args.val_data, args.overrides, args.val_steps,
                                      args.val_limit, pipeline_count=args.pipeline_pairs,
                                      pipeline_extra=args.pipeline_extra, pipeline_cache=args.pipeline_cache)
            cur = result["current"]
            line = (f"candidate IR + NFMR {result['candidate']['score']:.1f} vs "
                    + ("no file" if cur is None else f"{cur['score']:.1f} of {args.out}")
                    + f" ({result['candidate']['pairs']} pairs of {result['val_data']})")
            if result["pipeline"] is not None:
                p = result["pipeline"]
                line += (f"; pipeline EPE {p['candidate']['EPE']:.4f} vs {p['current']['EPE']:.4f} m "
                         f"({len(p['candidate']['pairs'])} pairs)")
            if not result["written"]:
                print(f"kept {args.out}: {line}")
                return 0
            provenance = result["provenance"]
            print(f"better: {line}")
        else:
            provenance = export_weights(args.checkpoint, args.out, args.overrides)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    size = Path(args.out).stat().st_size / 1e6
    print(f"wrote {args.out} ({size:.1f} MB, step {provenance.get('step')}, sha256 {sha256(args.out)[:12]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
