"""Lepard head: output contract, padding and translation invariance, compat switch, presets build."""

from __future__ import annotations

import pytest
import torch
import yaml

from nonrigid.errors import InputError
from diffpcr.config import (DiffPCRConfig, TransformerConfig, from_dict, presets, to_dict, with_compat_official)
from diffpcr.denoiser import Denoiser
from diffpcr.lepard import InitialMatch, LepardHead
from tests.helpers import crop, make_coarse

D = 24


def head(**kw):
    torch.manual_seed(0)
    return LepardHead(TransformerConfig(feature_dim=D, n_heads=4, **kw)).double()


def test_output_contract():
    coarse = make_coarse()
    out = head(max_condition_num=1e6)(coarse)
    assert isinstance(out, InitialMatch)
    b, n, m = 2, 20, 24
    assert out.matrix.shape == (b, n, m) and out.logits.shape == (b, n, m)
    assert out.rot.shape == (b, 3, 3) and out.trans.shape == (b, 3) and out.degenerate.shape == (b,)
    assert out.src_feats.shape == (b, n, D) and out.tgt_feats.shape == (b, m, D)
    assert out.matrix.min() >= 0 and out.matrix.max() <= 1 + 1e-9
    assert (out.matrix[1, 14:] == 0).all() and (out.matrix[1, :, 18:] == 0).all()
    assert (out.matrix.sum(1) <= 1 + 1e-9).all()  # columns are exact after the last v-update (dustbin row aside)
    det = torch.linalg.det(out.rot)
    assert (det - 1).abs().max() < 1e-9
    assert len(out.positioning) == 1 and out.positioning[0].matrix.shape == (b, n, m)


def test_padding_invariance():
    coarse = make_coarse()
    net = head(max_condition_num=1e6)
    full = net(coarse)
    for i in range(2):
        alone = net(crop(coarse, i))
        n, m = alone.matrix.shape[1:]
        assert (full.matrix[i, :n, :m] - alone.matrix[0]).abs().max() < 1e-10
        assert (full.rot[i] - alone.rot[0]).abs().max() < 1e-9
        assert bool(full.degenerate[i]) == bool(alone.degenerate[0])


def test_common_translation_invariance():
    coarse = make_coarse()
    shift = torch.tensor([0.4, -0.2, 0.9], dtype=torch.float64)
    moved = coarse._replace(src_points=coarse.src_points + shift, tgt_points=coarse.tgt_points + shift)
    net = head(max_condition_num=1e6)
    a, b = net(coarse), net(moved)
    assert (a.matrix - b.matrix).abs().max() < 1e-8
    assert (a.rot - b.rot).abs().max() < 1e-8


def test_positioning_gate_changes_the_encoding():
    coarse = make_coarse()
    warp = head(max_condition_num=1e6)(coarse)
    never = head(max_condition_num=0.0)(coarse)  # same weights (same seed), the positioning never warps
    assert never.positioning[0].degenerate.all() and never.degenerate.all()
    assert not warp.positioning[0].degenerate.any()
    assert (warp.matrix - never.matrix).abs().max() > 1e-6


def test_compat_shares_the_projection():
    coarse = make_coarse()
    net = head(compat_official=True)
    a = net(coarse).logits
    with torch.no_grad():
        for h in list(net.positioning) + [net.final]:
            h.tgt_proj.weight.mul_(3.0)
    assert (net(coarse).logits - a).abs().max() == 0
    paper = head()
    with torch.no_grad():
        paper.final.tgt_proj.weight.mul_(3.0)
    assert (paper(coarse).logits - head()(coarse).logits).abs().max() > 1e-6


def test_gradients_reach_attention_and_final_head():
    coarse = make_coarse(dtype=torch.float32)
    net = LepardHead(TransformerConfig(feature_dim=D, n_heads=4))
    out = net(coarse)
    (out.matrix.sum() + out.trans.sum()).backward()
    assert net.blocks[0].layers[0].q_proj.weight.grad.abs().sum() > 0
    assert net.final.sinkhorn.dustbin.grad is not None


def test_bad_coarse_raises():
    coarse = make_coarse()
    with pytest.raises(ValueError, match="src_feats"):
        head()(coarse._replace(src_feats=coarse.src_feats[..., :12]))


def test_presets_build_and_round_trip_through_yaml():
    table = presets()
    assert set(table) == {"paper", "small"}
    paper, small = table["paper"], table["small"]
    assert paper.backbone.feature_dim == 528 and paper.transformer.n_heads == 4 and paper.denoiser.n_layers == 6
    assert paper.backbone.first_subsampling_dl == 0.01 and paper.transformer.rotary_voxel == 0.04
    assert paper.sampler.steps == 20 and paper.sampler.eta == 0.0 and paper.sampler.init == "gaussian"
    assert paper.correspondence.threshold == 0.2 and paper.correspondence.mutual
    assert paper.train.lr == 0.015 and paper.train.momentum == 0.93 and paper.train.batch_size == 2
    d = small.backbone.feature_dim
    assert d % 6 == 0 and d % small.transformer.n_heads == 0 and small.backbone.max_points <= 8000
    for cfg in (paper, small):
        again = from_dict(yaml.safe_load(yaml.safe_dump(to_dict(cfg))))
        assert again == cfg
    # the small preset's modules build and run on a tiny batch
    coarse = make_coarse(d=d, dtype=torch.float32)
    LepardHead(small.transformer)(coarse)
    Denoiser(small.denoiser)(torch.randn(2, 20, 24), torch.tensor([5, 900]), coarse)


def test_from_dict_merges_into_preset_and_rejects_unknown_keys():
    cfg = from_dict({"preset": "small", "denoiser": {"n_layers": 2}})
    assert cfg.denoiser.n_layers == 2 and cfg.backbone.feature_dim == presets()["small"].backbone.feature_dim
    with pytest.raises(InputError):
        from_dict({"denoiser": {"n_layer": 2}})
    with pytest.raises(InputError):
        from_dict({"denoise": {}})
    with pytest.raises(InputError):
        from_dict({"denoiser": {"feature_dim": 96}})  # disagrees with the backbone's 528
    with pytest.raises(ValueError):
        DiffPCRConfig(sampler=presets()["paper"].sampler.__class__(init="zeros"))
    compat = with_compat_official(presets()["paper"])
    assert compat.denoiser.compat_official and not compat.denoiser.use_timestep and compat.sampler.eta == 1.0
    assert not presets()["paper"].denoiser.compat_official  # the input is untouched
