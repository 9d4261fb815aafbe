"""The measured numbers quoted in the docs that no other benchmark writes, one short command per row.

Each command measures one thing and merges it, under its ``--label``, into a small JSON beside the doc
that quotes it (the row keeps the exact command that wrote it, the date, the machine and the load
average before and after, so timings taken under load can be read as the upper bounds they are):

    # docs/NDP.md: chamfer NDP and LNDP on the cactus pair, and the two micro-optimisations
    python -m benchmarks.doc_numbers ndp-cactus --label reference --set backend.preset=reference --out docs/ndp_cactus.json
    python -m benchmarks.doc_numbers ndp-cactus --label reference_consecutive --out docs/ndp_cactus.json
    python -m benchmarks.doc_numbers ndp-cactus --label "lndp, 500 oracle landmarks" --matcher gt \\
        --set matcher.max_matches=500 --set backend.preset=lndp --out docs/ndp_cactus.json
    python -m benchmarks.doc_numbers ndp-micro --out docs/ndp_cactus.json
    # docs/DIFFPCR.md and the model card: parameter counts, the shipped file, backbone cost on the moose pair
    python -m benchmarks.doc_numbers diffpcr-params --out docs/diffpcr_numbers.json
    python -m benchmarks.doc_numbers diffpcr-backbone --preset small --out docs/diffpcr_numbers.json
    python -m benchmarks.doc_numbers weights --out diffpcr/weights/diffpcr_small_facts.json
    # docs/DATA.md: a synthetic run, the moose depth conversion, the demo pair
    python -m benchmarks.doc_numbers synth --preset 4dmatch --n 24 --out docs/data_numbers.json
    python -m benchmarks.doc_numbers moose-convert --out docs/data_numbers.json
    # any `nonrigid run` (docs/PRUNING.md, docs/EVALUATION.md): its metrics and diagnostics
    python -m benchmarks.doc_numbers run --label "..." --out docs/pruning_numbers.json -- --matcher gt ...

``ndp-cactus`` fits the NDP back-end to cactus5.ply → cactus13.ply (../shared/testdata) exactly as
``nonrigid run --source cactus5.ply --target cactus13.ply --pruner none [--matcher ...] [--set ...] --seed S``
does (the pair is in metres and in pose, so the normalise and rigid-init stages leave it as it is), and
also records the back-end's CPU time (``time.process_time``, steadier than wall time on a shared
machine) and its iterations per level. Nothing here changes what the package computes.
"""

from __future__ import annotations

import dataclasses

import argparse
import datetime
import hashlib
import json
import os
import platform
import resource
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _testdata(args) -> Path:
    from nonrigid.bench import default_testdata

    return Path(args.testdata) if args.testdata else default_testdata()


def _header() -> dict:
    from nonrigid.pipeline import environment_versions

    versions = environment_versions()
    return {"command": " ".join(shlex.quote(a) for a in ["python", "-m", "benchmarks.doc_numbers", *sys.argv[1:]]),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                       f"{torch.get_num_threads()} torch thread(s), torch {versions.get('torch')}",
            "load_average_before": round(os.getloadavg()[0], 2)}


def _merge(out: Path, label: str, row: dict) -> None:
    """Write ``row`` under ``label`` into the JSON object at ``out`` (other labels kept)."""
    from nonrigid.fsutil import write_json

    data = json.loads(out.read_text()) if out.is_file() else {}
    data[label] = row
    write_json(out, dict(sorted(data.items())))


# --------------------------------------------------------------------------------------------------- NDP


def ndp_cactus(args) -> dict:
    from nonrigid.pipeline import Pipeline, evaluate, resolve_config
    from nonrigid.registry import build_backend

    cactus = _testdata(args) / "cactus"
    runs = []
    for seed in args.seeds:
        cfg = resolve_config(matcher=args.matcher, pruner="none", overrides=args.set, seed=seed)
        pipeline = Pipeline(cfg)
        pair = pipeline.load(cactus / "cactus5.ply", cactus / "cactus13.ply")
        corr = None
        if args.matcher != "none":
            torch.manual_seed(seed)
            with torch.no_grad():
                corr = pipeline.matcher.match(pair)
        torch.manual_seed(seed)
        options = {k: v for k, v in cfg["backend"].items() if k != "name"}
        backend = build_backend(cfg["backend"]["name"], options, device=pipeline.device, seed=seed)
        wall, cpu = time.perf_counter(), time.process_time()
        deformation = backend.fit(pair, corr)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        with torch.no_grad():
            flow = deformation.warp(pair.src) - pair.src
        metrics = evaluate(pair, flow, corr, pipeline.eval_cfg)
        diag = deformation.diagnostics
        runs.append({"seed": seed, "EPE": metrics["EPE"], "AccR": metrics["AccR"], "seconds": wall,
                     "cpu_seconds": cpu, "iterations": diag["iterations"], "stop_reasons": diag["stop_reasons"],
                     "preset": diag["preset"], "landmarks": 0 if corr is None else len(corr)})
        print(f"seed {seed}: EPE {metrics['EPE'] * 1000:.2f} mm, {wall:.1f} s ({cpu:.1f} s CPU), "
              f"{sum(diag['iterations'])} iterations")
    return {"pair": "cactus5.ply -> cactus13.ply", "vertices": int(pair.src.shape[0]),
            "epe_before": float(pair.gt_flow.norm(dim=1).mean()), "runs": runs,
            "median_EPE": statistics.median(r["EPE"] for r in runs),
            "median_seconds": statistics.median(r["seconds"] for r in runs),
            "ms_per_iteration_cpu": 1000 * sum(r["cpu_seconds"] for r in runs)
            / sum(sum(r["iterations"]) for r in runs)}


def _median_time(fn: Callable[[], object], calls: int, rounds: int = 5) -> float:
    """Median over ``rounds`` of the mean seconds per call of ``fn`` over ``calls`` calls (one warm-up round)."""
    times = []
    for r in range(rounds + 1):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        if r:
            times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def ndp_micro(args) -> dict:
    """Fused against unfused Adam on one NDP level; blocked argmin against torch's argmin (2000 x 2048)."""
    from ndp.config import NDPConfig
    from ndp.losses import _row_argmin
    from ndp.pyramid import NeuralDeformationPyramid

    level = NeuralDeformationPyramid(NDPConfig()).levels[0]
    params = [p for p in level.parameters()]
    for p in params:
        p.grad = torch.randn_like(p) * 1e-3
    adam = {}
    for fused in (False, True):
        opt = torch.optim.Adam(params, lr=0.01, fused=fused)
        adam["fused" if fused else "unfused"] = 1000 * _median_time(opt.step, calls=200)
    gen = torch.Generator().manual_seed(0)
    sq = torch.rand(2000, 2048, generator=gen)
    same = bool(torch.equal(_row_argmin(sq, 64), sq.argmin(dim=1)))
    argmin = {"blocked": 1000 * _median_time(lambda: _row_argmin(sq, 64), calls=20),
              "torch_argmin": 1000 * _median_time(lambda: sq.argmin(dim=1), calls=20)}
    print(f"Adam step: fused {adam['fused']:.3f} ms, unfused {adam['unfused']:.3f} ms; argmin (2000 x 2048): "
          f"blocked {argmin['blocked']:.2f} ms, torch {argmin['torch_argmin']:.2f} ms (same indices: {same})")
    return {"adam_step_ms": adam, "level_parameters": sum(p.numel() for p in params),
            "parameter_tensors": len(params), "argmin_ms": argmin, "argmin_shape": [2000, 2048],
            "argmin_block": 64, "argmin_same_indices": same}


# ------------------------------------------------------------------------------------------------ Diff-PCR


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _kpconv_calls(model) -> dict:
    """KPConv calls and kernel-influence evaluations of one backbone forward (the per-forward influence cache)."""
    import diffpcr.kpconv as kp
    from diffpcr.preprocess import calibrate_neighbour_limits

    counts = {"kpconv_calls_per_forward": 0, "influence_evaluations_per_forward": 0}
    originals = (kp.kpconv, kp.kernel_influence)

    def counted(fn, key):
        def call(*a, **k):
            counts[key] += 1
            return fn(*a, **k)
        return call

    gen = torch.Generator().manual_seed(0)
    src, tgt = torch.rand(3000, 3, generator=gen), torch.rand(3000, 3, generator=gen)
    model.cfg = dataclasses.replace(model.cfg, backbone=dataclasses.replace(
        model.cfg.backbone, neighbour_limits=calibrate_neighbour_limits([(src, tgt)], model.cfg.backbone)))
    kp.kpconv = counted(originals[0], "kpconv_calls_per_forward")
    kp.kernel_influence = counted(originals[1], "influence_evaluations_per_forward")
    try:
        with torch.no_grad():
            model.eval().encode(model.build_batch([src], [tgt]))
    finally:
        kp.kpconv, kp.kernel_influence = originals
    return counts


def diffpcr_params(args) -> dict:
    from diffpcr.config import DenoiserConfig, presets
    from diffpcr.denoiser import Denoiser
    from diffpcr.model import DiffPCR

    out = {}
    for name, cfg in presets().items():
        model = DiffPCR(cfg)
        row = {"backbone": _count(model.backbone), "lepard_head": _count(model.lepard),
               "denoiser": _count(model.denoiser), "total": _count(model)}
        no_t = DenoiserConfig(**{**vars(cfg.denoiser), "use_timestep": False})
        row["denoiser_without_timestep"] = _count(Denoiser(no_t))
        row.update(_kpconv_calls(model))
        out[name] = row
        print(f"{name}: " + ", ".join(f"{k} {v / 1e6:.2f} M" if v > 1000 else f"{k} {v}" for k, v in row.items()))
    return out


def _moose_clouds(testdata: Path) -> tuple[torch.Tensor, torch.Tensor]:
    with np.load(testdata / "moose_4dmatch_depth" / "landmark" / "moose_match_pred.npz") as data:
        return (torch.from_numpy(np.asarray(data["s_pcd_raw"], dtype=np.float32)),
                torch.from_numpy(np.asarray(data["t_pcd_raw"], dtype=np.float32)))


def diffpcr_backbone(args) -> dict:
    """Backbone forward (eval, no gradient) on the moose pair: seconds, CPU seconds, FLOPs, peak memory."""
    from torch.utils.flop_counter import FlopCounterMode

    from diffpcr.config import presets
    from diffpcr.model import DiffPCR
    from diffpcr.preprocess import calibrate_neighbour_limits, cap_indices

    src, tgt = _moose_clouds(_testdata(args))
    torch.manual_seed(0)
    cfg = presets()[args.preset]
    gen = torch.Generator().manual_seed(0)
    src = src[cap_indices(len(src), cfg.backbone.max_points, gen)]
    tgt = tgt[cap_indices(len(tgt), cfg.backbone.max_points, gen)]
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(
        cfg.backbone, neighbour_limits=calibrate_neighbour_limits([(src, tgt)], cfg.backbone)))
    model = DiffPCR(cfg).eval()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    build, wall, cpu = [], [], []
    with torch.no_grad():
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            batch = model.build_batch([src], [tgt])
            build.append(time.perf_counter() - t0)
            t0, c0 = time.perf_counter(), time.process_time()
            coarse = model.encode(batch)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        counter = FlopCounterMode(display=False)
        with counter:
            model.encode(batch)
    row = {"preset": args.preset, "points": [len(src), len(tgt)],
           "coarse_nodes": [int(coarse.src_mask[0].sum()), int(coarse.tgt_mask[0].sum())],
           "backbone_parameters": _count(model.backbone), "neighbour_limits": cfg.backbone.neighbour_limits,
           "forward_seconds_min": min(wall), "forward_seconds_all": wall, "forward_cpu_seconds_min": min(cpu),
           "build_batch_seconds_all": build, "gflop": counter.get_total_flops() / 1e9,
           "peak_rss_mb_before_forward": rss_before, "peak_rss_mb_after_forwards": rss_after}
    print(f"{args.preset}: forward min {min(wall):.2f} s ({min(cpu):.2f} s CPU), build_batch "
          f"{min(build):.2f} s, {row['gflop']:.1f} GFLOP, peak RSS {rss_before:.0f} -> {rss_after:.0f} MB, "
          f"nodes {row['coarse_nodes']}")
    return row


def diffpcr_train_step(args) -> dict:
    """One training step of the shipped weights' network (the ``small`` preset): a batch of two augmented copies
    of the bundled demo pair, as ``train`` builds it; build_batch, forward and backward timed apart."""
    import shutil

    from diffpcr.data import FourDMatchPairs, collate
    from diffpcr.matcher import default_weights
    from diffpcr.model import load_model
    from nonrigid.synth.make_demo import DEMO_PATH

    model = load_model(default_weights())
    model.train()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "demo").mkdir()
        for name in ("a", "b"):
            shutil.copy(DEMO_PATH, Path(tmp) / "demo" / f"{name}.npz")
        data = FourDMatchPairs(tmp, model.cfg, augment=True, seed=0)
        for step in range(args.repeats + 1):  # the first step warms up, not counted
            t0 = time.perf_counter()
            batch = collate([data[0], data[1]], model.cfg.backbone)
            t1, c1 = time.perf_counter(), time.process_time()
            out = model.training_step(batch, torch.Generator().manual_seed(step))
            t2, c2 = time.perf_counter(), time.process_time()
            out["loss"].backward()
            t3, c3 = time.perf_counter(), time.process_time()
            model.zero_grad(set_to_none=True)
            if step:
                rows.append({"build_batch_s": t1 - t0, "forward_s": t2 - t1, "backward_s": t3 - t2,
                             "forward_cpu_s": c2 - c1, "backward_cpu_s": c3 - c2})
    nodes = [int(n) for n in (batch.kp.lengths[model.cfg.backbone.coarse_level].tolist())]
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print("train step (median): " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()) + f"; coarse nodes {nodes}")
    return {"batch": "2 augmented copies of nonrigid/data/demo_pair.npz (4000 / 3619 points)",
            "coarse_nodes_stacked": nodes, "median": med, "steps": rows}


def weights_facts(args) -> dict:
    """The shipped checkpoint: file size, sha256, parameters, stored limits and provenance; the training plan."""
    from diffpcr.matcher import default_weights
    from diffpcr.model import load_model
    from nonrigid.synth.dataset import assign_splits, plan_shapes

    path = default_weights()
    payload = torch.load(path, map_location="cpu", weights_only=True)
    model = load_model(path)
    plan = {}
    for name, n, seed, bundled in (("s4dm", 1000, 100, None), ("s4dlo", 400, 200, False)):
        specs = assign_splits(plan_shapes(n, seed, None, bundled=bundled), (0.8, 0.1, 0.1), seed)
        per_shape = [index * len(specs) // n if n >= len(specs) else index for index in range(n)]
        counts = {split: sum(1 for i in per_shape if specs[i].split == split) for split in ("train", "val", "test")}
        shapes = {split: sum(1 for s in specs if s.split == split) for split in ("train", "val", "test")}
        plan[name] = {"n": n, "seed": seed, "pairs_planned": counts, "shapes": shapes}
    row = {"file": str(path.relative_to(REPO)), "bytes": path.stat().st_size,
           "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "parameters": _count(model),
           "neighbour_limits": payload["neighbour_limits"], "provenance": payload["provenance"],
           "torch_version": payload["torch_version"], "training_data_plan": plan,
           "note": "pairs_planned counts the pairs `nonrigid synth` assigns to each split before rendering; "
                   "a pair that finds no camera pose is skipped at rendering time"}
    print(json.dumps({k: v for k, v in row.items() if k != "provenance"}, indent=1))
    return row


# ---------------------------------------------------------------------------------------------------- data


def synth_run(args) -> dict:
    from scipy.spatial import cKDTree

    from nonrigid.io import load_4dmatch_npz
    from nonrigid.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        own = time.process_time()
        t0 = time.perf_counter()
        rows = generate(tmp, args.n, args.preset, seed=args.seed, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime) + (time.process_time() - own)
        manifest = json.loads((Path(tmp) / "MANIFEST.json").read_text())
        spacing = []
        for r in rows:
            pts = load_4dmatch_npz(Path(tmp) / r["path"], max_points=None).src.numpy()
            spacing.append(float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])))
    src_points = [r["num_src_points"] for r in rows]
    families = {}
    for r in rows:
        families[r["family"]] = families.get(r["family"], 0) + 1
    row = {"preset": args.preset, "n": args.n, "seed": args.seed, "workers": args.workers, "pairs": len(rows),
           "failed": len(manifest["failed"]), "wall_seconds": wall, "pairs_per_minute": 60 * len(rows) / wall,
           "cpu_seconds_per_pair": cpu / max(1, len(rows)), "shapes": len(manifest["shapes"]),
           "attempts_mean": float(np.mean([r["attempts"] for r in rows])),
           "mean_flow_norm": float(np.mean([r["mean_flow_norm"] for r in rows])),
           "mean_rigid_residual": float(np.mean([r["rigid_residual"] for r in rows])), "families": families,
           "src_points_median": float(np.median(src_points)),
           "src_points_p10_p90": [float(np.percentile(src_points, 10)), float(np.percentile(src_points, 90))],
           "nn_spacing_median_m": float(np.median(spacing)),
           "overlap_min_max": [min(r["overlap"] for r in rows), max(r["overlap"] for r in rows)]}
    print(json.dumps(row, indent=1))
    return row


def creatures(args) -> dict:
    """Triangles of the procedural creatures ``nonrigid synth --n N --seed S`` builds (default resolution)."""
    from nonrigid.synth.dataset import build_shape, plan_shapes

    faces = {}
    for spec in plan_shapes(args.n, args.seed, None, bundled=False):
        faces[spec.name] = int(len(build_shape(spec).faces))
    values = sorted(faces.values())
    row = {"n": args.n, "seed": args.seed, "creatures": len(values), "triangles_min": values[0],
           "triangles_median": float(np.median(values)), "triangles_max": values[-1], "triangles": faces}
    print(f"{len(values)} creatures: triangles {values[0]} .. {values[-1]} (median {np.median(values):.0f})")
    return row


def moose_convert(args) -> dict:
    """The moose depth pair back-projected: distances to Lepard's raw clouds and coarse nodes; the demo pair."""
    from scipy.spatial import cKDTree

    from nonrigid.convert import convert_depth, read_intrinsics
    from nonrigid.io import load_4dmatch_npz
    from nonrigid.synth.make_demo import DEMO_PATH

    moose = _testdata(args) / "moose_4dmatch_depth"
    ref = np.load(moose / "landmark" / "moose_match_pred.npz")
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = convert_depth(moose / "depth" / "cam1_0015.png", moose / "depth" / "cam1_0009.png",
                             moose / "cam1intr.txt", Path(tmp) / "moose.npz")
        with np.load(path) as data:
            clouds = {"src": data["s_pc"], "tgt": data["t_pc"]}
    K = read_intrinsics(moose / "cam1intr.txt")
    for side, raw_key, node_key in (("src", "s_pcd_raw", "src_pcd"), ("tgt", "t_pcd_raw", "tgt_pcd")):
        pixels = clouds[side]
        dist, _ = cKDTree(pixels).query(ref[raw_key])
        # the same pixels with a half-pixel offset: x and y move by (z / f) / 2
        shifted = pixels + np.stack([pixels[:, 2] / (2 * K[0, 0]), pixels[:, 2] / (2 * K[1, 1]),
                                     np.zeros(len(pixels))], axis=1)
        dist_half, _ = cKDTree(shifted).query(ref[raw_key])
        nodes, _ = cKDTree(pixels).query(ref[node_key][0])
        raw = np.asarray(ref[raw_key], dtype=np.float64)
        out[side] = {"pixel_points": len(pixels), "raw_points": len(ref[raw_key]),
                     "raw_nn_spacing_median_m": float(np.median(cKDTree(raw).query(raw, k=2)[0][:, 1])),
                     "raw_to_pixels_median_m": float(np.median(dist)),
                     "raw_to_pixels_p99_m": float(np.percentile(dist, 99)),
                     "raw_exactly_on_a_pixel_share": float(np.mean(dist == 0)),
                     "half_pixel_offset_median_m": float(np.median(dist_half)),
                     "coarse_node_to_pixels_median_m": float(np.median(nodes))}
    demo = load_4dmatch_npz(DEMO_PATH, max_points=None)
    with np.load(DEMO_PATH) as data:
        names = {key: str(data[key]) for key in ("shape", "family") if key in data.files}
    out["demo_pair"] = {"file": str(DEMO_PATH.relative_to(REPO)), "bytes": DEMO_PATH.stat().st_size,
                        "points": [len(demo.src), len(demo.tgt)], "overlap": float(demo.meta["overlap"]), **names}
    print(json.dumps(out, indent=1))
    return out


# ------------------------------------------------------------------------------------------- runs and others


def nonrigid_run(args) -> dict:
    """``nonrigid run ARGS --out TMP --quiet --no-preview``: metrics and the diagnostics the docs quote."""
    from nonrigid.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        argv = ["run", *args.run_args, "--out", str(Path(tmp) / "run"), "--quiet", "--no-preview"]
        code = main(argv)
        if code != 0:
            raise SystemExit(f"nonrigid {' '.join(argv)} exited with {code}")
        report = json.loads((Path(tmp) / "run" / "report.json").read_text())
        exact = None
        if "--source" in args.run_args and "--target" in args.run_args:
            # the exact chamfer distances on every point (report.json may estimate them on a subset)
            from scipy.spatial import cKDTree

            from nonrigid.io import read_geometry

            src = np.asarray(read_geometry(args.run_args[args.run_args.index("--source") + 1]).points, np.float64)
            tgt = np.asarray(read_geometry(args.run_args[args.run_args.index("--target") + 1]).points, np.float64)
            warped = src + np.load(Path(tmp) / "run" / "flow.npy").astype(np.float64)

            def chamfer(a, b):
                return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())

            exact = {"chamfer_before": chamfer(src, tgt), "chamfer_after": chamfer(warped, tgt),
                     "points": [len(src), len(tgt)]}
    diag = report["diagnostics"]
    metrics = report.get("metrics") or {}
    prune = diag.get("prune") or {}
    row = {"nonrigid_run": "nonrigid run " + " ".join(shlex.quote(a) for a in args.run_args),
           "EPE": metrics.get("EPE"), "AccR": metrics.get("AccR"), "IR": metrics.get("IR"),
           "chamfer_before": diag.get("chamfer_before"), "chamfer_after": diag.get("chamfer_after"),
           "exact_chamfer_all_points": exact,
           "matches": diag.get("num_correspondences"), "kept": diag.get("num_correspondences_kept"),
           "dropped": prune.get("dropped"), "fallback": (diag.get("backend") or {}).get("fallback"),
           "preset": (diag.get("backend") or {}).get("preset"), "seconds": report.get("timings_s")}
    print(json.dumps(row, indent=1))
    return row


def api_example(args) -> dict:
    """The README's Python API example, timed."""
    import nonrigid
    from nonrigid.demo import demo_pair_path
    from nonrigid.io import load_4dmatch_npz

    pair = load_4dmatch_npz(demo_pair_path())
    source, target = pair.src.numpy(), pair.tgt.numpy()
    t0 = time.perf_counter()
    reg = nonrigid.register(source, target, seed=0, backend__levels=6, backend__max_iters=100)
    seconds = time.perf_counter() - t0
    epe = float(np.linalg.norm(reg.flow - pair.gt_flow.numpy(), axis=1).mean())
    row = {"call": "nonrigid.register(source, target, seed=0, backend__levels=6, backend__max_iters=100)",
           "shapes": [list(source.shape), list(target.shape)], "seconds": seconds, "EPE": epe,
           "stage_seconds": reg.timings}
    print(json.dumps(row, indent=1))
    return row


def cpd_bunny(args) -> dict:
    """The CPD back-end's non-rigid fit alone and with its rigid pre-alignment on the bunny pair (+1 per axis).

    As ``nonrigid/cpd.py`` fits it (the source's centroid and RMS radius as the unit, the default options),
    calling pycpd directly so that the final σ² and the share of each target point's mass that the source
    points take (1 − the outlier share) can be read off.
    """
    import pycpd

    from nonrigid.cpd import CPDConfig, cpd_normalisation

    folder = _testdata(args) / "cpd_fish_bunny"
    src, tgt = (np.loadtxt(folder / f"bunny_{side}.txt") for side in ("source", "target"))
    centre, scale = (t.numpy() for t in cpd_normalisation(torch.from_numpy(src)))
    basis, target = (src - centre) / scale, (tgt - centre) / scale
    cfg = CPDConfig()
    row: dict = {"points": [len(src), len(tgt)], "source_rms_radius": float(scale),
                 "translation_in_radii": float(np.linalg.norm((tgt - src).mean(0)) / scale),
                 "options": {"beta": cfg.beta, "lam": cfg.lam, "w": cfg.w, "max_iterations": cfg.max_iterations,
                             "tolerance": cfg.tolerance}}
    for mode in ("none", "rigid"):
        start = basis
        if mode == "rigid":
            rigid = pycpd.RigidRegistration(X=target, Y=basis, w=cfg.w, max_iterations=cfg.rigid_iterations,
                                            tolerance=cfg.tolerance)
            start, _ = rigid.register()
        reg = pycpd.DeformableRegistration(X=target, Y=start, alpha=cfg.lam, beta=cfg.beta, w=cfg.w,
                                           max_iterations=cfg.max_iterations, tolerance=cfg.tolerance)
        moved, _ = reg.register()
        row[f"prealign_{mode}"] = {"iterations": int(reg.iteration), "final_sigma2": float(reg.sigma2),
                                   "mean_source_mass": float(reg.P.sum() / reg.P.shape[1]),
                                   "mean_error_radii": float(np.linalg.norm(moved - target, axis=1).mean())}
    print(json.dumps(row, indent=1))
    return row


def bench_section(args) -> dict:
    """``nonrigid bench ARGS`` into a scratch folder; its ``--only`` section and machine record."""
    from nonrigid.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        argv = ["bench", *args.bench_args, "--out", tmp, "--quiet"]
        if main(argv) != 0:
            raise SystemExit(f"nonrigid {' '.join(argv)} failed")
        results = json.loads((Path(tmp) / "bench.json").read_text())
    row = {"nonrigid_bench": "nonrigid bench " + " ".join(shlex.quote(a) for a in args.bench_args),
           **{k: v for k, v in results.items()}}
    print(json.dumps(row, indent=1))
    return row


SECTIONS = {"ndp-cactus": ndp_cactus, "ndp-micro": ndp_micro, "diffpcr-params": diffpcr_params,
            "diffpcr-backbone": diffpcr_backbone,
            "diffpcr-train-step": diffpcr_train_step, "weights": weights_facts,
            "synth": synth_run, "creatures": creatures, "moose-convert": moose_convert, "run": nonrigid_run, "api-example": api_example,
            "cpd-bunny": cpd_bunny, "bench": bench_section}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.doc_numbers", description=__doc__.split("\n")[0])
    parser.add_argument("section", choices=sorted(SECTIONS))
    parser.add_argument("--out", required=True, help="JSON file beside the doc (merged by label)")
    parser.add_argument("--label", help="key of the row in --out (default: the section name)")
    parser.add_argument("--testdata", help="../shared/testdata by default")
    parser.add_argument("--matcher", default="none", help="ndp-cactus: none (chamfer) or gt (oracle landmarks)")
    parser.add_argument("--set", action="append", default=[], help="ndp-cactus: a `nonrigid run --set`")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="small", help="diffpcr-*: paper or small; synth: 4dmatch or 4dlomatch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--n", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    if argv is None:
        argv = sys.argv[1:]
    rest: list = []
    if "--" in argv:
        i = argv.index("--")
        argv, rest = argv[:i], argv[i + 1:]
    args = parser.parse_args(argv)
    args.run_args = args.bench_args = rest
    header = _header()
    t0 = time.perf_counter()
    row = SECTIONS[args.section](args)
    if not isinstance(row, dict):
        row = {"result": row}
    row = {**header, "load_average_after": round(os.getloadavg()[0], 2),
           "seconds_total": round(time.perf_counter() - t0, 1), **row}
    _merge(Path(args.out), args.label or args.section, row)
    print(f"-> {args.out} [{args.label or args.section}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
