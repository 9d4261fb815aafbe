"""``nonrigid bench --only template``: template fitting, a mesh onto a scan of another pose, with landmarks.

The cactus5 mesh (5261 vertices) is fitted to a scan of cactus13: ``SCAN_POINTS`` points drawn on its
surface (area-weighted, seed 0) with Gaussian noise of ``NOISE_M`` = 0.5 mm on each coordinate, so the scan
shares no topology with the template. Ten landmarks are cactus5 vertices spread by farthest-point sampling,
their targets the cactus13 vertices of the same index (the two meshes share vertex order, which also gives
the per-vertex ground truth of the error column). Two scans:

- ``full``: the whole surface;
- ``partial``: one depth view, the points whose surface normal faces the camera on +x (n · x̂ > 0.1); the
  vertices of cactus13 whose normal faces away (n · x̂ <= 0.1) are the *unseen* ones, reported apart.

Every case runs the pipeline as ``nonrigid.register(cactus5.ply, scan, matcher="none", pruner="none")``
(chamfer NDP, the landmarks given or not, the default ``auto`` refinement = ``arap``); the NDP-only result of
the same run is the saved deformation without its refinement offsets (:func:`unrefined`). Rows:

- ``ndp`` / ``ndp+refine``: no landmarks; ``ndp+landmarks`` / ``ndp+landmarks+refine``: with them;
- ``amberg(ndp+landmarks)``: ``trimesh.registration.nricp_amberg`` (its default steps, the scan as points,
  ``use_faces=False`` as rtree is not installed) started from the same NDP+landmarks mesh, with the landmarks;
- ``amberg(source)``: the same from the source mesh itself.

Columns: surface distance of the warped vertices to the true cactus13 surface (exact point-to-triangle; on
the partial scan over the seen vertices), distance to the nearest scan point, per-vertex error against
cactus13 (all / seen / unseen), landmark error, triangles flipped against cactus13's (the same face of the
ground truth), the mesh-quality report's ``flipped_faces`` / ``folded_faces`` and edge-distortion p99, the
refine stage's seconds and the run's. Checks (full scan): mean surface distance < 1e-3 of cactus13's
bounding-box diagonal, per-vertex error not above NDP's, no triangle flipped against the ground truth, the
refine stage under 15 s.

The refinement's defaults were chosen on this pair (and on the shape transfer below), so ``held_out`` measures
the same full-scan rows (no Amberg) on cactus0 -> cactus4 and cactus8 -> cactus12, poses of the results page.

Also: ``shape_transfer``, AlienSoldier -> Ortiz (ndp_shape_transfer, no ground truth): the surface distance
to Ortiz with and without the refinement; ``scaling``: the refine stage alone on icospheres of 10 242, 40 962
and 163 842 vertices fitted from a sphere 3 % too large onto an ellipsoid scan (seconds, seconds per
10 000 vertices). All timings are on the machine that runs the benchmark, under whatever else it runs.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["bench_template", "farthest_point_indices", "scan_of", "unrefined", "NOISE_M", "SCAN_POINTS"]

NOISE_M = 0.0005
SCAN_POINTS = 50_000
NUM_LANDMARKS = 10
VIEW = np.array([1.0, 0.0, 0.0])
LIMITS = {"surface_distance_of_extent": 1e-3, "refine_seconds": 15.0}
HELD_OUT = ((0, 4), (8, 12))
"""Pose pairs of the results page on which the same full-scan rows are measured (no defaults were chosen there)."""


def farthest_point_indices(points: np.ndarray, count: int) -> np.ndarray:
    """(count,) indices spread over ``points`` (N, 3): farthest-point sampling from the point farthest from the
    centroid."""
    points = np.asarray(points, dtype=np.float64)
    first = int(np.argmax(np.linalg.norm(points - points.mean(0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(points - points[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def scan_of(mesh, count: int = SCAN_POINTS, noise: float = NOISE_M, view: Optional[np.ndarray] = None,
            seed: int = 0) -> np.ndarray:
    """(P, 3) float32 points on ``mesh``'s surface with Gaussian noise; with ``view``, only those whose triangle
    faces it (normal · view > 0.1)."""
    import trimesh

    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    points = points + np.random.default_rng(seed).normal(scale=noise, size=points.shape)
    if view is not None:
        points = points[np.asarray(mesh.face_normals)[faces] @ view > 0.1]
    return points.astype(np.float32)


def unrefined(reg) -> np.ndarray:
    """(N, 3) the source vertices warped by ``reg``'s deformation without its refinement offsets (the back-end's
    result), in the user's frame."""
    import torch

    from nonrigid.normalize import FramedDeformation
    from nonrigid.refine import RefinedDeformation

    deformation = reg.deformation
    if isinstance(deformation, FramedDeformation) and isinstance(deformation.inner, RefinedDeformation):
        deformation = FramedDeformation(deformation.inner.inner, deformation.scale, deformation.rot,
                                        deformation.trans)
    elif isinstance(deformation, RefinedDeformation):
        deformation = deformation.inner
    with torch.no_grad():
        return deformation.warp(reg.pair.src).detach().cpu().double().numpy()


def _row(src, warped, faces, truth, truth_faces, scan, landmarks, unseen, refine_s, total_s) -> dict:
    from nonrigid.meshops import flipped_faces, mesh_quality, surface_distance

    seen = ~unseen
    dist = surface_distance(warped, truth, truth_faces)
    to_scan = surface_distance(warped, scan)
    err = np.linalg.norm(warped - truth, axis=1)
    quality = mesh_quality(src, warped, faces, scan, None, landmarks[:, 0].astype(np.int64), landmarks[:, 1:])
    row = {
        "surface_mean_m": float(dist[seen].mean()), "surface_max_m": float(dist[seen].max()),
        "to_scan_mean_m": float(to_scan[seen].mean()),
        "error_mean_m": float(err.mean()), "error_seen_m": float(err[seen].mean()),
        "error_unseen_m": float(err[unseen].mean()) if unseen.any() else None,
        "landmark_error_m": quality["landmark_error"],
        "flipped_vs_truth": int(flipped_faces(truth, warped, faces).sum()),
        "flipped_faces": quality["flipped_faces"], "folded_faces": quality["folded_faces"],
        "edge_distortion_p99": quality["edge_distortion"]["p99"],
        "refine_seconds": refine_s, "seconds": total_s,
    }
    return row


def _cactus_case(name: str, cactus: Path, scan: np.ndarray, unseen: np.ndarray, landmarks: np.ndarray,
                 config: dict, quiet: bool, poses: tuple[int, int] = (5, 13), amberg: bool = True) -> dict:
    import trimesh

    import nonrigid

    source = cactus / f"cactus{poses[0]}.ply"
    src_mesh = trimesh.load(source, process=False)
    truth_mesh = trimesh.load(cactus / f"cactus{poses[1]}.ply", process=False)
    src, faces = np.asarray(src_mesh.vertices, dtype=np.float64), np.asarray(src_mesh.faces)
    truth, truth_faces = np.asarray(truth_mesh.vertices, dtype=np.float64), np.asarray(truth_mesh.faces)
    rows: dict = {}
    ndp_lm = None
    for with_landmarks in (False, True):
        t0 = time.perf_counter()
        reg = nonrigid.register(source, scan, matcher="none", pruner="none",
                                landmarks=landmarks if with_landmarks else None, seed=config.get("seed", 0),
                                device=config.get("device", "cpu"))
        total = time.perf_counter() - t0
        label = "ndp+landmarks" if with_landmarks else "ndp"
        fitted = unrefined(reg)
        rows[label] = _row(src, fitted, faces, truth, truth_faces, scan, landmarks, unseen, None,
                           total - reg.timings.get("refine", 0.0))
        rows[label + "+refine"] = _row(src, reg.warped_source.astype(np.float64), faces, truth, truth_faces, scan,
                                       landmarks, unseen, reg.timings.get("refine"), total)
        moved = np.linalg.norm(reg.warped_source - fitted, axis=1)
        rows[label + "+refine"]["unseen_moved_mean_m"] = float(moved[unseen].mean()) if unseen.any() else None
        rows[label + "+refine"]["unseen_moved_max_m"] = float(moved[unseen].max()) if unseen.any() else None
        if with_landmarks:
            ndp_lm = fitted
        if not quiet:
            for key in (label, label + "+refine"):
                r = rows[key]
                print(f"template {name} {key}: surface {r['surface_mean_m'] * 1000:.3f} mm mean, error "
                      f"{r['error_mean_m'] * 1000:.2f} mm, flipped vs truth {r['flipped_vs_truth']}", flush=True)
    if amberg:
        for start_label, start in (("amberg(ndp+landmarks)", ndp_lm), ("amberg(source)", src)):
            rows[start_label] = _amberg(start, faces, scan, landmarks, src, truth, truth_faces, unseen)
    return rows


def _amberg(start, faces, scan, landmarks, src, truth, truth_faces, unseen) -> dict:
    import trimesh
    from trimesh.registration import nricp_amberg

    t0 = time.perf_counter()
    try:
        warped = nricp_amberg(trimesh.Trimesh(start, faces, process=False), np.asarray(scan, dtype=np.float64),
                              source_landmarks=landmarks[:, 0].astype(np.int64), target_positions=landmarks[:, 1:],
                              use_faces=False)
    except Exception as exc:  # a third-party solver: report, do not fail the benchmark
        return {"error": f"{type(exc).__name__}: {exc}"}
    seconds = time.perf_counter() - t0
    return _row(src, np.asarray(warped, dtype=np.float64), faces, truth, truth_faces, scan, landmarks, unseen,
                seconds, seconds)


def _checks(rows: dict, extent: float) -> list[dict]:
    best = rows["ndp+landmarks+refine"]
    limit = LIMITS["surface_distance_of_extent"] * extent
    return [
        {"check": "mean surface distance < 1e-3 of the target's extent", "value_m": best["surface_mean_m"],
         "limit_m": limit, "ok": best["surface_mean_m"] < limit},
        {"check": "per-vertex error not worse than NDP alone", "value_m": best["error_mean_m"],
         "ndp_m": rows["ndp"]["error_mean_m"], "ok": best["error_mean_m"] <= rows["ndp"]["error_mean_m"]},
        {"check": "no triangle flipped against the ground truth", "value": best["flipped_vs_truth"],
         "ok": best["flipped_vs_truth"] == 0},
        {"check": "refine stage under 15 s", "value_s": best["refine_seconds"], "limit_s": LIMITS["refine_seconds"],
         "ok": best["refine_seconds"] is not None and best["refine_seconds"] < LIMITS["refine_seconds"]},
    ]


SHAPE_TRANSFER_FIGURES = {"ndp": "template_shape_transfer_ndp.png", "ndp+refine": "template_shape_transfer_refine.png"}
"""Pictures of AlienSoldier -> Ortiz that ``bench_template(..., figure_dir=D)`` writes into D: before / after / surface
distance of NDP alone and of NDP + refinement."""


def _shape_transfer_figures(folder: Path, src, tgt, warped: dict, quality: dict) -> dict:
    """Render :data:`SHAPE_TRANSFER_FIGURES` into ``folder``: {label: file name} (a line why, where rendering fails)."""
    from nonrigid.meshops import surface_distance
    from nonrigid.viz import render_preview

    out = {}
    for label, name in SHAPE_TRANSFER_FIGURES.items():
        dist = surface_distance(warped[label], np.asarray(tgt.vertices), np.asarray(tgt.faces))
        title = (f"AlienSoldier -> Ortiz, {'NDP + refine' if label == 'ndp+refine' else 'NDP'}; "
                 f"mean {quality[label]['surface_mean_m'] * 1e3:.1f} mm")
        try:
            render_preview(Path(folder) / name, np.asarray(src.vertices), np.asarray(tgt.vertices), warped[label],
                           np.asarray(src.faces), np.asarray(tgt.faces), errors=dist, title=title,
                           error_range_mm=(0.0, 20.0))
        except RuntimeError as exc:  # no off-screen OpenGL here
            return {"skipped": f"no off-screen rendering ({exc})"}
        out[label] = name
    return out


def _shape_transfer(testdata: Path, config: dict, figure_dir: Optional[Path] = None) -> dict:
    import trimesh

    import nonrigid
    from nonrigid.meshops import mesh_quality

    folder = testdata / "ndp_shape_transfer"
    if not (folder / "AlienSoldier.ply").is_file():
        return {"skipped": f"no {folder}/AlienSoldier.ply"}
    src = trimesh.load(folder / "AlienSoldier.ply", process=False)
    tgt = trimesh.load(folder / "Ortiz.ply", process=False)
    t0 = time.perf_counter()
    reg = nonrigid.register(folder / "AlienSoldier.ply", folder / "Ortiz.ply", matcher="none", pruner="none",
                            seed=config.get("seed", 0), device=config.get("device", "cpu"))
    total = time.perf_counter() - t0
    out = {"pair": "AlienSoldier.ply -> Ortiz.ply", "vertices": int(len(src.vertices)),
           "refine_seconds": reg.timings.get("refine"), "seconds": total}
    warped_by = {"ndp": unrefined(reg), "ndp+refine": reg.warped_source.astype(np.float64)}
    for label, warped in warped_by.items():
        q = mesh_quality(np.asarray(src.vertices), warped, np.asarray(src.faces), np.asarray(tgt.vertices),
                         np.asarray(tgt.faces))
        out[label] = {"surface_mean_m": q["surface_distance"]["mean"], "surface_p50_m": q["surface_distance"]["p50"],
                      "surface_p90_m": q["surface_distance"]["p90"], "surface_max_m": q["surface_distance"]["max"],
                      "flipped_faces": q["flipped_faces"], "folded_faces": q["folded_faces"],
                      "edge_distortion_p99": q["edge_distortion"]["p99"]}
    out["refine"] = {k: reg.diagnostics["refine"].get(k) for k in ("matched", "dropped", "frozen", "folds_left")}
    if figure_dir is not None:
        out["figures"] = _shape_transfer_figures(figure_dir, src, tgt, warped_by, out)
    return out


def _scaling() -> list[dict]:
    import trimesh

    from nonrigid.refine import refine_arap

    rows = []
    axes = np.array([1.08, 1.0, 0.94])
    scan = np.asarray(trimesh.creation.icosphere(subdivisions=7).vertices) * axes
    for subdivisions in (5, 6, 7):
        sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
        verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
        t0 = time.perf_counter()
        refined, info = refine_arap(verts, verts * 1.03, faces, scan)
        seconds = time.perf_counter() - t0
        f = ((refined / axes) ** 2).sum(1) - 1.0
        dist = np.abs(f) / np.linalg.norm(2.0 * refined / axes ** 2, axis=1)
        rows.append({"vertices": int(len(verts)), "seconds": seconds, "seconds_per_10k": seconds / len(verts) * 1e4,
                     "cg_iterations": int(sum(s["cg_iterations"] for s in info["steps"])),
                     "surface_mean_m": float(dist.mean()), "surface_max_m": float(dist.max())})
    return rows


def bench_template(config: dict, repeats: int, testdata: Path, quiet: bool, figure_dir: Optional[Path] = None) -> dict:
    """The rows of the module docstring; ``repeats`` is ignored (each case runs once: NDP is the slow part).
    ``figure_dir``: also render the shape-transfer pictures there (:data:`SHAPE_TRANSFER_FIGURES`; the results page)."""
    import trimesh

    cactus = Path(testdata) / "cactus"
    if not (cactus / "cactus5.ply").is_file():
        return {"skipped": f"no {cactus}/cactus5.ply"}
    src_mesh = trimesh.load(cactus / "cactus5.ply", process=False)
    truth_mesh = trimesh.load(cactus / "cactus13.ply", process=False)
    truth = np.asarray(truth_mesh.vertices, dtype=np.float64)
    idx = farthest_point_indices(np.asarray(src_mesh.vertices), NUM_LANDMARKS)
    landmarks = np.c_[idx, truth[idx]]
    extent = float(np.linalg.norm(truth.max(0) - truth.min(0)))
    from nonrigid.meshops import vertex_normals

    facing = vertex_normals(truth, np.asarray(truth_mesh.faces)) @ VIEW > 0.1
    cases = {}
    for name, view in (("full", None), ("partial", VIEW)):
        scan = scan_of(truth_mesh, view=view)
        unseen = np.zeros(len(truth), dtype=bool) if view is None else ~facing
        rows = _cactus_case(name, cactus, scan, unseen, landmarks, config, quiet)
        cases[name] = {"scan_points": int(len(scan)), "unseen_vertices": int(unseen.sum()), "rows": rows}
    # the refinement's defaults were chosen on cactus5 -> cactus13 (and AlienSoldier -> Ortiz): the same on pairs
    # of other poses, those of the results page (benchmarks.results.CACTUS_POSE_PAIRS)
    held_out = {}
    for poses in HELD_OUT:
        src_pose = trimesh.load(cactus / f"cactus{poses[0]}.ply", process=False)
        tgt_pose = trimesh.load(cactus / f"cactus{poses[1]}.ply", process=False)
        pose_idx = farthest_point_indices(np.asarray(src_pose.vertices), NUM_LANDMARKS)
        pose_landmarks = np.c_[pose_idx, np.asarray(tgt_pose.vertices, dtype=np.float64)[pose_idx]]
        unseen_none = np.zeros(len(tgt_pose.vertices), dtype=bool)
        rows = _cactus_case(f"cactus{poses[0]}->{poses[1]}", cactus, scan_of(tgt_pose), unseen_none, pose_landmarks,
                            config, quiet, poses, amberg=False)
        tgt_v = np.asarray(tgt_pose.vertices)
        held_out[f"cactus{poses[0]} -> cactus{poses[1]}"] = {
            "target_extent_m": float(np.linalg.norm(tgt_v.max(0) - tgt_v.min(0))), "rows": rows}
    out = {
        "pair": "cactus5.ply -> scan of cactus13.ply", "noise_m": NOISE_M, "landmarks": idx.tolist(),
        "target_extent_m": extent, "cases": cases, "checks": _checks(cases["full"]["rows"], extent),
        "held_out": held_out,
        "shape_transfer": _shape_transfer(Path(testdata), config, figure_dir), "scaling": _scaling(),
    }
    out["failed"] = [c["check"] for c in out["checks"] if not c["ok"]]
    return out


bench_template.on_request = True
