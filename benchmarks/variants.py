"""``nonrigid bench --only variants``: the same pair in other units and poses gives the same result.

The real cactus5 → cactus13 meshes (index ground truth) as shipped (metres), in millimetres and in
centimetres (both meshes scaled), and with the target turned 90° and 180° about three axes (x, y and
an oblique one) and shifted by half the source's largest side. Each variant is written to a scratch
folder (``--cache``, default out/variants_cache) and registered by ``nonrigid run`` with the default
pipeline, exactly as a user would; EPE is in metres (the pipeline reports metrics in metres whatever
the file units). The checks are the users'-scans issue's: units within 1.1x and poses within 1.5x of
the metre EPE. ``--repeats R`` runs every variant with the seeds ``seed .. seed + R - 1`` and compares the medians
(one run moves by tens of percent with the seed and with the input's last bits, as the mm and cm files show).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .options import kept_fit, repeat_seeds, weights_override

__all__ = ["VARIANTS", "bench_variants", "write_variant"]

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "oblique": (1.0, 2.0, 3.0)}
VARIANTS = (("metres", 1.0, None, 0), ("millimetres", 1000.0, None, 0), ("centimetres", 100.0, None, 0),
            *((f"{deg} deg about {name}", 1.0, name, deg) for deg in (90, 180) for name in AXES))
"""(label, unit factor applied to both meshes, rotation axis of the target or None, angle in degrees)."""
LIMITS = {"units": 1.1, "pose": 1.5}


def _rotation(axis, degrees: float) -> np.ndarray:
    from nonrigid.ops.se3 import axis_angle_to_matrix

    a = np.asarray(axis, dtype=np.float64)
    return axis_angle_to_matrix(a / np.linalg.norm(a) * math.radians(degrees))


def write_variant(src_path: Path, tgt_path: Path, folder: Path, factor: float, axis: Optional[str],
                  degrees: float) -> tuple[Path, Path]:
    """Write the variant's two meshes into ``folder`` (vertex order and faces kept)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    src = trimesh.load(src_path, process=False)
    tgt = trimesh.load(tgt_path, process=False)
    side = float(np.ptp(np.asarray(src.vertices), axis=0).max())
    sv = np.asarray(src.vertices, dtype=np.float64) * factor
    tv = np.asarray(tgt.vertices, dtype=np.float64)
    if axis is not None:
        centre = tv.mean(0)
        tv = (tv - centre) @ _rotation(AXES[axis], degrees).T + centre + 0.5 * side * np.array([1.0, 0.0, 0.0])
    tv = tv * factor
    out = []
    for mesh, verts, name in ((src, sv, "source.ply"), (tgt, tv, "target.ply")):
        trimesh.Trimesh(vertices=verts, faces=np.asarray(mesh.faces), process=False).export(folder / name)
        out.append(folder / name)
    return out[0], out[1]


def bench_variants(config: dict, repeats: int, testdata: Path, quiet: bool, options: Optional[dict] = None) -> dict:
    """Run every variant (module docstring); returns EPE per variant, ratios and the checks."""
    import subprocess
    import sys

    options = dict(options or {})
    cactus = Path(testdata) / "cactus"
    if not (cactus / "cactus5.ply").is_file():
        return {"skipped": f"no {cactus}/cactus5.ply"}
    cache = Path(options.get("cache") or "out/variants_cache")
    weights = weights_override(options)
    seeds = repeat_seeds(config, repeats)
    rows = {}
    for label, factor, axis, degrees in VARIANTS:
        folder = cache / label.replace(" ", "_")
        src, tgt = write_variant(cactus / "cactus5.ply", cactus / "cactus13.ply", folder, factor, axis, degrees)
        runs = []
        for seed in seeds:
            cmd = [sys.executable, "-m", "nonrigid", "run", "--source", str(src), "--target", str(tgt),
                   "--out", str(folder / "run"), "--no-preview", "--quiet", "--seed", str(seed)]
            if weights is not None:  # a candidate checked before it replaces the shipped file
                cmd += ["--set", f"matcher.weights={weights}"]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            if proc.returncode != 0:
                runs.append({"error": (proc.stderr.strip().splitlines() or ["?"])[-1], "seconds": seconds})
                break
            report = json.loads((folder / "run" / "report.json").read_text())
            rigid = report["diagnostics"].get("rigid_init", {})
            runs.append({"EPE": report["metrics"]["EPE"], "AccR": report["metrics"]["AccR"], "seconds": seconds,
                         "units": report["diagnostics"].get("normalize", {}).get("units"),
                         "rigid_init": rigid.get("chosen"), "rigid_angle_deg": rigid.get("angle_deg"),
                         "fit": kept_fit(report)})
            if not quiet:
                print(f"variants: {label}, seed {seed}: EPE {runs[-1]['EPE'] * 1000:.1f} mm ({seconds:.0f} s, units "
                      f"{runs[-1]['units']}, rigid init {runs[-1]['rigid_init']}, fit {runs[-1]['fit']})", flush=True)
        failed = [r for r in runs if "error" in r]
        if failed:
            rows[label] = failed[0]
            continue
        rows[label] = {**runs[0], "EPE": statistics.median(r["EPE"] for r in runs),
                       "AccR": statistics.median(r["AccR"] for r in runs),
                       "seconds": statistics.median(r["seconds"] for r in runs),
                       "EPE_per_seed": dict(zip(seeds, (r["EPE"] for r in runs))),
                       "rigid_init_per_seed": dict(zip(seeds, (r["rigid_init"] for r in runs))),
                       "fit_per_seed": dict(zip(seeds, (r["fit"] for r in runs)))}
    base = rows.get("metres", {}).get("EPE")
    checks = []
    for label, factor, axis, _ in VARIANTS[1:]:
        kind = "units" if axis is None else "pose"
        epe = rows[label].get("EPE")
        ratio = None if epe is None or not base else epe / base
        checks.append({"variant": label, "ratio": ratio, "limit": LIMITS[kind],
                       "ok": ratio is not None and ratio <= LIMITS[kind]})
    return {"pair": "cactus5.ply -> cactus13.ply", "rows": rows, "checks": checks,
            "failed": [c["variant"] for c in checks if not c["ok"]], "weights": weights or "shipped"}


bench_variants.on_request = True
