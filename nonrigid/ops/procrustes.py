"""Weighted rigid Procrustes (Kabsch), batched, reflection-safe and defined on degenerate input."""

from __future__ import annotations

import warnings
from typing import NamedTuple, Optional

import torch

__all__ = ["ProcrustesResult", "weighted_procrustes"]


class ProcrustesResult(NamedTuple):
    """Best rigid motion src -> tgt: ``tgt ≈ src @ rot.transpose(-1, -2) + trans[..., None, :]``.

    Fields (leading batch dims ``...`` as in the input; the input dtype and device):
        rot: (..., 3, 3) proper rotation, det = +1.
        trans: (..., 3).
        degenerate: (...) bool, True where the motion is not unique or the input was unusable (total
            weight ≤ eps, fewer than 3 non-collinear weighted points, a non-finite value); there
            rot = I and trans = weighted centroid difference (zero when that is undefined).
        condition_number: (...) σ_max / σ_min of the 3×3 weighted cross-covariance; inf when
            σ_min = 0 (planar or degenerate input), which is where the fit becomes sensitive.
    """

    rot: torch.Tensor
    trans: torch.Tensor
    degenerate: torch.Tensor
    condition_number: torch.Tensor


# Rank test on the cross-covariance: σ₂ ≤ _RANK_RTOL_ULPS · eps(dtype) · σ₁ counts as collinear.
# 100 ulps of the input dtype absorbs the rounding of float32 points that are collinear in exact
# arithmetic (they come out at σ₂/σ₁ ~ 1e-8 in float64).
_RANK_RTOL_ULPS = 100.0
# A fixed full-rank stand-in for the covariance where the input is degenerate, with distinct
# singular values so that the SVD backward stays finite (its value is discarded there).
_SAFE_COV = (3.0, 2.0, 1.0)


def weighted_procrustes(
    src: torch.Tensor,
    tgt: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    eps: float = 1e-8,
    warn: bool = True,
) -> ProcrustesResult:
    """Rotation and translation minimising Σ w_i ‖R src_i + t − tgt_i‖² (weighted Kabsch).

    Args:
        src: (N, 3) or (..., N, 3) float.
        tgt: same shape as ``src``; row i corresponds to ``src`` row i.
        weights: (N,) or (..., N) non-negative (negative values are clamped to 0), or None for
            uniform weights. They need not sum to one.
        eps: total weight at or below this counts as no weight.
        warn: emit one ``UserWarning`` per call when any batch element is degenerate.

    Returns:
        ProcrustesResult; see its fields. The SVD runs in float64 and the results are cast back.
        R = U·diag(1, 1, det(U Vᵀ))·Vᵀ with H = Σ w (tgt − t̄)(src − s̄)ᵀ = U S Vᵀ, so a reflection
        is never returned. Gradients flow to src, tgt and weights (they are finite where the
        singular values of H are distinct).
    """
    if src.ndim < 2 or src.shape[-1] != 3 or src.shape != tgt.shape:
        raise ValueError(
            f"weighted_procrustes expects src and tgt of one shape (..., N, 3), got {tuple(src.shape)} "
            f"and {tuple(tgt.shape)}"
        )
    if weights is not None and weights.shape != src.shape[:-1]:
        raise ValueError(
            f"weighted_procrustes expects weights {tuple(src.shape[:-1])} for points {tuple(src.shape)}, "
            f"got {tuple(weights.shape)}"
        )
    out_dtype = src.dtype
    s = src.to(torch.float64)
    t = tgt.to(torch.float64)
    if weights is None:
        w = torch.ones(src.shape[:-1], dtype=torch.float64, device=src.device)
    else:
        w = weights.to(torch.float64).clamp_min(0)

    finite = torch.isfinite(s).all(-1).all(-1) & torch.isfinite(t).all(-1).all(-1) & torch.isfinite(w).all(-1)
    # Zero out non-finite elements so that nothing below produces NaN (their results are replaced).
    s = torch.where(finite[..., None, None], s, torch.zeros_like(s))
    t = torch.where(finite[..., None, None], t, torch.zeros_like(t))
    w = torch.where(finite[..., None], w, torch.zeros_like(w))

    total = w.sum(-1)  # (...)
    has_weight = total > eps
    w_norm = w / torch.where(has_weight, total, torch.ones_like(total))[..., None]  # (..., N)
    src_mean = (w_norm[..., None] * s).sum(-2)  # (..., 3)
    tgt_mean = (w_norm[..., None] * t).sum(-2)
    s_c = s - src_mean[..., None, :]
    t_c = t - tgt_mean[..., None, :]
    cov = (t_c * w_norm[..., None]).transpose(-1, -2) @ s_c  # (..., 3, 3), H = Σ w t_c s_cᵀ

    needs_grad = torch.is_grad_enabled() and cov.requires_grad
    if needs_grad:
        # Rank test on detached singular values (the decision is not differentiated), then an SVD
        # whose backward stays finite: degenerate entries get a stand-in with distinct values.
        sv = torch.linalg.svdvals(cov.detach())  # (..., 3) descending
    else:
        u, sv, vh = torch.linalg.svd(cov)  # one SVD serves the rank test and the rotation
    rtol = _RANK_RTOL_ULPS * torch.finfo(out_dtype).eps if out_dtype.is_floating_point else 1e-12
    rank_ok = (sv[..., 0] > 0) & (sv[..., 1] > rtol * sv[..., 0])
    degenerate = ~(finite & has_weight & rank_ok)
    inf = torch.full_like(sv[..., 0], float("inf"))
    cond = torch.where(sv[..., 2] > 0, sv[..., 0] / sv[..., 2].clamp_min(1e-300), inf)
    cond = torch.where(degenerate, inf, cond)

    if needs_grad:
        safe = torch.diag(torch.tensor(_SAFE_COV, dtype=torch.float64, device=src.device)).expand_as(cov)
        u, _, vh = torch.linalg.svd(torch.where(degenerate[..., None, None], safe, cov))
    det = torch.det(u @ vh).detach()  # ±1
    diag = torch.ones(det.shape + (3,), dtype=torch.float64, device=src.device)
    diag[..., 2] = det
    rot = (u * diag[..., None, :]) @ vh  # (..., 3, 3)
    eye = torch.eye(3, dtype=torch.float64, device=src.device).expand_as(rot)
    rot = torch.where(degenerate[..., None, None], eye, rot)
    trans = tgt_mean - (rot @ src_mean[..., None])[..., 0]  # (..., 3); centroid difference when rot = I

    if warn and bool(degenerate.any()):
        num = int(degenerate.sum())
        warnings.warn(
            f"weighted_procrustes: {num} of {degenerate.numel()} inputs are degenerate (no weight, fewer "
            "than 3 non-collinear weighted points, or non-finite values); returning the identity "
            "rotation with the centroid difference there",
            stacklevel=2,
        )
    return ProcrustesResult(rot.to(out_dtype), trans.to(out_dtype), degenerate, cond.to(out_dtype))
