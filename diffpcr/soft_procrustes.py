"""Soft Procrustes: a rigid fit from the top-K entries of a soft matching matrix (docs/DIFFPCR.md §R7; paper
Eqs. for p̄, q̄, H, R, t in §IV-B "Weighted SVD").

K = int(max(N, M) · sample_rate) entries of the flattened (N·M) matrix are taken with ``topk`` (the official code
sorts all N·M values: same result up to ties, §R12 #6); entries ranked beyond a batch element's own
int(max(n_s, n_t) · sample_rate) and padded entries get weight 0. The weights w are normalised by (Σ|w| + eps) and
fed to ``nonrigid.ops.procrustes.weighted_procrustes`` (batched float64 SVD on the input's device, det-corrected,
§R12 #7), whose centroids are the exact weighted means of the paper. A fit whose condition number σ_max/σ_min of H
is ≥ ``max_condition_num`` (or that is numerically degenerate) is replaced by (I, 0) by masking, with no host
synchronisation and no exception.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from nonrigid.ops.procrustes import weighted_procrustes

__all__ = ["SoftProcrustesResult", "soft_procrustes", "warp_points"]


class SoftProcrustesResult(NamedTuple):
    """Rigid fit src → tgt: tgt ≈ rot @ src + trans.

    rot: (B, 3, 3) and trans: (B, 3), gated: (I, 0) where ``degenerate``.
    degenerate: (B,) bool, True where the condition number reached the gate or the fit was numerically unusable.
    condition_number: (B,) σ_max/σ_min of the weighted cross-covariance (inf when degenerate).
    raw_rot: (B, 3, 3) and raw_trans: (B, 3), the same fit without the condition gate (identity rotation only
        where the SVD input was unusable); the official warping loss uses this one.
    """

    rot: torch.Tensor
    trans: torch.Tensor
    degenerate: torch.Tensor
    condition_number: torch.Tensor
    raw_rot: torch.Tensor
    raw_trans: torch.Tensor


def soft_procrustes(
    matrix: torch.Tensor,
    src_points: torch.Tensor,
    tgt_points: torch.Tensor,
    src_mask: Optional[torch.Tensor] = None,
    tgt_mask: Optional[torch.Tensor] = None,
    max_condition_num: float = 40.0,
    sample_rate: float = 1.0,
    weight_eps: float = 1e-4,
) -> SoftProcrustesResult:
    """Weighted Kabsch on the K largest entries of a soft correspondence matrix.

    Args:
        matrix: (B, N, M) non-negative confidences (e.g. a Sinkhorn output, dustbin dropped).
        src_points: (B, N, 3) source nodes P̂; tgt_points: (B, M, 3) target nodes Q̂.
        src_mask: (B, N) bool, tgt_mask: (B, M) bool, True = valid; None = all valid.
        max_condition_num: gate; cond ≥ this → (I, 0) (0 disables every warp, as in the 3DMatch test yaml).
        sample_rate: K = int(max(N, M) · sample_rate) (official 1.0).
        weight_eps: w̄ = w / (Σ|w| + eps).

    Returns:
        SoftProcrustesResult in the dtype of ``src_points``; differentiable in matrix and points where the fit
        is not degenerate.
    """
    if matrix.ndim != 3 or src_points.ndim != 3 or tgt_points.ndim != 3:
        raise ValueError(f"soft_procrustes expects matrix (B, N, M), points (B, N, 3) and (B, M, 3), got "
                         f"{tuple(matrix.shape)}, {tuple(src_points.shape)}, {tuple(tgt_points.shape)}")
    b, n, m = matrix.shape
    if src_points.shape != (b, n, 3) or tgt_points.shape != (b, m, 3):
        raise ValueError(f"soft_procrustes expects points {(b, n, 3)} and {(b, m, 3)} for a matrix {(b, n, m)}, got "
                         f"{tuple(src_points.shape)} and {tuple(tgt_points.shape)}")
    device = matrix.device
    if src_mask is None:
        src_mask = torch.ones(b, n, dtype=torch.bool, device=device)
    if tgt_mask is None:
        tgt_mask = torch.ones(b, m, dtype=torch.bool, device=device)
    if src_mask.shape != (b, n) or tgt_mask.shape != (b, m):
        raise ValueError(f"soft_procrustes expects masks {(b, n)} and {(b, m)}, got {tuple(src_mask.shape)} and "
                         f"{tuple(tgt_mask.shape)}")

    k = max(1, min(int(max(n, m) * sample_rate), n * m))
    valid = (src_mask[:, :, None] & tgt_mask[:, None, :]).flatten(1)  # (B, N·M)
    flat = matrix.flatten(1)
    # Padded entries rank last; their weight is zeroed below whatever their value.
    ranked = torch.where(valid, flat, torch.full_like(flat, float("-inf")))
    _, idx = torch.topk(ranked.detach(), k, dim=1)  # (B, K)
    w = flat.gather(1, idx)  # (B, K), differentiable in the matrix
    own_k = (torch.maximum(src_mask.sum(1), tgt_mask.sum(1)).to(torch.float64) * sample_rate).long()  # (B,)
    keep = (torch.arange(k, device=device)[None, :] < own_k[:, None]) & valid.gather(1, idx)
    w = torch.where(keep, w, torch.zeros_like(w))
    w = w / (w.abs().sum(1, keepdim=True) + weight_eps)

    src_sel = src_points.gather(1, (idx // m)[..., None].expand(b, k, 3))  # (B, K, 3)
    tgt_sel = tgt_points.gather(1, (idx % m)[..., None].expand(b, k, 3))
    fit = weighted_procrustes(src_sel, tgt_sel, w.to(src_points.dtype), warn=False)

    # NaN-safe gate: ``not (cond < max)`` also catches NaN.
    bad = fit.degenerate | ~(fit.condition_number < max_condition_num)
    eye = torch.eye(3, dtype=fit.rot.dtype, device=device).expand_as(fit.rot)
    rot = torch.where(bad[:, None, None], eye, fit.rot)
    trans = torch.where(bad[:, None], torch.zeros_like(fit.trans), fit.trans)
    raw_rot = torch.where(fit.degenerate[:, None, None], eye, fit.rot)
    raw_trans = torch.where(fit.degenerate[:, None], torch.zeros_like(fit.trans), fit.trans)
    return SoftProcrustesResult(rot, trans, bad, fit.condition_number, raw_rot, raw_trans)


def warp_points(points: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """Rigid warp W(p) = R p + t: points (B, N, 3), rot (B, 3, 3), trans (B, 3) → (B, N, 3)."""
    if points.ndim != 3 or points.shape[-1] != 3 or rot.shape != (points.shape[0], 3, 3) or trans.shape != (points.shape[0], 3):
        raise ValueError(f"warp_points expects points (B, N, 3), rot (B, 3, 3), trans (B, 3), got {tuple(points.shape)}, "
                         f"{tuple(rot.shape)}, {tuple(trans.shape)}")
    return points @ rot.transpose(1, 2).to(points.dtype) + trans[:, None, :].to(points.dtype)
