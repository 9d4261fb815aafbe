"""Denoiser g_θ: Algorithm 1 written out by hand, the copy of E^t, the timestep switch, the input transform."""

from __future__ import annotations

import pytest
import torch

from diffpcr.config import DenoiserConfig
from diffpcr.denoiser import Denoiser, DenoiserOutput, timestep_embedding
from diffpcr.rotary import rotary_encoding
from diffpcr.sinkhorn import log_sinkhorn
from diffpcr.soft_procrustes import soft_procrustes
from tests.helpers import crop, make_coarse

D = 24


def net(**kw):
    torch.manual_seed(0)
    cfg = DenoiserConfig(feature_dim=D, n_heads=4, n_layers=kw.pop("n_layers", 4), **kw)
    return Denoiser(cfg).double()


def gt_like(coarse):
    """A clean one-to-one matrix on the first min(n, m) nodes (the pairs make_coarse builds)."""
    b, n = coarse.src_mask.shape
    m = coarse.tgt_mask.shape[1]
    e = torch.zeros(b, n, m, dtype=torch.float64)
    for i in range(b):
        k = int(min(coarse.src_mask[i].sum(), coarse.tgt_mask[i].sum()))
        e[i, torch.arange(k), torch.arange(k)] = 1.0
    return e


def test_algorithm_1_by_hand():
    coarse = make_coarse()
    g = net(max_condition_num=1e6)
    g.eval()
    with torch.no_grad():
        g.time_mlp[2].weight.normal_()  # make the timestep branch non-trivial
    e_t = gt_like(coarse) * 0.9 + 0.1 * torch.randn(2, 20, 24, dtype=torch.float64)
    t = torch.tensor([10, 700])
    out = g(e_t, t, coarse)
    assert isinstance(out, DenoiserOutput)

    c = g.cfg
    sm, tm = coarse.src_mask, coarse.tgt_mask
    valid = sm[:, :, None] & tm[:, None, :]
    masked = e_t.masked_fill(~valid, float("-inf"))                                   # line 0: mask a copy
    e_proj = log_sinkhorn(masked, g.matching.sinkhorn.dustbin, sm, tm, c.sinkhorn_iters)  # line 1
    fit = soft_procrustes(e_proj, coarse.src_points, coarse.tgt_points, sm, tm, c.max_condition_num)  # line 2
    warped = torch.einsum("bij,bnj->bni", fit.rot, coarse.src_points) + fit.trans[:, None]  # line 3
    pe_s = rotary_encoding(warped, D, c.rotary_voxel)
    pe_t = rotary_encoding(coarse.tgt_points, D, c.rotary_voxel)
    emb = g.time_mlp(timestep_embedding(t, D, dtype=torch.float64))
    fs, ft = coarse.src_feats, coarse.tgt_feats
    for kind, layer in zip(g.transformer.layer_types, g.transformer.layers):               # line 4
        fs, ft = fs + emb[:, None], ft + emb[:, None]
        if kind == "self":
            fs, ft = layer(fs, fs, pe_s, pe_s, sm), layer(ft, ft, pe_t, pe_t, tm)
        else:
            fs = layer(fs, ft, pe_s, pe_t, tm)
            ft = layer(ft, fs, pe_t, pe_s, sm)
    logits = g.matching.logits(fs, ft, pe_s, pe_t)                                            # line 5
    e0 = log_sinkhorn(logits, g.matching.sinkhorn.dustbin, sm, tm, c.sinkhorn_iters)           # line 6
    assert (out.e0_hat - e0).abs().max() < 1e-12
    assert (out.rot - fit.rot).abs().max() < 1e-12 and torch.equal(out.degenerate, fit.degenerate)
    assert not out.degenerate.any()


def test_e_t_is_not_modified_and_gets_no_gradient():
    coarse = make_coarse()
    g = net()
    e_t = torch.randn(2, 20, 24, dtype=torch.float64, requires_grad=True)
    before = e_t.detach().clone()
    out = g(e_t, torch.tensor([3, 4]), coarse)
    assert torch.equal(e_t.detach(), before)
    out.e0_hat.sum().backward()
    assert e_t.grad is None
    assert g.transformer.layers[0].q_proj.weight.grad.abs().sum() > 0


def test_output_in_unit_interval_zero_at_padding_and_padding_invariant():
    coarse = make_coarse()
    g = net()
    e_t = torch.randn(2, 20, 24, dtype=torch.float64)
    t = torch.tensor([50, 500])
    out = g(e_t, t, coarse)
    assert out.e0_hat.min() >= 0 and out.e0_hat.max() <= 1 + 1e-9
    assert (out.e0_hat[1, 14:] == 0).all() and (out.e0_hat[1, :, 18:] == 0).all()
    alone = g(e_t[1:, :14, :18], t[1:], crop(coarse, 1))
    assert (out.e0_hat[1, :14, :18] - alone.e0_hat[0]).abs().max() < 1e-10


def test_clean_input_recovers_the_rigid_motion():
    coarse = make_coarse(ns=(20,), nt=(24,))
    g = net(max_condition_num=1e6)
    out = g(gt_like(coarse) * 10.0, torch.tensor([0]), coarse)  # sharp logits → near one-to-one Sinkhorn
    src, tgt = coarse.src_points[0, :20], coarse.tgt_points[0, :20]
    warped = src @ out.rot[0].T + out.trans[0]
    assert (warped - tgt).abs().max() < 1e-3


def test_timestep_switch():
    coarse = make_coarse()
    e_t = torch.randn(2, 20, 24, dtype=torch.float64)
    off = net(use_timestep=False)
    assert off.time_mlp is None
    assert torch.equal(off(e_t, torch.tensor([1, 2]), coarse).e0_hat, off(e_t, torch.tensor([900, 5]), coarse).e0_hat)
    on = net()
    # zero-initialised last layer: a fresh conditioned network equals the unconditioned one ...
    assert torch.equal(on(e_t, torch.tensor([1, 2]), coarse).e0_hat, on(e_t, torch.tensor([900, 5]), coarse).e0_hat)
    with torch.no_grad():
        on.time_mlp[2].weight.normal_()
    # ... and once trained it depends on t
    diff = on(e_t, torch.tensor([1, 2]), coarse).e0_hat - on(e_t, torch.tensor([900, 5]), coarse).e0_hat
    assert diff.abs().max() > 1e-6
    assert sum(p.numel() for p in on.parameters()) - sum(p.numel() for p in off.parameters()) == 2 * (D * D + D)


def test_input_transform_identity_in_train_and_eval_sigmoid_only_in_compat_training():
    coarse = make_coarse()
    e_t = torch.randn(2, 20, 24, dtype=torch.float64)
    t = torch.tensor([100, 200])
    g = net()
    g.train()
    a = g(e_t, t, coarse)
    g.eval()
    b = g(e_t, t, coarse)
    assert torch.equal(a.e0_hat, b.e0_hat)
    c = net(compat_official=True, use_timestep=False)
    sm, tm = coarse.src_mask, coarse.tgt_mask
    c.train()
    train_proj = c.project_input(e_t, sm, tm)
    c.eval()
    eval_proj = c.project_input(e_t, sm, tm)
    ref = log_sinkhorn(torch.sigmoid(e_t), c.matching.sinkhorn.dustbin.detach(), sm, tm, 3)
    assert (train_proj - ref).abs().max() < 1e-12
    assert (eval_proj - train_proj).abs().max() > 1e-3


def test_paper_parameter_count():
    g = Denoiser(DenoiserConfig(use_timestep=False))  # d = 528, 6 layers
    d = 528
    assert sum(p.numel() for p in g.parameters()) == 6 * (10 * d * d + 4 * d) + 2 * d * d + 1  # ≈ 17.3 M


def test_bad_shapes_raise():
    coarse = make_coarse()
    g = net()
    with pytest.raises(ValueError, match="e_t"):
        g(torch.zeros(2, 20, 23, dtype=torch.float64), torch.tensor([1, 2]), coarse)
    with pytest.raises(ValueError, match="t"):
        g(torch.zeros(2, 20, 24, dtype=torch.float64), torch.tensor([1]), coarse)


def test_training_step_end_to_end_has_finite_gradients():
    from diffpcr.config import LossConfig, TransformerConfig
    from diffpcr.diffusion import CosineSchedule, q_sample, sample_timesteps
    from diffpcr.gt import coarse_gt_matrix, gt_warp
    from diffpcr.lepard import LepardHead
    from diffpcr.losses import focal_loss, lepard_loss, total_loss

    coarse = make_coarse(dtype=torch.float32)
    b = 2
    eye = torch.eye(3).expand(b, 3, 3)
    zero = torch.zeros(b, 3)
    dense = [coarse.src_points[i, : int(coarse.src_mask[i].sum())] for i in range(b)]
    flows = [torch.zeros_like(x) for x in dense]
    # targets of make_coarse are rotated copies: use each element's exact node pairing as the GT warp instead
    e0 = gt_like(coarse).float()
    warped = coarse.src_points.clone()
    for i in range(b):
        k = int(min(coarse.src_mask[i].sum(), coarse.tgt_mask[i].sum()))
        warped[i, :k] = coarse.tgt_points[i, :k]
    assert coarse_gt_matrix(coarse.src_points, coarse.tgt_points, coarse.src_mask, coarse.tgt_mask, dense, flows,
                            eye, zero).shape == e0.shape
    head = LepardHead(TransformerConfig(feature_dim=D, n_heads=4))
    g = Denoiser(DenoiserConfig(feature_dim=D, n_heads=4, n_layers=2))
    sched = CosineSchedule()
    t = sample_timesteps(b, sched, generator=torch.Generator().manual_seed(0))
    e_t = q_sample(e0, t, torch.randn_like(e0), sched)
    initial = head(coarse)
    out = g(e_t, t, coarse)
    cfg = LossConfig(warp_min_recall=-1.0)  # force the warping term on
    lm, lw, _ = lepard_loss(initial, e0, coarse.src_points, warped, coarse.src_mask, coarse.tgt_mask, cfg)
    simple = focal_loss(out.e0_hat, e0, coarse.src_mask, coarse.tgt_mask)
    loss = total_loss(lm, lw, simple, cfg)
    loss.backward()
    assert torch.isfinite(loss) and float(lw.detach()) > 0
    params = list(head.parameters()) + list(g.parameters())
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in params)
    assert head.positioning[0].src_proj.weight.grad.abs().sum() > 0  # supervised through positioning_weight
    assert g.matching.src_proj.weight.grad.abs().sum() > 0
