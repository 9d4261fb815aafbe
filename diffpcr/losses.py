"""Training losses (docs/DIFFPCR.md §R10, §R12 #11; paper "Framework Training": L = L_M + L_W + L_simple).

- Focal loss on a matrix in [0, 1] against E⁰ ∈ {0, 1}: p clamped to [eps, 1 − eps];
  L = mean_{E⁰=1} −α (1 − p)^γ log p + mean_{E⁰=0} −α_neg p^γ log(1 − p), α_neg = α (official) or 1 − α
  (``balanced``). Padded entries are EXCLUDED (the official code counts them as negatives, §R12 #11); an empty
  positive or negative set contributes 0 (no NaN, no host sync).
- Warping loss L_W: over source nodes with a GT match, the mean over nodes of Σ_xyz |(R̂s + t̂ − s) − (c' − s)|
  with c' = R(s + f) + t (the GT warp), counted only when the coarse recall of the predicted (mutual, thresholded)
  matches exceeds ``warp_min_recall`` (0.01); batch-pooled like the official code.
- Total: w_M·L_M + w_W·L_W + w_S·L_simple with the weights of LossConfig (0.1 on L_W by default).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from .config import LossConfig

__all__ = ["focal_loss", "mutual_matches", "coarse_recall", "warping_loss", "LepardLoss", "lepard_loss",
           "total_loss"]


def _pair_mask(shape, src_mask, tgt_mask, device):
    b, n, m = shape
    if src_mask is None:
        src_mask = torch.ones(b, n, dtype=torch.bool, device=device)
    if tgt_mask is None:
        tgt_mask = torch.ones(b, m, dtype=torch.bool, device=device)
    if src_mask.shape != (b, n) or tgt_mask.shape != (b, m):
        raise ValueError(f"expected masks {(b, n)} and {(b, m)}, got {tuple(src_mask.shape)} and {tuple(tgt_mask.shape)}")
    return src_mask[:, :, None] & tgt_mask[:, None, :]


def focal_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    src_mask: Optional[torch.Tensor] = None,
    tgt_mask: Optional[torch.Tensor] = None,
    alpha: float = 0.25,
    gamma: float = 2.0,
    eps: float = 1e-6,
    balanced: bool = False,
) -> torch.Tensor:
    """Focal loss of a matching matrix (see the module docstring).

    Args:
        pred: (B, N, M) predicted matrix in [0, 1] (dustbin dropped); gt: (B, N, M) in {0, 1}.
        src_mask: (B, N), tgt_mask: (B, M) bool, True = valid; padded entries are excluded.
        alpha, gamma: focal parameters; eps: clamp; balanced: α on positives and 1 − α on negatives.

    Returns:
        0-dim tensor: mean over the valid positives of the batch + mean over the valid negatives.
    """
    if pred.ndim != 3 or gt.shape != pred.shape:
        raise ValueError(f"focal_loss expects pred and gt (B, N, M) of one shape, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    valid = _pair_mask(pred.shape, src_mask, tgt_mask, pred.device)
    pos = valid & (gt == 1)
    neg = valid & (gt == 0)
    p = pred.clamp(eps, 1 - eps)
    alpha_neg = (1 - alpha) if balanced else alpha
    loss_pos = -alpha * (1 - p) ** gamma * p.log()
    loss_neg = -alpha_neg * p ** gamma * (1 - p).log()
    zero = torch.zeros_like(p)
    sum_pos = torch.where(pos, loss_pos, zero).sum()
    sum_neg = torch.where(neg, loss_neg, zero).sum()
    n_pos = pos.sum().clamp_min(1).to(p.dtype)
    n_neg = neg.sum().clamp_min(1).to(p.dtype)
    return sum_pos / n_pos + sum_neg / n_neg


def mutual_matches(
    matrix: torch.Tensor, threshold: float, mutual: bool = True,
    src_mask: Optional[torch.Tensor] = None, tgt_mask: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """(B, N, M) bool: entries above ``threshold`` that are (if ``mutual``) both row and column maxima, valid only."""
    valid = _pair_mask(matrix.shape, src_mask, tgt_mask, matrix.device)
    x = torch.where(valid, matrix, torch.full_like(matrix, float("-inf")))
    keep = valid & (x > threshold)
    if mutual:
        keep = keep & (x == x.amax(2, keepdim=True)) & (x == x.amax(1, keepdim=True))
    return keep


def coarse_recall(pred_matches: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Batch-pooled recall Σ(pred ∧ gt)/Σgt of (B, N, M) bool predictions against E⁰ (0 when E⁰ is empty)."""
    if pred_matches.shape != gt.shape:
        raise ValueError(f"coarse_recall expects one shape, got {tuple(pred_matches.shape)} and {tuple(gt.shape)}")
    g = gt == 1
    return (pred_matches & g).sum().to(torch.float32) / g.sum().clamp_min(1).to(torch.float32)


def warping_loss(
    pred_rot: torch.Tensor,
    pred_trans: torch.Tensor,
    src_points: torch.Tensor,
    gt_warped_src: torch.Tensor,
    gt_has_match: torch.Tensor,
    recall: Optional[torch.Tensor] = None,
    min_recall: float = 0.01,
) -> torch.Tensor:
    """L_W: mean over the nodes with a GT match of the L1 (Σ over xyz) error of the rigid-warp flow.

    Args:
        pred_rot (B, 3, 3), pred_trans (B, 3): predicted fit; src_points (B, N, 3): coarse source nodes s;
        gt_warped_src (B, N, 3): the GT warp c' = R(s + f) + t (``diffpcr.gt.gt_warp``);
        gt_has_match (B, N) bool: nodes with a GT match (rows of E⁰ with a 1; implies valid);
        recall: 0-dim coarse recall (``coarse_recall``); None = no gate; min_recall: gate (0.01).

    Returns:
        0-dim tensor; 0 when no node has a match or the recall is at or below the gate.
    """
    b, n, _ = src_points.shape
    if pred_rot.shape != (b, 3, 3) or pred_trans.shape != (b, 3) or gt_warped_src.shape != src_points.shape \
            or gt_has_match.shape != (b, n):
        raise ValueError(f"warping_loss expects rot (B, 3, 3), trans (B, 3), points and warped (B, N, 3), mask (B, N); "
                         f"got {tuple(pred_rot.shape)}, {tuple(pred_trans.shape)}, {tuple(src_points.shape)}, "
                         f"{tuple(gt_warped_src.shape)}, {tuple(gt_has_match.shape)}")
    pred_warped = src_points @ pred_rot.transpose(1, 2).to(src_points) + pred_trans[:, None, :].to(src_points)
    err = (pred_warped - gt_warped_src).abs().sum(-1)  # (B, N); flow difference = warp difference (s cancels)
    err = torch.where(gt_has_match, err, torch.zeros_like(err))
    loss = err.sum() / gt_has_match.sum().clamp_min(1).to(err.dtype)
    if recall is not None:
        loss = torch.where(recall.to(loss.device) > min_recall, loss, torch.zeros_like(loss))
    return loss


class LepardLoss(NamedTuple):
    """matching: L_M (focal, final matrix + weighted positioning layers); warping: L_W (final + positioning);
    recall: coarse recall of the final matrix (0-dim, detached)."""

    matching: torch.Tensor
    warping: torch.Tensor
    recall: torch.Tensor


def lepard_loss(initial, gt: torch.Tensor, src_points: torch.Tensor, gt_warped_src: torch.Tensor,
                src_mask: torch.Tensor, tgt_mask: torch.Tensor, cfg: LossConfig) -> LepardLoss:
    """L_M and L_W of an ``InitialMatch`` against E⁰ (B, N, M) and the GT warp (B, N, 3) of the source nodes.

    Positioning layers (``initial.positioning``) add ``cfg.positioning_weight`` × their own focal and warping
    terms, each gated by its own recall (Lepard's loss).
    """
    has_match = (gt == 1).any(2) & src_mask

    def terms(matrix, rot, trans):
        lm = focal_loss(matrix, gt, src_mask, tgt_mask, cfg.focal_alpha, cfg.focal_gamma, cfg.focal_eps,
                        cfg.focal_balanced)
        with torch.no_grad():
            rec = coarse_recall(mutual_matches(matrix, cfg.recall_threshold, True, src_mask, tgt_mask), gt)
        lw = warping_loss(rot, trans, src_points, gt_warped_src, has_match, rec, cfg.warp_min_recall)
        return lm, lw, rec

    lm, lw, rec = terms(initial.matrix, initial.rot, initial.trans)
    if cfg.positioning_weight:
        for layer in getattr(initial, "positioning", ()):
            plm, plw, _ = terms(layer.matrix, layer.rot, layer.trans)
            lm = lm + cfg.positioning_weight * plm
            lw = lw + cfg.positioning_weight * plw
    return LepardLoss(lm, lw, rec)


def total_loss(matching: torch.Tensor, warping: torch.Tensor, simple: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """L = w_M·L_M + w_W·L_W + w_S·L_simple (weights from ``cfg``)."""
    return cfg.matching_weight * matching + cfg.warp_weight * warping + cfg.simple_weight * simple
