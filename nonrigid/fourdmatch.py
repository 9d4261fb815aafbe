"""The 4DMatch folder layout, pair discovery and the 4DMatch-F near-rigid filter.

Layout (docs/DATA.md §D1): ``<root>/split/{train, val, 4DMatch, 4DLoMatch}/<seq>/cam1_XXXX_cam2_YYYY.npz``
(NDP's filtered download: ``4DMatch-F``, ``4DLoMatch-F``). A split is its folder; pair order is
the sorted relative path, never the filesystem's order.

4DMatch-F (docs/NDP.md §N7): the statistic, threshold and pair counts NDP used are unknown. The filter
here fits the best rigid motion (Kabsch) to the ground-truth motion s → R(s + s2t_flow) + t and
keeps a pair when a statistic of the residuals is at least ``threshold``; an explicit manifest of
pair names (e.g. generated from the released -F folders) overrides it.
"""

from __future__ import annotations

import glob
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from .errors import InputError
from .io import load_4dmatch_npz
from .ops.procrustes import weighted_procrustes

__all__ = [
    "PairRef",
    "find_pairs",
    "read_manifest",
    "manifest_hash",
    "FilterConfig",
    "rigid_residuals",
    "residual_statistic",
    "filter_pairs",
    "first_kept",
]


@dataclass(frozen=True)
class PairRef:
    """path: the .npz file; name: its path relative to the data root, with '/' separators."""

    path: Path
    name: str


def find_pairs(data: str | os.PathLike) -> list[PairRef]:
    """Every 4DMatch-format pair under ``data``: a folder (searched recursively), a glob, or one file.

    Sorted by name. Raises InputError when nothing is found.
    """
    text = os.fspath(data)
    path = Path(text)
    if any(ch in text for ch in "*?["):
        root = _glob_root(text)
        files = [Path(p) for p in glob.glob(text, recursive=True) if p.endswith(".npz")]
    elif path.is_dir():
        root = path
        files = list(path.rglob("*.npz"))
    elif path.is_file():
        if path.suffix.lower() != ".npz":
            raise InputError(path, "expected a 4DMatch .npz pair, a folder of them, or a glob")
        root = path.parent
        files = [path]
    else:
        raise InputError(path, "no such file or folder")
    refs = sorted(
        (PairRef(f, f.relative_to(root).as_posix() if f.is_relative_to(root) else f.name) for f in files
         if not f.name.startswith(".")),
        key=lambda r: r.name,
    )
    if not refs:
        raise InputError(path, "contains no 4DMatch .npz pairs")
    return refs


def _glob_root(pattern: str) -> Path:
    """The folder part of a glob before its first wildcard: names are relative to it."""
    parts = Path(pattern).parts
    fixed = []
    for part in parts:
        if any(ch in part for ch in "*?["):
            break
        fixed.append(part)
    return Path(*fixed) if fixed else Path(".")


def read_manifest(path: str | os.PathLike) -> list[str]:
    """Pair names, one per line (``#`` comments and blank lines ignored)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "manifest not found")
    names = [line.split("#", 1)[0].strip() for line in path.read_text().splitlines()]
    names = [n for n in names if n]
    if not names:
        raise InputError(path, "manifest lists no pairs")
    return names


def manifest_hash(names: Iterable[str]) -> str:
    """sha256 (first 16 hex digits) of the sorted names, recorded with results."""
    return hashlib.sha256("\n".join(sorted(names)).encode()).hexdigest()[:16]


def select_by_manifest(refs: list[PairRef], names: list[str], manifest_path: str | os.PathLike) -> list[PairRef]:
    """The pairs whose name matches a manifest entry (exactly, or as a suffix ``<seq>/<pair>.npz``)."""
    wanted = set(names)

    def listed(name: str) -> bool:
        parts = name.split("/")
        return any("/".join(parts[i:]) in wanted for i in range(len(parts)))

    kept = [r for r in refs if listed(r.name)]
    if not kept:
        raise InputError(manifest_path, f"none of its {len(names)} pair names is in the data folder")
    return kept


@dataclass
class FilterConfig:
    stat: str = "mean"
    """Statistic of the per-point rigid-fit residuals: mean, median or p90."""
    threshold: float = 0.01
    """Keep a pair when stat ≥ threshold (metres). Our choice, NOT claimed to reproduce NDP's
    4DMatch-F: calibrate it against the released manifest when you have it."""


def rigid_residuals(src: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
    """(N,) residuals ‖R* s_i + t* − y_i‖ of the best rigid fit (R*, t*) of src (N, 3) → moved (N, 3)."""
    fit = weighted_procrustes(src.double(), moved.double())
    return ((src.double() @ fit.rot.T + fit.trans) - moved.double()).norm(dim=1)


def residual_statistic(residuals: torch.Tensor, stat: str) -> float:
    if stat == "mean":
        return float(residuals.mean())
    if stat == "median":
        return float(residuals.median())
    if stat == "p90":
        return float(torch.quantile(residuals, 0.9))
    raise InputError("--stat", f"unknown statistic {stat!r}; expected mean, median or p90")


def filter_pairs(refs: list[PairRef], cfg: FilterConfig, progress: bool = True) -> list[dict]:
    """One row per pair: name, residual statistic, kept flag (or an error string)."""
    from tqdm import tqdm

    rows = []
    for ref in tqdm(refs, desc="filter", disable=not progress, unit="pair"):
        try:
            pair = load_4dmatch_npz(ref.path, max_points=None, name=ref.name)
            if not pair.has_gt:
                raise InputError(ref.path, "has no ground-truth flow: the rigid-fit residual is undefined")
        except InputError as exc:
            rows.append({"pair": ref.name, "error": str(exc), "kept": False})
            continue
        moved = pair.gt_warp(pair.src, pair.gt_s2t_flow)
        value = residual_statistic(rigid_residuals(pair.src, moved), cfg.stat)
        rows.append({"pair": ref.name, "residual": value, "kept": bool(value >= cfg.threshold)})
    return rows


def first_kept(refs: list[PairRef], count: int, cfg: FilterConfig) -> tuple[list[PairRef], dict]:
    """The first ``count`` pairs of ``refs`` (in order) that the filter keeps, reading only as many as needed.

    Returns (kept refs, {"examined", "dropped", "unreadable"} counts of the pairs read).
    """
    kept, counts = [], {"examined": 0, "dropped": 0, "unreadable": 0}
    for ref in refs:
        if len(kept) >= count:
            break
        row = filter_pairs([ref], cfg, progress=False)[0]
        counts["examined"] += 1
        if row.get("error"):
            counts["unreadable"] += 1
        elif row["kept"]:
            kept.append(ref)
        else:
            counts["dropped"] += 1
    return kept, counts


def confusion(rows: list[dict], manifest_names: list[str]) -> dict:
    """Agreement of the residual filter with an explicit manifest: kept/dropped confusion counts."""
    listed = set(manifest_names)

    def in_manifest(name: str) -> bool:
        parts = name.split("/")
        return any("/".join(parts[i:]) in listed for i in range(len(parts)))

    counts = {"kept_both": 0, "kept_filter_only": 0, "kept_manifest_only": 0, "dropped_both": 0}
    for row in rows:
        a, b = row["kept"], in_manifest(row["pair"])
        key = "kept_both" if a and b else "kept_filter_only" if a else "kept_manifest_only" if b else "dropped_both"
        counts[key] += 1
    return counts


def summarize_residuals(rows: list[dict]) -> dict:
    values = np.array([r["residual"] for r in rows if "residual" in r], dtype=float)
    if not len(values):
        return {}
    return {"min": float(values.min()), "median": float(np.median(values)), "max": float(values.max())}
