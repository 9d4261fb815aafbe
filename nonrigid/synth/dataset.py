"""A synthetic 4DMatch-format dataset: shapes, splits by shape, parallel pair generation, manifest.

Layout: ``DIR/<split>/<shape>/cam1_XXXX_cam2_YYYY.npz`` plus ``DIR/MANIFEST.json``, so a loader
that globs ``DIR/<split>/*/*.npz`` (sorted), as the 4DMatch loaders do, reads it unchanged.

Determinism: every shape is built from ``SeedSequence([seed, 0, shape_index])`` and every pair
from ``SeedSequence([seed, 1, pair_index])``, so the output does not depend on the number of
workers or on the order in which they finish.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import warnings
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import InputError
from ..fsutil import to_plain
from .pair import SynthFailure, make_pair, rigid_fit_residual
from .presets import SynthConfig, get_preset
from .render import require_open3d
from .shapes import CREATURE_KINDS, Shape, bundled_mesh_paths, expand_mesh_inputs, load_mesh_shape, make_creature

__all__ = ["SPLITS", "ShapeSpec", "plan_shapes", "assign_splits", "build_shape", "generate", "MANIFEST_NAME"]

SPLITS = ("train", "val", "test")
MANIFEST_NAME = "MANIFEST.json"
MANIFEST_FORMAT = "nonrigid-synth/1"


@dataclass(frozen=True)
class ShapeSpec:
    """How to rebuild one shape in any process.

    Fields:
        name: folder name and split identity.
        index: position in the shape list (seeds the shape's randomness).
        seed: the dataset seed.
        creature: creature kind for procedural shapes, else "".
        path: mesh file for file shapes, else "".
        split: train / val / test.
    """

    name: str
    index: int
    seed: int
    creature: str = ""
    path: str = ""
    split: str = ""

    @property
    def source(self) -> str:
        return f"procedural:{self.creature}" if self.creature else self.path


def _shape_rng(spec: ShapeSpec) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([spec.seed, 0, spec.index]))


def _pair_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 1, index]))


@lru_cache(maxsize=8)
def _cached_shape(spec: ShapeSpec, resolution: int, extent_range: tuple) -> Shape:
    rng = _shape_rng(spec)
    if spec.creature:
        return make_creature(rng, spec.creature, name=spec.name, resolution=resolution, extent_range=extent_range)
    return load_mesh_shape(spec.path, rng, name=spec.name, extent_range=extent_range)


def build_shape(spec: ShapeSpec, config: SynthConfig = SynthConfig()) -> Shape:
    """The shape ``spec`` describes (cached per process: pairs of one shape share it)."""
    return _cached_shape(replace(spec, split=""), config.resolution, tuple(config.extent_range))


def plan_shapes(
    n: int,
    seed: int,
    meshes=None,
    *,
    procedural: Optional[bool] = None,
    bundled: Optional[bool] = None,
    pairs_per_shape: int = 8,
) -> list[ShapeSpec]:
    """The shape list (split not yet assigned).

    Without ``meshes``: ``max(3, ceil(n / pairs_per_shape))`` procedural creatures (kinds in
    turn) plus the meshes bundled with pyvista. With ``meshes`` (folder, glob, file or list):
    those files, plus procedural creatures or bundled meshes only when asked.
    """
    if procedural is None:
        procedural = meshes is None
    if bundled is None:
        bundled = meshes is None
    specs: list[ShapeSpec] = []
    if procedural:
        for k in range(max(3, math.ceil(n / pairs_per_shape))):
            kind = CREATURE_KINDS[k % len(CREATURE_KINDS)]
            specs.append(ShapeSpec(name=f"{kind}_{k:04d}", index=len(specs), seed=seed, creature=kind))
    if bundled:
        for name, path in bundled_mesh_paths().items():
            specs.append(ShapeSpec(name=name, index=len(specs), seed=seed, path=str(path)))
    if meshes is not None:
        taken = {s.name for s in specs}
        for path in expand_mesh_inputs(meshes):
            name = _safe_name(path.stem)
            base, k = name, 1
            while name in taken:
                name, k = f"{base}_{k}", k + 1
            taken.add(name)
            specs.append(ShapeSpec(name=name, index=len(specs), seed=seed, path=str(path)))
    if not specs:
        raise InputError("--meshes", "no shapes to render (no procedural creatures, bundled meshes or mesh files)")
    return specs


def _safe_name(stem: str) -> str:
    cleaned = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem).strip("._")
    return cleaned or "mesh"


def assign_splits(specs: Sequence[ShapeSpec], splits: Sequence[float], seed: int) -> list[ShapeSpec]:
    """Give every shape exactly one split, in proportion to ``splits`` (train, val, test).

    The shapes are shuffled (seeded) and cut; with at least three shapes every split whose share
    is positive gets at least one shape, so validation and test shapes are never seen in training.
    """
    shares = np.asarray(splits, dtype=np.float64)
    count = len(specs)
    wanted = shares * count
    sizes = np.floor(wanted).astype(int)
    for k in np.argsort(-(wanted - sizes))[: count - sizes.sum()]:
        sizes[k] += 1
    if count >= 3:
        for k in (1, 2):
            if shares[k] > 0 and sizes[k] == 0:
                sizes[k] = 1
                sizes[int(np.argmax(sizes))] -= 1
    order = np.random.default_rng(np.random.SeedSequence([seed, 2])).permutation(count)
    labels = np.repeat(np.array(SPLITS), sizes)
    out = list(specs)
    for position, shape_idx in enumerate(order):
        out[shape_idx] = replace(out[shape_idx], split=str(labels[position]))
    return out


@dataclass(frozen=True)
class _Task:
    index: int
    spec: ShapeSpec
    rel_path: str
    out: str
    preset: str
    seed: int
    config: SynthConfig


def _run_task(task: _Task) -> dict:
    """Make and write one pair; returns its manifest row (or a row with ``error``)."""
    from ..io import save_4dmatch_npz

    row = {"index": task.index, "path": task.rel_path, "split": task.spec.split, "shape": task.spec.name}
    try:
        shape = build_shape(task.spec, task.config)
        pair, _ = make_pair(shape, get_preset(task.preset), task.config, _pair_rng(task.seed, task.index))
    except SynthFailure as exc:
        row["error"] = str(exc)
        return row
    warped = pair.warped_source()
    save_4dmatch_npz(
        Path(task.out) / task.rel_path, **pair.npz_arrays(), family=np.asarray(pair.meta["family"]),
        shape=np.asarray(task.spec.name),
    )
    row.update(
        family=pair.meta["family"],
        overlap=round(pair.overlap, 6),
        mean_flow_norm=round(float(np.linalg.norm(pair.s2t_flow, axis=1).mean()), 6),
        rigid_residual=round(rigid_fit_residual(pair.s_pc, warped), 6),
        num_src_points=int(len(pair.s_pc)),
        num_tgt_points=int(len(pair.t_pc)),
        num_correspondences=int(len(pair.correspondences)),
        attempts=int(pair.meta["attempts"]),
    )
    return row


@contextlib.contextmanager
def _single_threaded_children():
    """Worker processes inherit one BLAS/OpenMP thread each (they are the parallelism)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    for k in keys:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _previous_manifest(out: Path) -> Optional[dict]:
    """The manifest a previous run wrote into ``out`` (None: none, unreadable or of another format)."""
    manifest = out / MANIFEST_NAME
    if not manifest.is_file():
        return None
    try:
        old = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return None
    return old if isinstance(old, dict) and old.get("format") == MANIFEST_FORMAT else None


def _same_plan(old: dict, header: dict, specs: Sequence[ShapeSpec]) -> bool:
    """Whether ``old`` (a previous manifest) planned the same dataset as this run: same preset, seed, n and
    settings, and every shape it used planned into the same split from the same source."""
    if any(old.get(key) != header[key] for key in ("preset", "seed", "n", "config")):
        return False
    planned = {s.name: (s.split, s.source) for s in specs}
    return all(planned.get(row.get("name")) == (row.get("split"), row.get("source")) for row in old.get("shapes", []))


def _remove_rows(out: Path, rows: Sequence[dict]) -> None:
    """Delete the pair files ``rows`` (manifest rows) name under ``out`` (and nothing else)."""
    for row in rows:
        path = out / str(row.get("path", ""))
        if path.suffix == ".npz" and path.is_file() and out.resolve() in path.resolve().parents:
            path.unlink()


def _previous_rows(out: Path, header: dict, specs: Sequence[ShapeSpec],
                   only_splits: Optional[Sequence[str]]) -> tuple[list[dict], Optional[list[str]]]:
    """Clear what a previous run wrote into ``out`` before this one writes: (the previous manifest rows this run keeps,
    the splits the merged manifest then holds: None for all).

    A run of every split, or of a different dataset (another preset, seed, n, settings or shape plan), removes every
    pair file the previous manifest lists, so that a smaller rerun leaves no stale pairs behind. A run of some splits
    (``only_splits``) of the same dataset replaces only those splits' files and keeps the others' files and rows: a
    ``--only-split train`` after ``--only-split val --only-split test`` adds the training pairs beside the evaluation
    pairs instead of deleting them.
    """
    previous = _previous_manifest(out)
    if previous is None:
        return [], None if only_splits is None else sorted(only_splits)
    old_rows = list(previous.get("pairs", [])) + list(previous.get("failed", []))
    if only_splits is None or not _same_plan(previous, header, specs):
        _remove_rows(out, old_rows)
        return [], None if only_splits is None else sorted(only_splits)
    writing = set(only_splits)
    _remove_rows(out, [r for r in old_rows if r.get("split") in writing])
    kept = [r for r in old_rows if r.get("split") not in writing]
    held = set(previous.get("only_splits") or SPLITS) | writing
    return kept, None if held >= set(SPLITS) else sorted(held)


def generate(
    out: str | os.PathLike,
    n: int,
    preset: str = "4dmatch",
    seed: int = 0,
    meshes=None,
    workers: int = 2,
    splits: Sequence[float] = (0.8, 0.1, 0.1),
    noise: float = 0.0,
    missing: float = 0.0,
    progress: bool = True,
    *,
    config: Optional[SynthConfig] = None,
    procedural: Optional[bool] = None,
    bundled: Optional[bool] = None,
    only_splits: Optional[Sequence[str]] = None,
) -> list[dict]:
    """Generate ``n`` synthetic 4DMatch-format pairs under ``out``; returns the manifest rows.

    Args:
        out: output folder (created). Pair files a previous run listed in its MANIFEST.json
            are removed first, so a smaller rerun leaves no stale pairs behind; with ``only_splits`` and the same
            dataset (preset, seed, n, settings) only those splits' files are replaced and the manifest keeps the
            others' rows (:func:`_previous_rows`).
        n: number of pairs (>= 1).
        preset: ``4dmatch`` (overlap 45-92 %) or ``4dlomatch`` (15-45 %).
        seed: dataset seed; the same seed gives identical files for any ``workers``.
        meshes: mesh files (folder, glob, file or list); None = procedural creatures + bundled meshes.
        workers: processes (spawn); <= 1 runs in this process.
        splits: shares of shapes (not pairs) in train / val / test.
        noise: depth noise sigma in metres; missing: share of pixels dropped (blobs).
        progress: show a tqdm bar.
        config: every other setting (:class:`SynthConfig`); ``noise``/``missing`` override it.
        procedural, bundled: include procedural creatures / pyvista's meshes (default: only
            without ``meshes``).
        only_splits: write only the pairs of these splits (e.g. ``("val", "test")``); each file is
            byte-for-byte the one a full run writes (shapes, splits and per-pair seeds are planned
            over all ``n`` pairs first), so evaluation data needs no training split on disk.

    Raises:
        InputError: bad arguments or unreadable meshes.
    """
    if int(n) != n or n < 1:
        raise InputError("--n", f"must be a positive integer, got {n}")
    n = int(n)
    try:
        preset_obj = get_preset(preset)
    except InputError as exc:  # "synth: preset: unknown preset ..." named again as the option
        raise InputError("--preset", exc.message.removeprefix("preset: ")) from None
    except ValueError as exc:
        raise InputError("--preset", str(exc)) from None
    if len(splits) != 3 or min(splits) < 0 or abs(sum(splits) - 1.0) > 1e-6:
        raise InputError("--splits", f"need three non-negative shares summing to 1, got {tuple(splits)}")
    if noise < 0:
        raise InputError("--noise", f"must be >= 0 metres, got {noise}")
    if not 0 <= missing < 1:
        raise InputError("--missing", f"must be in [0, 1), got {missing}")
    if only_splits is not None:
        unknown = sorted(set(only_splits) - set(SPLITS))
        if unknown or not only_splits:
            raise InputError("--only-split", f"expected some of {', '.join(SPLITS)}, got {', '.join(unknown) or 'none'}")
    workers = max(1, int(workers))
    config = replace(config or SynthConfig(), noise=float(noise), missing=float(missing))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    require_open3d()  # here, not in a worker process, so that a missing system library is one clear line

    specs = assign_splits(
        plan_shapes(n, seed, meshes, procedural=procedural, bundled=bundled, pairs_per_shape=config.pairs_per_shape),
        splits, seed,
    )
    for spec in specs:  # fail early and clearly on a bad mesh file
        if spec.path and not spec.creature:
            build_shape(spec, config)
    counts = [0] * len(specs)
    tasks = []
    for index in range(n):
        shape_idx = index * len(specs) // n if n >= len(specs) else index
        spec = specs[shape_idx]
        k = counts[shape_idx]
        counts[shape_idx] += 1
        rel = f"{spec.split}/{spec.name}/cam1_{2 * k:04d}_cam2_{2 * k + 1:04d}.npz"
        if only_splits is None or spec.split in only_splits:
            tasks.append(_Task(index, spec, rel, str(out), preset_obj.name, int(seed), config))

    out.mkdir(parents=True, exist_ok=True)
    header = {"preset": preset_obj.name, "seed": int(seed), "n": n, "config": to_plain(config)}
    kept, written = _previous_rows(out, header, specs, only_splits)
    rows = _run_all(tasks, workers, progress)
    failed_now = [r for r in rows if "error" in r]
    if failed_now:
        warnings.warn(f"{len(failed_now)} of {len(tasks)} pairs found no camera pose in the overlap range and were "
                      "skipped")
    rows = sorted(kept + rows, key=lambda r: r["index"])
    failed = [r for r in rows if "error" in r]
    done = [r for r in rows if "error" not in r]
    used = {r["shape"] for r in rows}
    manifest = {
        "format": MANIFEST_FORMAT,
        "preset": preset_obj.name,
        "overlap_range": list(preset_obj.overlap),
        "seed": int(seed),
        "n": n,
        "only_splits": written,
        "splits": {name: [s.name for s in specs if s.split == name and s.name in used] for name in SPLITS},
        "shapes": [{"name": s.name, "split": s.split, "source": s.source} for s in specs if s.name in used],
        "config": header["config"],
        "pairs": done,
        "failed": failed,
    }
    from ..fsutil import write_json

    write_json(out / MANIFEST_NAME, manifest)
    return done


def _run_all(tasks: list, workers: int, progress: bool) -> list[dict]:
    from tqdm import tqdm

    rows = []
    with tqdm(total=len(tasks), desc="synth", unit="pair", disable=not progress) as bar:
        if workers <= 1 or len(tasks) == 1:
            for task in tasks:
                rows.append(_run_task(task))
                bar.update(1)
            return rows
        import multiprocessing as mp

        threaded = [replace(t, config=replace(t.config, nthreads=1)) for t in tasks]
        with _single_threaded_children():
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(tasks))) as pool:
                for row in pool.imap_unordered(_run_task, threaded, chunksize=1):
                    rows.append(row)
                    bar.update(1)
    return rows
