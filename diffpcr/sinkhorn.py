"""Log-domain Sinkhorn with a learnable dustbin (SuperGlue form; docs/DIFFPCR.md §R6, paper §IV-B
"Sinkhorn Projection").

One row and one column holding the dustbin score α are appended to the (B, N, M) logits. With the valid counts
n_s (rows) and n_t (columns) of each batch element and c = n_s + n_t, the row marginals are 1/c per real row and
n_t/c for the dustbin row, the column marginals 1/c per real column and n_s/c for the dustbin column. Starting from
u = v = 0, each iteration sets u = log μ − LSE_cols(Z + v), then v = log ν − LSE_rows(Z + u); the result is
exp(Z + u + v + log c), so that real rows sum to ≈ 1.

Padding: padded rows and columns get zero marginal mass and are excluded from every log-sum-exp; their output is
exactly 0 and no gradient reaches their logits (a finite sentinel stands for −inf so that neither the forward nor
the backward produces NaN). Departure from the official code: there every padded row keeps the marginal 1/c
(its mass goes to the dustbin column); here padded rows and columns carry no mass at all.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

__all__ = ["log_sinkhorn", "Sinkhorn"]


def _sentinel(dtype: torch.dtype) -> float:
    # Finite stand-in for −inf: a sum of three of them is still finite, and exp(sentinel − any finite max) = 0.
    return torch.finfo(dtype).min / 8


def log_sinkhorn(
    logits: torch.Tensor,
    dustbin: torch.Tensor | float,
    src_mask: Optional[torch.Tensor] = None,
    tgt_mask: Optional[torch.Tensor] = None,
    iters: int = 3,
    keep_dustbin: bool = False,
) -> torch.Tensor:
    """Sinkhorn projection of matching logits with a dustbin row and column.

    Args:
        logits: (B, N, M) float scores; entries at padded rows or columns may hold anything (−inf included).
        dustbin: scalar α (a 0-dim tensor or a float), the score of every dustbin entry.
        src_mask: (B, N) bool, True = valid row; None = all valid.
        tgt_mask: (B, M) bool, True = valid column; None = all valid.
        iters: Sinkhorn iterations (≥ 0).
        keep_dustbin: return (B, N+1, M+1) with the dustbin row/column last instead of (B, N, M).

    Returns:
        The assignment exp(Z + u + v + log c) in [0, ∞) (≤ 1 in practice), zero at padded entries; a batch
        element without a valid row or column is all zeros.
    """
    if logits.ndim != 3:
        raise ValueError(f"log_sinkhorn expects logits (B, N, M), got {tuple(logits.shape)}")
    b, n, m = logits.shape
    if src_mask is None:
        src_mask = torch.ones(b, n, dtype=torch.bool, device=logits.device)
    if tgt_mask is None:
        tgt_mask = torch.ones(b, m, dtype=torch.bool, device=logits.device)
    if src_mask.shape != (b, n) or tgt_mask.shape != (b, m):
        raise ValueError(f"log_sinkhorn expects masks {(b, n)} and {(b, m)}, got {tuple(src_mask.shape)} and "
                         f"{tuple(tgt_mask.shape)}")
    if int(iters) < 0:
        raise ValueError(f"log_sinkhorn needs iters >= 0, got {iters}")
    dtype, device = logits.dtype, logits.device
    neg = _sentinel(dtype)
    alpha = torch.as_tensor(dustbin, dtype=dtype, device=device)

    ones_b = torch.ones(b, 1, dtype=torch.bool, device=device)
    row_valid = torch.cat([src_mask, ones_b], 1)  # (B, N+1), the dustbin row is always there
    col_valid = torch.cat([tgt_mask, ones_b], 1)  # (B, M+1)
    valid = row_valid[:, :, None] & col_valid[:, None, :]  # (B, N+1, M+1)

    z = torch.cat([
        torch.cat([logits, alpha.expand(b, n, 1)], 2),
        alpha.expand(b, 1, m + 1),
    ], 1)  # (B, N+1, M+1)
    z = torch.where(valid, z.clamp_min(neg), torch.full_like(z, neg))

    n_s = src_mask.sum(1).to(dtype)  # (B,)
    n_t = tgt_mask.sum(1).to(dtype)
    empty = (n_s == 0) | (n_t == 0)
    log_c = (n_s + n_t).clamp_min(1).log()  # (B,)
    log_mu = torch.cat([(-log_c)[:, None].expand(b, n), (n_t.clamp_min(1).log() - log_c)[:, None]], 1)  # (B, N+1)
    log_nu = torch.cat([(-log_c)[:, None].expand(b, m), (n_s.clamp_min(1).log() - log_c)[:, None]], 1)  # (B, M+1)
    neg_row = torch.full_like(log_mu, neg)
    neg_col = torch.full_like(log_nu, neg)

    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(int(iters)):
        u = torch.where(row_valid, log_mu - torch.logsumexp(z + v[:, None, :], dim=2), neg_row)
        v = torch.where(col_valid, log_nu - torch.logsumexp(z + u[:, :, None], dim=1), neg_col)

    out = (z + u[:, :, None] + v[:, None, :] + log_c[:, None, None]).exp()
    out = torch.where(valid & ~empty[:, None, None], out, torch.zeros_like(out))
    return out if keep_dustbin else out[:, :n, :m]


class Sinkhorn(nn.Module):
    """Owns the learnable dustbin score α; ``forward`` is :func:`log_sinkhorn` with it."""

    def __init__(self, iters: int = 3, dustbin_init: float = 1.0):
        super().__init__()
        self.iters = int(iters)
        self.dustbin = nn.Parameter(torch.tensor(float(dustbin_init)))

    def forward(self, logits, src_mask=None, tgt_mask=None, keep_dustbin: bool = False) -> torch.Tensor:
        """(B, N, M) logits and (B, N), (B, M) masks → (B, N, M) assignment (see :func:`log_sinkhorn`)."""
        return log_sinkhorn(logits, self.dustbin, src_mask, tgt_mask, self.iters, keep_dustbin)
