"""Typed configuration of the Diff-PCR matcher: one dataclass per component, presets, yaml-safe dicts.

Every weight and threshold used by a module or a loss is a field here (docs/DIFFPCR.md, "config").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = ["BackboneConfig"]


@dataclass
class BackboneConfig:
    """KPConv-FPN backbone and its preprocessing (grid subsampling, radius neighbours)."""

    first_subsampling_dl: float = 0.01
    """Grid size of the first subsampling level, in metres (paper: 0.01)."""
    num_levels: int = 4
    """Number of encoder levels (each level doubles the grid size)."""
    coarse_level: int = 2
    """Index of the level whose nodes are the coarse superpoints P̂, Q̂."""
    conv_radius: float = 2.5
    """KPConv neighbourhood radius, in units of the level's grid size."""
    kp_extent: float = 2.0
    """Kernel point influence extent, in units of the level's grid size."""
    num_kernel_points: int = 15
    """Kernel points per KPConv."""
    first_feats: int = 128
    """Width of the first convolution block (4DMatch: 128, then 256)."""
    feature_dim: int = 528
    """Coarse feature width d fed to the transformer (divisible by 6 and by the number of heads)."""
    neighbour_limits: list[int] | None = None
    """Per-level cap on radius neighbours; None = calibrate from data."""
    max_points: int = 30000
    """Cap on input points per cloud (random subset above it)."""
