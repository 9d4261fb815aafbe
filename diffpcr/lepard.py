"""Lepard-style initial matcher: the repositioning transformer with its matching heads (docs/DIFFPCR.md §R3).

Layers (default) [self, cross, positioning, self, cross], each attention layer with its own weights. A
positioning layer has its own matching head: Sinkhorn matrix → soft Procrustes (top-K, cond gate) → the source
positional encoding is re-computed at R·p + t where the gate passed (kept where it did not, since the gated fit
is (I, 0) there); the target encoding is unchanged. After the layers, a final matching head gives the coarse
matrix (Sinkhorn with dustbin) and a final soft Procrustes gives (R, t) for the warping loss L_W. The rotary
encoding is re-applied inside every attention and matching step (``entangled False``). This matrix is the
backbone's matching matrix: the `oneshot` matcher and the "backbone" start of the sampler (paper: "E^T from a
reliable matching matrix predicted by the backbone").
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .config import TransformerConfig
from .matching import MatchingHead
from .rotary import check_rotary_dim, rotary_encoding
from .soft_procrustes import soft_procrustes, warp_points
from .transformer import InterleavedTransformer
from .types import CoarseFeatures

__all__ = ["PositioningOutput", "InitialMatch", "LepardHead", "RepositioningTransformer", "check_coarse"]


class PositioningOutput(NamedTuple):
    """One positioning layer: matrix (B, N, M) of its matching head; rot (B, 3, 3), trans (B, 3) its fit without
    the condition gate (for an optional warping loss); degenerate (B,) True where the gate kept the old encoding."""

    matrix: torch.Tensor
    rot: torch.Tensor
    trans: torch.Tensor
    degenerate: torch.Tensor


class InitialMatch(NamedTuple):
    """Output of the Lepard head.

    matrix: (B, N, M) Sinkhorn assignment in [0, 1], dustbin dropped, 0 at padding.
    logits: (B, N, M) final matching logits S.
    rot: (B, 3, 3), trans: (B, 3): final soft-Procrustes fit source → target, without the condition gate
        (the official warping loss uses this one; identity only where the SVD input was unusable).
    src_feats: (B, N, d), tgt_feats: (B, M, d): transformer output features.
    degenerate: (B,) bool, True where the final fit failed the condition gate (cond ≥ max_condition_num).
    positioning: one PositioningOutput per positioning layer. Lepard supervises them with the same focal and
        warping losses; the Diff-Reg code has that commented out (it resumes from a trained Lepard checkpoint),
        which would leave a freshly initialised positioning head untrained (``LossConfig.positioning_weight``).
    """

    matrix: torch.Tensor
    logits: torch.Tensor
    rot: torch.Tensor
    trans: torch.Tensor
    src_feats: torch.Tensor
    tgt_feats: torch.Tensor
    degenerate: torch.Tensor
    positioning: tuple = ()


def check_coarse(coarse: CoarseFeatures, d: int, where: str) -> None:
    """ValueError naming the shapes when ``coarse`` does not follow the CoarseFeatures contract for width d."""
    b, n = coarse.src_points.shape[:2]
    m = coarse.tgt_points.shape[1]
    expect = {
        "src_points": (b, n, 3), "tgt_points": (b, m, 3), "src_feats": (b, n, d), "tgt_feats": (b, m, d),
        "src_mask": (b, n), "tgt_mask": (b, m),
    }
    for name, shape in expect.items():
        got = tuple(getattr(coarse, name).shape)
        if got != shape:
            raise ValueError(f"{where}: CoarseFeatures.{name} should be {shape}, got {got}")
    if coarse.src_mask.dtype != torch.bool or coarse.tgt_mask.dtype != torch.bool:
        raise ValueError(f"{where}: CoarseFeatures masks must be bool, got {coarse.src_mask.dtype}, {coarse.tgt_mask.dtype}")


class LepardHead(nn.Module):
    """The repositioning transformer + final matching head + final soft Procrustes (training branch and
    `oneshot` matcher). ``forward(coarse: CoarseFeatures) -> InitialMatch``."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        check_rotary_dim(cfg.feature_dim)
        self.cfg = cfg
        d = cfg.feature_dim
        # Consecutive attention layers form one InterleavedTransformer; each positioning layer splits them.
        self.blocks = nn.ModuleList()
        self.positioning = nn.ModuleList()
        run: list[str] = []
        self._plan: list[tuple[str, int]] = []
        for kind in list(cfg.layer_types) + ["positioning_end"]:
            if kind in ("self", "cross"):
                run.append(kind)
                continue
            if run:
                self._plan.append(("block", len(self.blocks)))
                self.blocks.append(InterleavedTransformer(d, cfg.n_heads, run))
                run = []
            if kind == "positioning":
                self._plan.append(("positioning", len(self.positioning)))
                self.positioning.append(self._head())
            elif kind != "positioning_end":
                raise ValueError(f"LepardHead: unknown layer type {kind!r}")
        self.final = self._head()

    def _head(self) -> MatchingHead:
        c = self.cfg
        return MatchingHead(c.feature_dim, c.sinkhorn_iters, c.dustbin_init, c.compat_official)

    def _fit(self, matrix, coarse):
        c = self.cfg
        return soft_procrustes(matrix, coarse.src_points, coarse.tgt_points, coarse.src_mask, coarse.tgt_mask,
                               c.max_condition_num, c.topk_sample_rate, c.procrustes_weight_eps)

    def forward(self, coarse: CoarseFeatures) -> InitialMatch:
        c = self.cfg
        check_coarse(coarse, c.feature_dim, "LepardHead")
        d = c.feature_dim
        src, tgt = coarse.src_feats, coarse.tgt_feats
        src_pe = rotary_encoding(coarse.src_points, d, c.rotary_voxel, c.rotary_base)
        tgt_pe = rotary_encoding(coarse.tgt_points, d, c.rotary_voxel, c.rotary_base)
        positioning = []
        for kind, i in self._plan:
            if kind == "block":
                src, tgt = self.blocks[i](src, tgt, src_pe, tgt_pe, coarse.src_mask, coarse.tgt_mask)
            else:
                out = self.positioning[i](src, tgt, src_pe, tgt_pe, coarse.src_mask, coarse.tgt_mask)
                fit = self._fit(out.matrix, coarse)
                positioning.append(PositioningOutput(out.matrix, fit.raw_rot, fit.raw_trans, fit.degenerate))
                # The gated fit is (I, 0) where cond ≥ max: the encoding is then unchanged (§R3).
                warped = warp_points(coarse.src_points, fit.rot.detach(), fit.trans.detach())
                src_pe = rotary_encoding(warped, d, c.rotary_voxel, c.rotary_base)
        out = self.final(src, tgt, src_pe, tgt_pe, coarse.src_mask, coarse.tgt_mask)
        fit = self._fit(out.matrix, coarse)
        return InitialMatch(out.matrix, out.logits, fit.raw_rot, fit.raw_trans, src, tgt, fit.degenerate,
                            tuple(positioning))


RepositioningTransformer = LepardHead  # the contract's other name for the same module
