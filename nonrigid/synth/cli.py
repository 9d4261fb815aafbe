"""The ``synth`` and ``convert`` subcommands (registered by the main CLI).

``register(subparsers)`` adds both parsers and sets ``func(args) -> int`` on each. Options the
main CLI shares across commands (``--out``, ``--seed``, ``--quiet``) are added here only when the
parser does not have them yet, and the parsers resolve option conflicts in favour of the later
definition, so the main CLI may add its common options before (``parents=``) or after.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run_synth", "run_convert_depth", "run_convert_meshes"]


def _has(parser: argparse.ArgumentParser, option: str) -> bool:
    return option in parser._option_string_actions  # argparse keeps no public lookup


def _add_common(parser: argparse.ArgumentParser, out_help: str, suppress: bool = False) -> None:
    default = argparse.SUPPRESS if suppress else None
    if not _has(parser, "--out"):
        parser.add_argument("--out", default=default, help=out_help)
    if not _has(parser, "--seed"):
        parser.add_argument("--seed", type=int, default=argparse.SUPPRESS if suppress else 0, help="random seed (default 0)")
    if not _has(parser, "--quiet"):
        parser.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS if suppress else False,
                            help="no progress bar")


def register(subparsers, parents=()) -> None:
    """Add ``synth`` and ``convert {depth,meshes}`` to an argparse subparsers object."""
    from .presets import PRESETS, SynthConfig

    defaults = SynthConfig()
    synth = subparsers.add_parser(
        "synth", parents=list(parents), conflict_handler="resolve",
        help="generate synthetic 4DMatch-format pairs with exact ground truth",
        description="Deform procedural creatures (or your meshes), render two virtual depth cameras and "
                    "write DIR/<split>/<shape>/cam1_XXXX_cam2_YYYY.npz plus DIR/MANIFEST.json.",
    )
    _add_common(synth, "output folder (required)")
    synth.add_argument("--n", type=int, required=True, help="number of pairs")
    synth.add_argument("--preset", choices=sorted(PRESETS), default="4dmatch",
                       help="overlap range: 4dmatch 45-92%%, 4dlomatch 15-45%% (default 4dmatch)")
    synth.add_argument("--meshes", action="append", metavar="GLOB_OR_DIR",
                       help="use these mesh files instead of procedural creatures (folder, glob or file; repeatable)")
    synth.add_argument("--with-procedural", action="store_true", help="with --meshes: add procedural creatures too")
    synth.add_argument("--no-bundled", action="store_true", help="leave out the meshes bundled with pyvista")
    synth.add_argument("--workers", type=int, default=2, help="processes (default 2; 1 = in this process)")
    synth.add_argument("--noise", type=float, default=0.0, metavar="SIGMA", help="depth noise sigma in metres (default 0)")
    synth.add_argument("--missing", type=float, default=0.0, metavar="P", help="share of pixels dropped, in blobs (default 0)")
    synth.add_argument("--max-points", type=int, default=defaults.max_points,
                       help=f"cap on points per cloud (default {defaults.max_points})")
    synth.add_argument("--voxel", type=float, default=defaults.voxel,
                       help=f"subsampling voxel in metres (default {defaults.voxel})")
    synth.add_argument("--amplitude", type=float, default=defaults.amplitude, help="deformation amplitude multiplier (default 1)")
    synth.add_argument("--splits", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                       help="shares of SHAPES per split (default 0.8 0.1 0.1)")
    synth.add_argument("--only-split", action="append", choices=["train", "val", "test"], default=None,
                       help="write only this split's pairs, identical to those of a full run (repeatable)")
    synth.set_defaults(func=run_synth)

    convert = subparsers.add_parser(
        "convert", parents=list(parents), conflict_handler="resolve",
        help="convert real scans (depth PNGs, mesh sequences) into 4DMatch-format pairs",
    )
    kinds = convert.add_subparsers(dest="convert_kind", metavar="{depth,meshes}")
    depth = kinds.add_parser("depth", conflict_handler="resolve", help="two 16-bit depth PNGs (mm) -> a pair",
                             description="Back-project two depth frames into a 4DMatch pair (flow = 0 and "
                                         "has_gt_flow = False unless --flow is given).")
    _add_common(depth, "output .npz (or a folder)", suppress=True)
    depth.add_argument("--src-depth", required=True, help="source depth PNG (uint16 millimetres)")
    depth.add_argument("--tgt-depth", required=True, help="target depth PNG (uint16 millimetres)")
    depth.add_argument("--intrinsics", required=True, help="3x3 intrinsics text file (e.g. cam1intr.txt)")
    depth.add_argument("--tgt-intrinsics", help="target camera intrinsics when it differs")
    depth.add_argument("--src-extrinsics", help="source camera-to-world 4x4 (e.g. cam1extr.txt)")
    depth.add_argument("--tgt-extrinsics", help="target camera-to-world 4x4 (e.g. cam2extr.txt)")
    depth.add_argument("--flow", help="scene-flow EXR aligned with the source depth (needs OpenEXR)")
    depth.add_argument("--matches", help="a Lepard match export to copy beside the pair")
    depth.add_argument("--depth-scale", type=float, default=1000.0, help="stored depth units per metre (default 1000 = mm)")
    depth.add_argument("--voxel", type=float, default=0.0, help="keep one pixel per voxel of this size, metres (default 0 = all)")
    depth.set_defaults(func=run_convert_depth)

    meshes = kinds.add_parser("meshes", conflict_handler="resolve", help="two poses of one mesh (same vertex order) -> a pair",
                              description="Full-shape pair (flow = B - A) or, with --views, two rendered partial scans "
                                          "with exact ground truth.")
    _add_common(meshes, "output .npz (or a folder)", suppress=True)
    meshes.add_argument("mesh_a", metavar="A", help="source mesh")
    meshes.add_argument("mesh_b", metavar="B", help="target mesh (same vertex order as A)")
    meshes.add_argument("--views", action="store_true", help="render partial views instead of full shapes")
    meshes.add_argument("--preset", choices=sorted(PRESETS), default="4dmatch", help="overlap range for --views")
    meshes.add_argument("--extent", type=float, help="rescale both meshes so A's largest side is this many metres")
    meshes.set_defaults(func=run_convert_meshes)
    convert.set_defaults(func=_convert_usage(convert))


def _convert_usage(parser):
    def run(args) -> int:
        parser.print_usage(sys.stderr)
        print(f"{parser.prog}: error: choose 'depth' or 'meshes'", file=sys.stderr)
        return 2

    return run


def _require_out(args) -> Path:
    from ..errors import InputError

    out = getattr(args, "out", None)
    if not out:
        raise InputError("--out", "is required")
    return Path(out)


def run_synth(args) -> int:
    """Handler of ``synth``."""
    from dataclasses import replace

    from ..errors import InputError
    from .dataset import MANIFEST_NAME, generate
    from .presets import SynthConfig

    out = _require_out(args)
    try:
        config = replace(SynthConfig(), max_points=args.max_points, voxel=args.voxel, amplitude=args.amplitude,
                         min_points=min(SynthConfig().min_points, args.max_points))
    except ValueError as exc:
        raise InputError("--max-points/--voxel/--amplitude", str(exc).removeprefix("SynthConfig: ")) from None
    meshes = args.meshes
    rows = generate(
        out, args.n, preset=args.preset, seed=getattr(args, "seed", 0) or 0, meshes=meshes, workers=args.workers,
        splits=tuple(args.splits), noise=args.noise, missing=args.missing, progress=not getattr(args, "quiet", False),
        config=config, procedural=(True if args.with_procedural else None) if meshes else None,
        bundled=False if args.no_bundled else None, only_splits=args.only_split,
    )
    if not getattr(args, "quiet", False):
        print(f"wrote {len(rows)} pairs and {out / MANIFEST_NAME}")
    return 0


def run_convert_depth(args) -> int:
    """Handler of ``convert depth``."""
    from ..convert import convert_depth

    path = convert_depth(
        args.src_depth, args.tgt_depth, args.intrinsics, _require_out(args), tgt_intrinsics=args.tgt_intrinsics,
        src_extrinsics=args.src_extrinsics, tgt_extrinsics=args.tgt_extrinsics, flow=args.flow, matches=args.matches,
        depth_scale=args.depth_scale, voxel=args.voxel, seed=getattr(args, "seed", 0) or 0,
    )
    if not getattr(args, "quiet", False):
        print(f"wrote {path}")
        if args.flow is None:
            print("note: no --flow given: the pair has s2t_flow = 0 and has_gt_flow = False (register it, do not evaluate it)")
        if args.matches is not None:
            lepard = path.with_name(f"{path.stem}_lepard.npz")
            print(f"matches copied to {lepard}; use them with --matcher lepard-file --set matcher.path={lepard}")
    return 0


def run_convert_meshes(args) -> int:
    """Handler of ``convert meshes``."""
    from ..convert import convert_meshes

    path = convert_meshes(args.mesh_a, args.mesh_b, _require_out(args), views=args.views, preset=args.preset,
                          seed=getattr(args, "seed", 0) or 0, extent=args.extent)
    if not getattr(args, "quiet", False):
        print(f"wrote {path}")
    return 0
