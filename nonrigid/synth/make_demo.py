"""Regenerate the demo pair shipped in ``nonrigid/data/demo_pair.npz``.

    python -m nonrigid.synth.make_demo            # rewrites the shipped file
    python -m nonrigid.synth.make_demo --out X.npz

A procedural quadruped (fixed seed), posed by the articulated family, seen by two cameras with a
4DMatch overlap, about 4000 points per cloud (well under 1 MB compressed).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

__all__ = ["DEMO_PATH", "DEMO_SEED", "make_demo", "main"]

DEMO_PATH = Path(__file__).resolve().parents[1] / "data" / "demo_pair.npz"
DEMO_SEED = 2024


def make_demo(out: Path = DEMO_PATH, seed: int = DEMO_SEED) -> dict:
    """Write the demo pair to ``out``; returns a summary (points, overlap, family)."""
    from ..io import save_4dmatch_npz
    from .pair import make_pair
    from .presets import SynthConfig, get_preset
    from .shapes import make_creature

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    shape = make_creature(rng, "quadruped", name="demo_quadruped", extent_range=(1.4, 1.8))
    config = replace(SynthConfig(), max_points=4000, voxel=0.008)
    pair, _ = make_pair(shape, get_preset("4dmatch"), config, np.random.default_rng(np.random.SeedSequence([seed, 1])),
                        family="articulated")
    save_4dmatch_npz(out, **pair.npz_arrays(), family=np.asarray(pair.meta["family"]), shape=np.asarray(shape.name))
    return {"path": str(out), "num_src": len(pair.s_pc), "num_tgt": len(pair.t_pc), "overlap": pair.overlap,
            "family": pair.meta["family"], "bytes": Path(out).stat().st_size}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nonrigid.synth.make_demo", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEMO_PATH, help=f"output .npz (default {DEMO_PATH})")
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help=f"seed (default {DEMO_SEED})")
    args = parser.parse_args(argv)
    print(make_demo(args.out, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
