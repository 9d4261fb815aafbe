"""Focal loss against a loop twin (padding excluded, empty sets), warping loss closed forms, the recall gate."""

from __future__ import annotations

import math

import torch

from diffpcr.config import LossConfig
from diffpcr.lepard import InitialMatch, PositioningOutput
from diffpcr.losses import (coarse_recall, focal_loss, lepard_loss, mutual_matches, total_loss, warping_loss)


def loop_focal(pred, gt, sm, tm, alpha, gamma, eps, balanced):
    pos, neg = [], []
    b, n, m = pred.shape
    for k in range(b):
        for i in range(n):
            for j in range(m):
                if not (sm[k, i] and tm[k, j]):
                    continue
                p = min(max(float(pred[k, i, j]), eps), 1 - eps)
                if gt[k, i, j] == 1:
                    pos.append(-alpha * (1 - p) ** gamma * math.log(p))
                else:
                    neg.append(-(1 - alpha if balanced else alpha) * p ** gamma * math.log(1 - p))
    return (sum(pos) / len(pos) if pos else 0.0) + (sum(neg) / len(neg) if neg else 0.0)


def batch(seed=0):
    gen = torch.Generator().manual_seed(seed)
    pred = torch.rand(2, 6, 5, generator=gen, dtype=torch.float64)
    pred[0, 0, 0], pred[1, 1, 1] = 0.0, 1.0  # hit both clamps
    gt = (torch.rand(2, 6, 5, generator=gen) > 0.8).double()
    sm = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    tm = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    return pred, gt, sm, tm


def test_focal_matches_loop_twin():
    pred, gt, sm, tm = batch()
    for balanced in (False, True):
        got = focal_loss(pred, gt, sm, tm, alpha=0.25, gamma=2.0, eps=1e-6, balanced=balanced)
        ref = loop_focal(pred, gt, sm, tm, 0.25, 2.0, 1e-6, balanced)
        assert abs(float(got) - ref) < 1e-12


def test_padded_entries_are_excluded():
    pred, gt, sm, tm = batch(1)
    a = focal_loss(pred, gt, sm, tm)
    pred2, gt2 = pred.clone(), gt.clone()
    pred2[1, 4:], pred2[1, :, 3:] = 0.999, 0.999
    gt2[1, 4:], gt2[1, :, 3:] = 1.0, 1.0
    assert float(focal_loss(pred2, gt2, sm, tm)) == float(a)
    assert float(focal_loss(pred2, gt2)) != float(a)  # without masks they would count


def test_empty_sets_contribute_zero_without_nan():
    pred = torch.rand(1, 4, 4, dtype=torch.float64, requires_grad=True)
    no_pos = focal_loss(pred, torch.zeros(1, 4, 4, dtype=torch.float64))
    no_neg = focal_loss(pred, torch.ones(1, 4, 4, dtype=torch.float64))
    none = focal_loss(pred, torch.ones(1, 4, 4, dtype=torch.float64), torch.zeros(1, 4, dtype=torch.bool))
    ones = torch.ones(1, 4, dtype=torch.bool)
    assert abs(float(no_pos.detach()) - loop_focal(pred.detach(), torch.zeros(1, 4, 4), ones, ones, 0.25, 2.0, 1e-6, False)) < 1e-12
    assert torch.isfinite(no_neg) and float(none.detach()) == 0.0
    (no_pos + no_neg + none).backward()
    assert torch.isfinite(pred.grad).all()


def test_warping_loss_closed_forms_and_gate():
    gen = torch.Generator().manual_seed(2)
    src = torch.randn(2, 7, 3, generator=gen, dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    trans = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]], dtype=torch.float64)
    gt_warped = src + trans[:, None]
    has = torch.tensor([[True] * 7, [True] * 3 + [False] * 4])
    assert float(warping_loss(rot, trans, src, gt_warped, has)) < 1e-15
    delta = torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    off = warping_loss(rot, trans + delta, src, gt_warped, has)
    assert abs(float(off) - 0.06) < 1e-12  # Σ_xyz |δ| at every matched node
    # unmatched nodes do not count, whatever their error
    bad = gt_warped.clone()
    bad[1, 3:] += 5.0
    assert abs(float(warping_loss(rot, trans + delta, src, bad, has)) - 0.06) < 1e-12
    assert float(warping_loss(rot, trans + delta, src, gt_warped, has, torch.tensor(0.005), 0.01)) == 0.0
    assert abs(float(warping_loss(rot, trans + delta, src, gt_warped, has, torch.tensor(0.5), 0.01)) - 0.06) < 1e-12
    assert float(warping_loss(rot, trans, src, gt_warped, torch.zeros(2, 7, dtype=torch.bool))) == 0.0


def test_mutual_matches_and_recall():
    m = torch.tensor([[[0.9, 0.1, 0.0], [0.1, 0.05, 0.3], [0.0, 0.1, 0.15]]])
    keep = mutual_matches(m, 0.2)
    assert keep.tolist() == [[[True, False, False], [False, False, True], [False, False, False]]]
    gt = torch.tensor([[[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]])
    assert abs(float(coarse_recall(keep, gt)) - 1 / 3) < 1e-7
    assert float(coarse_recall(keep, torch.zeros_like(gt))) == 0.0


def test_lepard_loss_and_total():
    cfg = LossConfig()
    gen = torch.Generator().manual_seed(3)
    src = torch.randn(1, 4, 3, generator=gen, dtype=torch.float64)
    gt = torch.eye(4, dtype=torch.float64)[None]
    mask = torch.ones(1, 4, dtype=torch.bool)
    rot = torch.eye(3, dtype=torch.float64)[None]
    trans = torch.zeros(1, 3, dtype=torch.float64)
    warped = src + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    pred = 0.9 * gt + 0.02
    pos = PositioningOutput(pred, rot, trans, torch.zeros(1, dtype=torch.bool))
    im = InitialMatch(pred, pred, rot, trans, None, None, torch.zeros(1, dtype=torch.bool), (pos,))
    out = lepard_loss(im, gt, src, warped, mask, mask, cfg)
    single = focal_loss(pred, gt, mask, mask)
    assert abs(float(out.matching) - 2 * float(single)) < 1e-12  # final + one positioning layer (weight 1)
    assert abs(float(out.warping) - 0.2) < 1e-12 and float(out.recall) == 1.0
    lonely = lepard_loss(im, gt, src, warped, mask, mask, LossConfig(positioning_weight=0.0))
    assert abs(float(lonely.matching) - float(single)) < 1e-12
    tot = total_loss(out.matching, out.warping, torch.tensor(0.5, dtype=torch.float64), cfg)
    assert abs(float(tot) - (float(out.matching) + 0.1 * 0.2 + 0.5)) < 1e-12
