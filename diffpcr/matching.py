"""Position-enhanced matching logits and their Sinkhorn projection (paper Eq. init_matching; docs/DIFFPCR.md §R6).

    S_ij = ⟨Θ(p̂_i) W_P f_i, Θ(q̂_j) W_Q g_j⟩ / √d

Paper default: separate W_P and W_Q and the scale 1/√d. ``compat_official=True`` gives the shipped code: W_P on
both sides (its W_Q exists but is unused) and the scale 1/d (each side divided by √d) (§R12 #8, #9).
The W_Q parameter exists in both modes so that official state dicts load either way.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import nn

from .rotary import RotaryEncoding, rotate
from .sinkhorn import Sinkhorn

__all__ = ["MatchOutput", "MatchingHead", "matching_logits"]


class MatchOutput(NamedTuple):
    """matrix: (B, N, M) Sinkhorn assignment in [0, 1], dustbin dropped, 0 at padding; logits: (B, N, M) S."""

    matrix: torch.Tensor
    logits: torch.Tensor


def matching_logits(src_feats: torch.Tensor, tgt_feats: torch.Tensor, scale: float) -> torch.Tensor:
    """S = scale · src_feats @ tgt_featsᵀ: (B, N, d), (B, M, d) → (B, N, M)."""
    if src_feats.ndim != 3 or tgt_feats.ndim != 3 or src_feats.shape[0] != tgt_feats.shape[0] \
            or src_feats.shape[-1] != tgt_feats.shape[-1]:
        raise ValueError(f"matching_logits expects (B, N, d) and (B, M, d), got {tuple(src_feats.shape)} and "
                         f"{tuple(tgt_feats.shape)}")
    return torch.einsum("bnc,bmc->bnm", src_feats, tgt_feats) * scale


class MatchingHead(nn.Module):
    """W_P, W_Q and a Sinkhorn with its own dustbin.

    Args:
        d: feature width; sinkhorn_iters: Sinkhorn iterations; dustbin_init: initial dustbin score;
        compat_official: shared W_P and 1/d instead of separate W_Q and 1/√d.
    """

    def __init__(self, d: int, sinkhorn_iters: int = 3, dustbin_init: float = 1.0, compat_official: bool = False):
        super().__init__()
        self.d = int(d)
        self.compat_official = bool(compat_official)
        self.src_proj = nn.Linear(d, d, bias=False)  # W_P
        self.tgt_proj = nn.Linear(d, d, bias=False)  # W_Q (unused in compat mode, as in the official code)
        self.sinkhorn = Sinkhorn(sinkhorn_iters, dustbin_init)
        for p in (self.src_proj.weight, self.tgt_proj.weight):
            nn.init.xavier_uniform_(p)

    def logits(
        self,
        src_feats: torch.Tensor,
        tgt_feats: torch.Tensor,
        src_pe: Optional[RotaryEncoding],
        tgt_pe: Optional[RotaryEncoding],
    ) -> torch.Tensor:
        """S (B, N, M) from features (B, N, d), (B, M, d) and the rotary encodings of p̂ and q̂ (or None)."""
        a = self.src_proj(src_feats)
        bq = (self.src_proj if self.compat_official else self.tgt_proj)(tgt_feats)
        if (src_pe is None) != (tgt_pe is None):
            raise ValueError("MatchingHead needs both positional encodings or neither")
        if src_pe is not None:
            a = rotate(a, src_pe)
            bq = rotate(bq, tgt_pe)
        scale = 1.0 / self.d if self.compat_official else 1.0 / math.sqrt(self.d)
        return matching_logits(a, bq, scale)

    def forward(self, src_feats, tgt_feats, src_pe, tgt_pe, src_mask=None, tgt_mask=None) -> MatchOutput:
        """MatchOutput(matrix = Sinkhorn(S) with the dustbin dropped, logits = S)."""
        s = self.logits(src_feats, tgt_feats, src_pe, tgt_pe)
        return MatchOutput(self.sinkhorn(s, src_mask, tgt_mask), s)
