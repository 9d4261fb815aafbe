"""RANSAC for a rigid motion from putative correspondences, vectorised over hypotheses in torch.

Hypotheses are 3-point minimal samples; those whose edge lengths disagree between source and target
(impossible for a rigid motion) are dropped, the rest solved with weighted Procrustes in batches and scored by
its inlier count (ties broken by the smaller summed inlier residual). The number of hypotheses adapts
to the best inlier ratio seen so far: N = log(1 − confidence) / log(1 − ratio³). The winner is
refitted on its inliers until the inlier set stops changing (a local optimisation step, as in
LO-RANSAC). Seeded by its own ``torch.Generator``, so the same seed and device give the same result.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch

from .procrustes import weighted_procrustes

__all__ = ["RansacResult", "ransac_rigid"]


class RansacResult(NamedTuple):
    """Fields: rot (3, 3), trans (3,) with ``tgt ≈ src @ rot.T + trans``; inlier_mask (K,) bool of
    the correspondences within ``inlier_thresh`` under that motion; num_inliers (int);
    num_iters (int) hypotheses drawn."""

    rot: torch.Tensor
    trans: torch.Tensor
    inlier_mask: torch.Tensor
    num_inliers: int
    num_iters: int


# Hypotheses per batch; the scoring block is batch × K residuals.
_BATCH = 512
_MAX_BLOCK = 2**22
_MAX_REFITS = 20


def ransac_rigid(
    src_pts: torch.Tensor,
    tgt_pts: torch.Tensor,
    inlier_thresh: float = 0.05,
    max_iters: int = 10000,
    confidence: float = 0.999,
    seed: int = 0,
    edge_ratio: float = 0.9,
) -> RansacResult:
    """Robust rigid fit to correspondences ``src_pts[i] <-> tgt_pts[i]``.

    Args:
        src_pts: (K, 3) float source points of the matches.
        tgt_pts: (K, 3) float target points, same dtype and device.
        inlier_thresh: a match is an inlier when ‖R src + t − tgt‖ < this (metres).
        max_iters: upper bound on the number of 3-point hypotheses.
        confidence: stop once the probability of having drawn an all-inlier sample reaches this.
        seed: seeds the sampler (a generator on the input device).
        edge_ratio: a sample is solved only when each of its three edges has the same length in
            source and target up to this ratio (shorter / longer ≥ edge_ratio): a rigid motion
            preserves lengths, so this rejects most outlier samples before any SVD. 0 disables it.

    Returns:
        RansacResult. With fewer than 3 matches (or no non-degenerate sample) the identity is
        returned with a warning, and the inlier mask is the one of the identity.
    """
    if src_pts.ndim != 2 or src_pts.shape[-1] != 3 or src_pts.shape != tgt_pts.shape:
        raise ValueError(
            f"ransac_rigid expects src_pts and tgt_pts of one shape (K, 3), got {tuple(src_pts.shape)} "
            f"and {tuple(tgt_pts.shape)}"
        )
    if not 0 < confidence < 1:
        raise ValueError(f"ransac_rigid needs 0 < confidence < 1, got {confidence}")
    num = src_pts.shape[0]
    dev, dt = src_pts.device, src_pts.dtype
    thresh_sq = float(inlier_thresh) ** 2

    def score(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """(H, 3, 3), (H, 3) -> (H, K) squared residuals ‖R src + t − tgt‖²."""
        # One (K, 3) × (3, H) product per output coordinate keeps every array contiguous (K, H);
        # a batched (H, K, 3) @ (H, 3, 3) is several times slower on the CPU.
        sq_res = None
        for c in range(3):
            plane = src_pts @ rot[:, c, :].T + trans[:, c] - tgt_pts[:, c:c + 1]  # (K, H)
            sq_res = plane * plane if sq_res is None else sq_res + plane * plane
        return sq_res.T

    identity = torch.eye(3, dtype=dt, device=dev)
    zero = torch.zeros(3, dtype=dt, device=dev)
    if num < 3:
        warnings.warn(f"ransac_rigid: {num} correspondences (< 3); returning the identity", stacklevel=2)
        mask = score(identity[None], zero[None])[0] < thresh_sq
        return RansacResult(identity, zero, mask, int(mask.sum()), 0)

    gen = torch.Generator(device=dev)
    gen.manual_seed(int(seed))
    batch = max(1, min(_BATCH, _MAX_BLOCK // num))
    best_count, best_cost = -1, math.inf
    best_rot, best_trans = identity, zero
    needed = int(max_iters)
    drawn = 0
    with torch.no_grad():
        while drawn < min(needed, int(max_iters)):
            size = min(batch, int(max_iters) - drawn)
            # Three distinct indices per sample: i, then j ≠ i, then l ∉ {i, j} by shifting.
            i = torch.randint(0, num, (size,), generator=gen, device=dev)
            j = torch.randint(0, num - 1, (size,), generator=gen, device=dev)
            j = j + (j >= i).long()
            lo, hi = torch.minimum(i, j), torch.maximum(i, j)
            l = torch.randint(0, num - 2, (size,), generator=gen, device=dev)
            l = l + (l >= lo).long()
            l = l + (l >= hi).long()
            sample = torch.stack([i, j, l], -1)  # (H, 3)
            if edge_ratio > 0:
                sample = sample[_edges_consistent(_gather(src_pts, sample), _gather(tgt_pts, sample), edge_ratio)]
            drawn += size
            if sample.shape[0] > 0:
                fit = weighted_procrustes(_gather(src_pts, sample), _gather(tgt_pts, sample), warn=False)
                sq_res = score(fit.rot, fit.trans)  # (H, K)
                inl = sq_res < thresh_sq
                count = inl.sum(-1)
                count = torch.where(fit.degenerate, torch.full_like(count, -1), count)
                cost = torch.where(inl, sq_res, torch.zeros_like(sq_res)).sum(-1)
                # Lexicographic best: most inliers, then the smallest inlier cost.
                top = count.max()
                cand = torch.where(count == top, cost, torch.full_like(cost, math.inf)).argmin()
                c, e = int(top), float(cost[cand])
                if c > best_count or (c == best_count and e < best_cost):
                    best_count, best_cost = c, e
                    best_rot, best_trans = fit.rot[cand], fit.trans[cand]
            needed = _needed_iters(max(best_count, 0) / num, confidence, int(max_iters))

        if best_count < 0:
            warnings.warn(
                "ransac_rigid: no usable sample (all degenerate or with inconsistent edge lengths); "
                "returning the identity",
                stacklevel=2,
            )
            mask = score(identity[None], zero[None])[0] < thresh_sq
            return RansacResult(identity, zero, mask, int(mask.sum()), drawn)

        rot, trans = best_rot, best_trans
        mask = score(rot[None], trans[None])[0] < thresh_sq
        for _ in range(_MAX_REFITS):
            if int(mask.sum()) < 3:
                break
            refit = weighted_procrustes(src_pts, tgt_pts, mask.to(dt), warn=False)
            if bool(refit.degenerate):
                break
            new_mask = score(refit.rot[None], refit.trans[None])[0] < thresh_sq
            if int(new_mask.sum()) < int(mask.sum()):
                break  # the refit lost support: keep the previous motion
            rot, trans = refit.rot, refit.trans
            if torch.equal(new_mask, mask):
                break
            mask = new_mask
    return RansacResult(rot, trans, mask, int(mask.sum()), drawn)


def _gather(points: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
    """points (K, 3), sample (H, 3) int64 -> (H, 3, 3). index_select avoids the start-up cost of
    advanced indexing's parallel kernel, which dominates at these sizes on a busy CPU."""
    return points.index_select(0, sample.reshape(-1)).view(sample.shape[0], 3, 3)


def _edges_consistent(src_tri: torch.Tensor, tgt_tri: torch.Tensor, ratio: float) -> torch.Tensor:
    """(H, 3, 3) sampled triplets -> (H,) bool: every edge length agrees to ``ratio``."""
    src_len = (src_tri - src_tri.roll(1, dims=1)).norm(dim=-1)  # (H, 3) edges 0-2, 1-0, 2-1
    tgt_len = (tgt_tri - tgt_tri.roll(1, dims=1)).norm(dim=-1)
    return (torch.minimum(src_len, tgt_len) >= ratio * torch.maximum(src_len, tgt_len)).all(-1)


def _needed_iters(inlier_ratio: float, confidence: float, max_iters: int) -> int:
    """Samples needed to draw one all-inlier triplet with probability ``confidence``."""
    p_good = inlier_ratio**3
    if p_good <= 0:
        return max_iters
    if p_good >= 1:
        return 1
    return min(max_iters, int(math.ceil(math.log(1 - confidence) / math.log(1 - p_good))))
