"""``bench --only large``: the bundled cactus5 -> cactus13 meshes at their own 5 261 vertices and subdivided to
1.35 M, each run as a user runs it (``nonrigid run --source A --target B --out O`` in a subprocess).

Both meshes share one face list, so subdividing them identically keeps index ground truth: a midpoint
subdivision (``trimesh.remesh.subdivide``) adds one vertex per unique edge, in an order that depends on the faces
alone, and splits every face into four the same way. :func:`subdivide_pair` checks that the two results still
share their faces (so vertex i of one is vertex i of the other) before anything is written. Four subdivisions
take 5 261 vertices to 1 346 306. The meshes go to a scratch folder outside the repository (a temporary folder,
removed afterwards).

Per case: ``wall_s`` (``time.perf_counter`` around the subprocess), ``peak_rss_mb`` (``/usr/bin/time -v``'s
maximum resident set size when that program exists, else ``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``, the
largest child so far: the 5 k case runs first, so each figure is its own), the run's EPE, and how much of the wall
time the stages of ``report.json`` account for (``stage_sum_s / wall_s``, ``total_s / wall_s``). Then the issue's
criteria: the large EPE within 1.2x of the 5 k one, its wall time at most 3x, peak RSS under 4 GB, and the
report's stages within 10 % of the wall time.

The runs use the configuration ``bench`` was given (``--matcher``, ``--set`` ...), written to a YAML file and
passed with ``--config``. ``--repeats R`` runs each case with the seeds ``seed .. seed + R - 1`` (the matcher's
and NDP's random subsets follow the seed, and the EPE varies with it more than between the two sizes): EPE and
wall time are the medians over them, RSS the largest; ``EPE_per_seed`` lists each.
"""

from __future__ import annotations

import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .options import kept_fit, repeat_seeds, weights_override

__all__ = ["bench_large", "subdivide_pair", "write_case", "measure_run", "run_command", "SUBDIVISIONS"]

SUBDIVISIONS = 4
"""Midpoint subdivisions of the 5 261-vertex meshes: 4 give 1 346 306 vertices (about 4x per step)."""
SOURCE, TARGET = "cactus5.ply", "cactus13.ply"
EPE_RATIO_MAX, WALL_RATIO_MAX, RSS_MAX_GB, COVERAGE_TOLERANCE = 1.2, 3.0, 4.0, 0.10


def subdivide_pair(src_vertices: np.ndarray, tgt_vertices: np.ndarray, faces: np.ndarray,
                   levels: int = SUBDIVISIONS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source vertices, target vertices, faces) after ``levels`` midpoint subdivisions of both meshes.

    Raises ValueError when the two subdivided meshes do not share their faces (their vertex orders differ).
    """
    from trimesh.remesh import subdivide

    va, fa = np.asarray(src_vertices, dtype=np.float64), np.asarray(faces)
    vb, fb = np.asarray(tgt_vertices, dtype=np.float64), np.asarray(faces)
    if va.shape != vb.shape:
        raise ValueError(f"the meshes differ in vertex count: {va.shape} and {vb.shape}")
    for _ in range(levels):
        va, fa = subdivide(va, fa)
        vb, fb = subdivide(vb, fb)
        if not np.array_equal(fa, fb) or va.shape != vb.shape:
            raise ValueError("the subdivided meshes no longer share their faces: vertex i of one is not vertex i "
                             "of the other")
    return va, vb, fa


def write_case(folder: Path, testdata: Path, levels: int) -> tuple[Path, Path, int]:
    """Write cactus5/cactus13 after ``levels`` subdivisions (0: copies) into ``folder``: (source, target, vertices)."""
    import trimesh

    cactus = Path(testdata) / "cactus"
    a = trimesh.load(cactus / SOURCE, process=False)
    b = trimesh.load(cactus / TARGET, process=False)
    if not np.array_equal(a.faces, b.faces):
        raise ValueError(f"{SOURCE} and {TARGET} do not share their faces")
    folder.mkdir(parents=True, exist_ok=True)
    src, tgt = folder / f"cactus5_sub{levels}.ply", folder / f"cactus13_sub{levels}.ply"
    va, vb, faces = subdivide_pair(a.vertices, b.vertices, a.faces, levels)
    for path, verts in ((src, va), (tgt, vb)):
        trimesh.Trimesh(verts, faces, process=False).export(path)
    return src, tgt, int(len(va))


def run_command(source: Path, target: Path, out: Path, config: Path | None) -> list[str]:
    """``nonrigid run --source A --target B --out O [--config C] --quiet`` (the console script beside Python, else
    ``python -m nonrigid``)."""
    script = Path(sys.executable).with_name("nonrigid")
    prefix = [str(script)] if script.is_file() else [sys.executable, "-m", "nonrigid"]
    cmd = prefix + ["run", "--source", str(source), "--target", str(target), "--out", str(out), "--quiet"]
    if config is not None:
        cmd += ["--config", str(config)]
    return cmd


def measure_run(cmd: list[str], out: Path) -> dict:
    """Run ``cmd`` (a ``nonrigid run`` writing into ``out``): wall time, peak RSS and the report's figures."""
    import json
    import resource

    gnu_time = shutil.which("time", path="/usr/bin:/bin")
    full = [gnu_time, "-v"] + cmd if gnu_time else cmd
    t0 = time.perf_counter()
    proc = subprocess.run(full, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    found = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr) if gnu_time else None
    if found:
        rss_mb, rss_how = int(found.group(1)) / 1024, "/usr/bin/time -v"
    else:  # kilobytes on Linux
        rss_mb, rss_how = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, "getrusage(RUSAGE_CHILDREN)"
    report = json.loads((out / "report.json").read_text())
    timings = report["timings_s"]
    stages = {k: v for k, v in timings.items() if k not in ("total", "unaccounted")}
    stage_sum = float(sum(stages.values()))
    metrics = report.get("metrics") or {}
    diagnostics = report["diagnostics"]
    quality = diagnostics.get("mesh_quality") or {}
    refine = diagnostics.get("refine") or {}
    return {"wall_s": wall, "peak_rss_mb": rss_mb, "rss_measured_with": rss_how, "EPE": metrics.get("EPE"),
            "num_points": diagnostics["num_src_points"], "timings_s": timings, "stage_sum_s": stage_sum,
            "stage_sum_over_wall": stage_sum / wall, "total_over_wall": (timings.get("total") or 0.0) / wall,
            "mesh_quality": {key: quality.get(key) for key in ("flipped_faces", "folded_faces", "num_faces")},
            "refine": {"name": refine.get("name"), "proxy": refine.get("proxy")}, "fit": kept_fit(report)}


def _case(runs: list[dict], seeds: list[int], source: Path, target: Path) -> dict:
    middle = sorted(runs, key=lambda r: r["wall_s"])[(len(runs) - 1) // 2]  # its timings are shown
    epes = [r["EPE"] for r in runs]
    return {**middle, "wall_s": statistics.median(r["wall_s"] for r in runs),
            "EPE": statistics.median(epes) if None not in epes else None, "EPE_per_seed": dict(zip(seeds, epes)),
            "fit_per_seed": dict(zip(seeds, (r.get("fit") for r in runs))),
            "peak_rss_mb": max(r["peak_rss_mb"] for r in runs), "seeds": seeds,
            "inputs": {"source": source.name, "target": target.name}}


def bench_large(config: dict, repeats: int, testdata: Path, quiet: bool, options: dict | None = None) -> dict:
    """The 5 k and 1.35 M cactus cases and the issue's criteria (see the module docstring)."""
    import yaml

    testdata = Path(testdata)
    if not (testdata / "cactus" / SOURCE).is_file():
        return {"skipped": f"{testdata / 'cactus' / SOURCE} not found"}
    seeds = repeat_seeds(config, repeats)
    weights = weights_override(options)
    if weights is not None:  # a candidate checked before it replaces the shipped file
        config = {**config, "matcher": {**(config.get("matcher") or {}), "weights": weights}}
    scratch = Path(tempfile.mkdtemp(prefix="nonrigid-large-"))
    try:
        for seed in seeds:
            (scratch / f"config_seed{seed}.yaml").write_text(yaml.safe_dump({**config, "seed": seed}, sort_keys=False))
        cases: dict = {}
        commands: dict = {}
        for name, levels in (("5k", 0), ("1.35M", SUBDIVISIONS)):
            source, target, num = write_case(scratch / name, testdata, levels)
            runs = []
            for seed in seeds:
                out = scratch / name / f"out_seed{seed}"
                cmd = run_command(source, target, out, scratch / f"config_seed{seed}.yaml")
                if not quiet:
                    print(f"large: {name} ({num} vertices), seed {seed}", file=sys.stderr, flush=True)
                runs.append(measure_run(cmd, out))
                shutil.rmtree(out, ignore_errors=True)
            cases[name] = _case(runs, seeds, source, target)
            commands[name] = " ".join(run_command(Path(f"<scratch>/{source.name}"), Path(f"<scratch>/{target.name}"),
                                                  Path("<scratch>/out"), Path("<scratch>/config_seedS.yaml")))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    small, large = cases["5k"], cases["1.35M"]
    epe_ratio = large["EPE"] / small["EPE"] if small["EPE"] and large["EPE"] is not None else None
    wall_ratio = large["wall_s"] / small["wall_s"]
    rss_gb = max(large["peak_rss_mb"], small["peak_rss_mb"]) / 1024
    coverage = {name: case["stage_sum_over_wall"] for name, case in cases.items()}
    return {
        "cases": cases,
        "epe_ratio": epe_ratio,
        "wall_ratio": wall_ratio,
        "peak_rss_gb": rss_gb,
        "stage_sum_over_wall": coverage,
        "criteria": {
            f"epe_ratio <= {EPE_RATIO_MAX}": epe_ratio is not None and epe_ratio <= EPE_RATIO_MAX,
            f"wall_ratio <= {WALL_RATIO_MAX}": wall_ratio <= WALL_RATIO_MAX,
            f"peak_rss_gb < {RSS_MAX_GB}": rss_gb < RSS_MAX_GB,
            f"stage sum within {COVERAGE_TOLERANCE:.0%} of wall": all(abs(c - 1) <= COVERAGE_TOLERANCE
                                                                     for c in coverage.values()),
        },
        "commands": commands,
        "subdivision": f"{SUBDIVISIONS} x trimesh.remesh.subdivide (midpoint) of {SOURCE} and {TARGET}",
        "cpu_threads": os.cpu_count(),
        "weights": weights or "shipped",
    }


bench_large.on_request = True
