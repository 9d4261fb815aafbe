"""Typed values of the Diff-PCR backbone: what the KPConv backbone hands to the matching heads.

Padded batches follow the package contract (docs/DIFFPCR.md): ``(B, N, 3)`` points with a ``(B, N)`` bool
mask, True = a real node; padded rows are zeros.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["CoarseFeatures"]


class CoarseFeatures(NamedTuple):
    """Coarse nodes ("superpoints" P̂, Q̂) and their backbone features, padded per batch element.

    Fields:
        src_points: (B, N, 3) source coarse nodes (level ``coarse_level`` of the grid pyramid), zeros where padded.
        tgt_points: (B, M, 3) target coarse nodes, zeros where padded.
        src_feats: (B, N, d) source node features, zeros where padded.
        tgt_feats: (B, M, d) target node features, zeros where padded.
        src_mask: (B, N) bool, True for real source nodes (the first ``n_b`` rows of element b).
        tgt_mask: (B, M) bool, True for real target nodes.
        src_input_lengths: (B,) int64 number of input (level-0) source points per element.
        tgt_input_lengths: (B,) int64 number of input (level-0) target points per element.

    Node order inside an element is the order of the grid subsampling (voxel keys ascending); it is the
    same order as ``KPBatch.points[coarse_level]`` restricted to that cloud.
    """

    src_points: torch.Tensor
    tgt_points: torch.Tensor
    src_feats: torch.Tensor
    tgt_feats: torch.Tensor
    src_mask: torch.Tensor
    tgt_mask: torch.Tensor
    src_input_lengths: torch.Tensor
    tgt_input_lengths: torch.Tensor
