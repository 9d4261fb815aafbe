"""The command line: ``nonrigid <command> ...`` == ``python run_pipeline.py <command> ...``.

Exit codes: 0 success; 2 bad input or usage (one line on stderr naming the file and the problem,
no traceback unless ``--debug``); 1 an internal failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path

from .errors import InputError, NumericalError

__all__ = ["main", "console_main", "build_parser"]

log = logging.getLogger("nonrigid")

_CLOCK: dict | None = None
"""While :func:`main` runs: when the command started (``started``, ``main``: time.perf_counter values) and the
seconds before main (``startup``), for report.json's ``timings_s``."""


_PIPELINE_OPTIONS = ("output", "config", "seed", "device", "plugins")
"""Option groups of the commands that build a pipeline (run, eval, demo, bench)."""
_PLUGIN_COMMAND_OPTIONS = ("output", "config", "seed", "device")
"""Option groups handed to commands of plugin packages (``nonrigid.commands``, e.g. ``train``)."""


def _common(*groups: str) -> argparse.ArgumentParser:
    """A fresh parent parser with the shared options of ``groups``, so that a command accepts only what it reads
    (argparse rejects the rest with exit code 2):

    - ``output``: ``--out``, ``--quiet``, ``--debug`` (every command);
    - ``config``: ``--config``, ``--set`` (commands that resolve a config);
    - ``seed``: ``--seed``; ``device``: ``--device``;
    - ``plugins``: ``--matcher``, ``--pruner``, ``--backend``, ``--refine`` (commands that build a pipeline).
    """
    unknown = set(groups) - set(_PIPELINE_OPTIONS)
    if unknown:
        raise ValueError(f"unknown option group(s) {sorted(unknown)}; known: {', '.join(_PIPELINE_OPTIONS)}")
    parent = argparse.ArgumentParser(add_help=False)
    if "output" in groups:
        parent.add_argument("--quiet", action="store_true", help="no progress bars or summaries")
        parent.add_argument("--debug", action="store_true", help="show tracebacks")
        parent.add_argument("--out", default=None, help="output folder")
    if "config" in groups:
        parent.add_argument("--config", default=None, help="YAML config file (merged over the defaults)")
        parent.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                            help="override a config value, dotted keys, e.g. backend.levels=9 (repeatable)")
    if "plugins" in groups:
        parent.add_argument("--matcher", default=None, help="matcher plugin (none, gt, lepard-file, ...)")
        parent.add_argument("--pruner", default=None,
                            help="correspondence pruner run between match and deform (consistency, none)")
        parent.add_argument("--backend", default=None, help="back-end plugin (ndp, rigid, identity, idw)")
        parent.add_argument("--refine", default=None,
                            help="refinement after the back-end (auto: arap for a mesh source, none for a cloud; "
                                 "arap, none)")
    if "seed" in groups:
        parent.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    if "device" in groups:
        parent.add_argument("--device", default=None, help="cpu or cuda")
    return parent


def build_parser() -> argparse.ArgumentParser:
    common = _common(*_PIPELINE_OPTIONS)
    parser = argparse.ArgumentParser(prog="nonrigid", description="Non-rigid point cloud and mesh registration.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")

    p = sub.add_parser("run", parents=[common], help="register one pair",
                       description="Register one pair. A 4DMatch --pair is named <its folder>/<its file> and "
                                   "seeded as eval seeds it (pair_run_seed of that name and --seed), so its "
                                   "metrics equal the pair's row of eval's results.jsonl; --source/--target "
                                   "run with --seed as given. report.json records the seed used.")
    p.add_argument("--source", help="source mesh or cloud (.ply .obj .off .stl .pcd .xyz .npy .txt)")
    p.add_argument("--target", help="target mesh or cloud")
    p.add_argument("--pair", help="a 4DMatch .npz pair instead of --source/--target (seeded as eval seeds it)")
    p.add_argument("--out-mesh", default=None, help="name of the warped mesh file: .ply (default), .obj, .glb")
    p.add_argument("--units", default=None, choices=["auto", "m", "cm", "mm"],
                   help="units of --source/--target (default auto: metres unless the size says cm or mm; "
                        "outputs stay in these units, metrics are in metres; a --pair .npz is metres)")
    p.add_argument("--landmarks", default=None, metavar="FILE",
                   help="user landmarks: rows 'source index, target index' or 'source index, x, y, z' "
                        "(.txt .csv .npy .json; format in the README); used by the back-end and the refinement")
    p.add_argument("--no-preview", action="store_true", help="skip preview.png")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("eval", parents=[common], help="evaluate a folder of 4DMatch-format pairs (resumable)")
    p.add_argument("--data", required=True, help="folder (searched recursively), glob or .npz")
    p.add_argument("--manifest", default=None, help="text file of pair names to keep (e.g. 4DMatch-F)")
    p.add_argument("--retry-failed", action="store_true", help="rerun pairs recorded as errors")
    p.add_argument("--limit", type=int, default=None, help="only the first N pairs (sorted)")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="run only shard I of N (0 <= I < N: pairs k with k %% N == I of the sorted list) into "
                        "<out>/shard-I-of-N/; under torchrun RANK/WORLD_SIZE is the default; then --merge")
    p.add_argument("--merge", action="store_true",
                   help="merge the shard folders of --out into its results.jsonl and summary.json (give the "
                        "shards' --data, --manifest, --limit and config options)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("filter", parents=[_common("output")], help="4DMatch-F: drop near-rigid pairs")
    p.add_argument("--data", required=True, help="folder, glob or .npz of 4DMatch pairs")
    p.add_argument("--stat", default=None, choices=["mean", "median", "p90"], help="residual statistic")
    p.add_argument("--threshold", type=float, default=None, help="keep a pair when stat >= this (metres)")
    p.add_argument("--manifest", default=None, help="explicit list of pair names: keep exactly these")
    p.set_defaults(func=cmd_filter)

    p = sub.add_parser("warp", parents=[_common("output", "device")],
                       help="apply a saved deformation to points or a mesh")
    p.add_argument("--deformation", required=True, help="deformation.pt written by run")
    p.add_argument("--input", required=True, help="mesh or cloud to warp")
    p.add_argument("--output", default=None, help="output file (default: <out>/warped_<input name>)")
    p.set_defaults(func=cmd_warp)

    p = sub.add_parser("demo", parents=[common], help="the whole pipeline on the bundled sample pair")
    p.add_argument("--no-preview", action="store_true", help="skip preview.png")
    p.add_argument("--no-compare", action="store_true",
                   help="skip the second run with --matcher none that the demo prints for comparison")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bench", parents=[common], help="performance benchmarks -> bench.json")
    p.add_argument("--repeats", type=int, default=3, help="repeats per measurement (median reported)")
    p.add_argument("--testdata", default=None, help="folder of the real test data (default ../shared/testdata)")
    p.add_argument("--only", action="append", default=[], help="run only these benchmarks (ndp, ...)")
    p.add_argument("--results", action="store_true",
                   help="write the results page (RESULTS.md, results.json, plots) instead of bench.json")
    _register_bench_options(p)
    p.set_defaults(func=cmd_bench)

    from .synth.cli import register as register_synth

    register_synth(sub, [_common("output", "seed")])
    _register_plugin_commands(sub)
    return parser


def _register_plugin_commands(sub) -> None:
    """Commands contributed by plugin packages (``nonrigid.commands`` entry points, e.g. ``train``).

    Each entry point is ``register(subparsers, parents)`` (parents: parsers with the shared options a plugin
    command may read: ``--out --quiet --debug --config --set --seed --device``; one that builds a pipeline adds
    ``--matcher``/``--pruner``/``--backend`` itself) and adds its own sub-parser with a ``func(args) -> int``
    default. A plugin that fails to import is reported, not fatal.
    """
    from importlib import metadata

    for ep in sorted(metadata.entry_points(group="nonrigid.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as exc:
            p = sub.add_parser(ep.name, help=f"(unavailable: {exc})")
            p.set_defaults(func=lambda args, exc=exc, name=ep.name: _unavailable(name, exc))
            continue
        register(sub, [_common(*_PLUGIN_COMMAND_OPTIONS)])  # a fresh parent each: argparse's resolve mutates it


def _register_bench_options(parser) -> None:
    """Options of benchmarks contributed by plugin packages (``nonrigid.bench_options``: ``fn(parser)``).

    The parsed values reach every benchmark that takes ``options`` as ``vars(args)``, and the
    ``--results`` report as ``args``; nonrigid itself declares only the options all benchmarks share.
    """
    from importlib import metadata

    for ep in sorted(metadata.entry_points(group="nonrigid.bench_options"), key=lambda e: e.name):
        try:
            add = ep.load()
        except ImportError as exc:
            log.debug("bench options %s unavailable: %s", ep.name, exc)
            continue
        add(parser)


def _unavailable(name: str, exc: Exception) -> int:
    raise InputError(name, f"command unavailable: {exc}")


def _config(args, base: dict | None = None) -> dict:
    from .pipeline import resolve_config

    return resolve_config(args.config, args.overrides, matcher=args.matcher, backend=args.backend,
                          pruner=getattr(args, "pruner", None), refine=getattr(args, "refine", None), seed=args.seed,
                          device=args.device, base=base)


def _print(args, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text)


def _format_metrics(metrics: dict | None) -> str:
    if not metrics:
        return "no ground truth"
    parts = [f"EPE {metrics['EPE']:.4f} m" if metrics.get("EPE") is not None else "EPE n/a"]
    for key in ("AccS", "AccR", "Outlier", "IR", "NFMR"):
        if metrics.get(key) is not None:
            parts.append(f"{key} {metrics[key]:.1f}%")
    return ", ".join(parts)


def _run_one(args, config: dict, out: Path, source=None, target=None, pair=None, preview=True) -> dict:
    """One registration into ``out``.

    Seeds: a 4DMatch ``pair`` is loaded and seeded exactly as ``eval`` does it (named
    ``pipeline.pair_key(pair)``, run seed ``pair_run_seed(name, seed)``), so ``run --pair X`` reproduces
    X's row of ``eval``; ``source``/``target`` files run with the config seed as given. report.json
    records the seed used (``seed``) and how it was derived (``seed_derivation``).

    Timings: report.json's ``timings_s`` start with ``startup`` (from the process start to ``main``: Python and
    the imports before it; 0 unless the console script ran it: a program that calls ``main`` started earlier), ``setup`` (from
    ``main`` to a built pipeline: arguments, config, plugins, weights) and ``load`` (reading and checking the
    files), then the pipeline's stages; ``total`` runs from the start of the command to just before report.json
    is written. Progress bars (stderr) unless ``--quiet``.
    """
    import time

    from .pipeline import Pipeline, ensure_writable_dir, export_result, pair_run_seed
    from .progress import enabled
    from .runfolder import staged_run_folder

    now = time.perf_counter()
    clock = _CLOCK or {"started": now, "main": now, "startup": 0.0}
    ensure_writable_dir(out)  # fail before any work
    with staged_run_folder(out) as stage, enabled(not getattr(args, "quiet", False)):
        # locked; --out is replaced whole, or left as it was
        pipeline = Pipeline(config)
        before = {"startup": clock["startup"], "setup": time.perf_counter() - clock["main"]}
        t0 = time.perf_counter()
        loaded = pipeline.load(source, target, pair)
        if args.__dict__.get("landmarks") is not None:
            from .landmarks import attach_landmarks

            loaded = attach_landmarks(loaded, args.landmarks, "--landmarks")
        before["load"] = time.perf_counter() - t0
        if pair is not None:  # as eval seeds it
            seed = pair_run_seed(loaded.name, config["seed"])
            derivation = {"rule": "pair_run_seed(pair_key, seed)", "pair_key": loaded.name, "seed": config["seed"]}
        else:
            seed = config["seed"]
            derivation = {"rule": "seed", "seed": config["seed"]}
        result = pipeline.run(loaded, seed=seed)
        result.timings = {**before, **result.timings}
        if args.__dict__.get("out_mesh"):
            config.setdefault("export", {})["mesh_name"] = args.out_mesh
        if not preview:
            config.setdefault("export", {})["preview"] = False
        export_result(result, stage, config, extra_report={"seed_derivation": derivation}, started=clock["started"])
    return {"result": result, "pair": loaded}


def cmd_run(args) -> int:
    config = _config(args)
    if args.units is not None:
        config["normalize"] = {**config["normalize"], "units": args.units}
    out = Path(args.out or "out/run")
    if args.out_mesh is not None and Path(args.out_mesh).name != args.out_mesh:
        raise InputError("--out-mesh", "give a file name; the folder is --out")
    done = _run_one(args, config, out, args.source, args.target, args.pair, preview=not args.no_preview)
    result = done["result"]
    seconds = result.timings["total"]
    _print(args, f"{result.pair.name}: {_format_metrics(result.metrics)}; chamfer "
                 f"{result.diagnostics['chamfer_before']:.4f} -> {result.diagnostics['chamfer_after']:.4f} m; "
                 f"{seconds:.1f} s; wrote {out}/")
    return 0


def cmd_demo(args) -> int:
    from .demo import demo_pair_path

    config = _config(args)
    out = Path(args.out or "out/demo")
    done = _run_one(args, config, out, pair=str(demo_pair_path()), preview=not args.no_preview)
    result = done["result"]
    before = float(result.pair.gt_flow.norm(dim=1).mean())
    after = result.metrics["EPE"]
    _print(args, f"demo: EPE {before * 1000:.1f} mm before -> {after * 1000:.1f} mm after "
                 f"({config['matcher']['name']} + {config['backend']['name']}, "
                 f"{result.timings['total']:.1f} s); outputs in {out}/")
    if config["matcher"]["name"] != "none" and not args.no_compare:
        _print(args, _demo_comparison(config, done["pair"], after, result.diagnostics["seed"],
                                      (result.diagnostics.get("backend") or {}).get("fallback")))
    return 0


def _demo_comparison(config: dict, pair, epe: float, seed: int, fallback: str | None = None) -> str:
    """One line: the same pair and back-end with ``--matcher none`` (chamfer only), so the matches' worth is seen;
    ``fallback``: the back-end's reason for returning its chamfer-only fit instead of the matched one, if it did."""
    import copy

    from .pipeline import Pipeline

    plain = copy.deepcopy(config)
    plain["matcher"] = {"name": "none"}
    baseline = Pipeline(plain).run(pair, seed=seed).metrics["EPE"]
    ratio = epe / baseline if baseline > 0 else float("inf")
    verdict = (f"the matches made it {ratio:.2f}x worse" if ratio > 1.0 else f"the matches made it {1 / ratio:.2f}x better"
               if ratio < 1.0 else "the matches changed nothing")
    if fallback:
        verdict += f"; the back-end kept its chamfer-only fit, {fallback.removeprefix('chamfer: ')}"
    return (f"compare: --matcher none on the same pair gives EPE {baseline * 1000:.1f} mm; "
            f"{config['matcher']['name']}: {epe * 1000:.1f} mm ({verdict})")


def cmd_eval(args) -> int:
    from .evaluation import SHARD_SUMMARY, merge_shards, parse_shard, run_eval, shard_folder, shard_from_env

    if args.merge and args.shard is not None:
        raise InputError("--merge", "give either --shard I/N (run one shard) or --merge (merge them), not both")
    if args.merge and args.retry_failed:
        raise InputError("--retry-failed", "applies to a shard's run (--shard I/N), not to --merge")
    shard = parse_shard(args.shard) if args.shard is not None else None
    if shard is None and not args.merge:
        shard = shard_from_env()  # torchrun: one shard per rank, no process group
    config = _config(args)
    out = Path(args.out or "out/eval")
    if args.merge:
        summary = merge_shards(args.data, config, out, manifest=args.manifest, limit=args.limit)
        where, scope = f"{out}/summary.json", "merged: "
    else:
        if shard is not None:
            _use_local_gpu(config)
        summary = run_eval(args.data, config, out, manifest=args.manifest, retry_failed=args.retry_failed,
                           progress=not args.quiet, limit=args.limit, shard=shard)
        where, scope = f"{out}/summary.json", ""
        if shard is not None:
            where = f"{out}/{shard_folder(*shard)}/{SHARD_SUMMARY}; merge with --merge once every shard has finished"
            scope = f"shard {shard[0]}/{shard[1]}: "
    ok = summary["pairs"] - summary["failed"]
    failures = ""
    if summary["failed"]:  # the headline counts them: say how
        failures = (f" ({summary['failed_as_identity']} failed scored as identity, "
                    f"{summary['failed_unscorable']} unscorable left out)")
    _print(args, f"eval: {scope}{ok}/{summary['pairs']} pairs ok{failures}; {_format_metrics(summary)}; "
                 f"{summary['seconds_per_pair'] or 0:.2f} s/pair; wrote {where}")
    if shard is not None and summary["pairs"] == 0:  # more shards than pairs: nothing to do is not a failure
        return 0
    return 0 if ok > 0 else 1


def _use_local_gpu(config: dict) -> None:
    """Under torchrun with several GPUs, ``--device cuda`` means this process's GPU (LOCAL_RANK)."""
    import os

    import torch

    local_rank = os.environ.get("LOCAL_RANK")
    if config.get("device") == "cuda" and local_rank is not None and local_rank.isdigit() \
            and torch.cuda.device_count() > 1:
        torch.cuda.set_device(int(local_rank) % torch.cuda.device_count())


def cmd_filter(args) -> int:
    from .config import build_dataclass
    from .fourdmatch import (FilterConfig, confusion, filter_pairs, find_pairs, manifest_hash, read_manifest,
                             select_by_manifest, summarize_residuals)
    from .fsutil import write_json, write_text
    from .pipeline import ensure_writable_dir

    values = {k: v for k, v in (("stat", args.stat), ("threshold", args.threshold)) if v is not None}
    cfg = build_dataclass(FilterConfig, values, "filter")
    out = ensure_writable_dir(args.out or "out/filter")
    refs = find_pairs(args.data)
    rows = filter_pairs(refs, cfg, progress=not args.quiet)
    report: dict = {"data": str(args.data), "criterion": {"stat": cfg.stat, "threshold_m": cfg.threshold},
                    "pairs": len(rows), "residuals": summarize_residuals(rows), "rows": rows}
    if args.manifest:
        names = read_manifest(args.manifest)
        kept = [r.name for r in select_by_manifest(refs, names, args.manifest)]
        report["manifest"] = {"path": args.manifest, "hash": manifest_hash(names), "agreement": confusion(rows, names)}
    else:
        kept = [r["pair"] for r in rows if r["kept"]]
    report["kept"] = len(kept)
    write_text(out / "manifest.txt", "".join(name + "\n" for name in kept))
    write_json(out / "filter_report.json", report)
    _print(args, f"filter: kept {len(kept)} of {len(rows)} pairs; wrote {out}/manifest.txt")
    return 0


def cmd_warp(args) -> int:
    import torch

    from .export import write_geometry
    from .io import read_geometry
    from .pipeline import ensure_writable_dir
    from .types import load_deformation

    path = Path(args.deformation)
    if not path.is_file():
        raise InputError(path, "deformation file not found")
    try:
        deformation = load_deformation(path, map_location=args.device or "cpu")
    except ValueError as exc:  # load_deformation says what the file is not
        raise InputError(path, str(exc)) from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise InputError(path, f"not a readable deformation ({(str(exc).splitlines() or [''])[0]})") from None
    geometry = read_geometry(args.input)
    output = Path(args.output) if args.output else Path(args.out or "out/warp") / f"warped_{Path(args.input).name}"
    ensure_writable_dir(output.parent)
    from .pipeline import warp_points
    from .progress import enabled

    with torch.no_grad(), enabled(not args.quiet):  # in chunks, with a progress bar, as run's interpolate stage
        warped = warp_points(deformation, torch.as_tensor(geometry.points, device=args.device or "cpu"))
    if not bool(torch.isfinite(warped).all()):  # nothing non-finite is written
        raise InputError(path, f"warps {args.input} to NaN or infinite points")
    write_geometry(output, warped.cpu().numpy(), geometry.mesh)
    _print(args, f"warp: {len(geometry.points)} points -> {output}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    if args.results:
        return _run_report("results", args)
    config = _config(args)
    options = {key: value for key, value in vars(args).items() if key != "func"}
    results = run_bench(config, out=Path(args.out or "."), repeats=args.repeats, testdata=args.testdata,
                        only=args.only, quiet=args.quiet, options=options)
    _print(args, json.dumps(results, indent=2))
    return 0


def _run_report(name: str, args) -> int:
    """A report contributed by a plugin package (``nonrigid.reports`` entry point ``name``: ``fn(args) -> int``)."""
    from importlib import metadata

    found = [ep for ep in metadata.entry_points(group="nonrigid.reports") if ep.name == name]
    if not found:
        raise InputError(f"--{name}", f"no '{name}' report is installed (entry point group nonrigid.reports; "
                                      "reinstall the package: pip install -e .)")
    try:
        report = found[0].load()
    except ImportError as exc:
        raise InputError(f"--{name}", f"the '{name}' report cannot be imported ({exc})") from None
    return int(report(args) or 0)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line for the user (``warning: ...``), without Python's source line."""
    print(f"warning: {message}", file=file or sys.stderr)


_FAST_EXIT_COMMANDS = ("run", "demo")


def _exit_without_teardown(code: int) -> None:
    """End a finished ``run`` / ``demo`` of the command line now: its files are written, closed and swapped into
    ``--out``, and Python's teardown of torch, Open3D and VTK (1-1.7 s on the 2-core dev box, after report.json,
    so beyond what its ``total`` can count) does nothing for them. Returns (and the process ends normally) under
    a profiler, a debugger or coverage, which write their results at exit."""
    if sys.getprofile() is not None or sys.gettrace() is not None or "coverage" in sys.modules:
        return
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


def console_main() -> int:
    """The ``nonrigid`` console script, ``python -m nonrigid`` and ``run_pipeline.py``: :func:`main` on
    ``sys.argv``, and a finished ``run`` / ``demo`` ends the process at once (:func:`_exit_without_teardown`).
    :func:`main` itself always returns, so a program that calls it keeps running."""
    return main(None, _fast_exit=True)


def main(argv: list[str] | None = None, _fast_exit: bool = False) -> int:
    import time

    from .progress import process_seconds

    main_started = time.perf_counter()
    # the console script: count the seconds before main too, from the process start (a program that calls main()
    # started long before this command)
    before_main = (process_seconds() or 0.0) if _fast_exit else 0.0
    parser = build_parser()
    args = parser.parse_args(argv)
    global _CLOCK
    _CLOCK = {"started": main_started - before_main, "main": main_started, "startup": before_main}
    debug = getattr(args, "debug", False)
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING, format="%(levelname)s: %(message)s")
    if getattr(args, "quiet", False):
        warnings.simplefilter("ignore")
    shown_before = warnings.showwarning
    if not debug:
        warnings.showwarning = _show_warning
    try:
        code = int(args.func(args) or 0)
        if _fast_exit and code == 0 and getattr(args, "command", None) in _FAST_EXIT_COMMANDS:
            _exit_without_teardown(code)
        return code
    except InputError as exc:
        if debug:  # the traceback too, but bad input keeps its exit code
            import traceback

            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except NumericalError as exc:
        if debug:
            raise
        print(f"error: {exc} (a numerical failure; rerun with --debug for the traceback)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug:
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        print(f"internal error: {type(exc).__name__}: {first} (rerun with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        warnings.showwarning = shown_before  # main() may run inside another program (the tests)
        _CLOCK = None
