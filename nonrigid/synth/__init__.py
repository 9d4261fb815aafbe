"""Synthetic 4DMatch-style pairs with exact ground truth (see docs/DATA.md).

A shape (procedural creature, bundled or user mesh) is deformed by a known smooth motion
(articulated skinning, an embedded deformation graph, or bend/twist, plus a rigid motion), two
virtual depth cameras see the source and the deformed target, and every source point's flow is
the same barycentric point on the deformed triangle. ``generate`` writes a whole dataset.
"""

from .dataset import MANIFEST_NAME, SPLITS, generate
from .pair import SynthFailure, make_pair
from .presets import PRESETS, Preset, SynthConfig, get_preset, preset

__all__ = [
    "generate",
    "make_pair",
    "SynthFailure",
    "SynthConfig",
    "Preset",
    "PRESETS",
    "preset",
    "get_preset",
    "SPLITS",
    "MANIFEST_NAME",
]
