"""Attention layers: parameter count, a hand-written twin, masking invariance, equivariance, relative PE."""

from __future__ import annotations

import math

import pytest
import torch

from diffpcr.rotary import rotary_encoding, rotate
from diffpcr.transformer import AttentionLayer, InterleavedTransformer

D, H = 24, 4


def enc(pos):
    return rotary_encoding(pos, D, 0.04)


def test_parameter_count():
    for d in (12, 24, 528):
        layer = AttentionLayer(d, 4)
        assert sum(p.numel() for p in layer.parameters()) == 10 * d * d + 4 * d


def test_matches_hand_written_twin_float64():
    torch.manual_seed(0)
    layer = AttentionLayer(D, H).double()
    x = torch.randn(1, 5, D, dtype=torch.float64)
    g = torch.randn(1, 7, D, dtype=torch.float64)
    px = torch.randn(1, 5, 3, dtype=torch.float64)
    pg = torch.randn(1, 7, 3, dtype=torch.float64)
    mask = torch.tensor([[True, True, False, True, True, False, True]])
    out = layer(x, g, enc(px), enc(pg), mask)

    q = rotate(x @ layer.q_proj.weight.T, enc(px))[0]
    k = rotate(g @ layer.k_proj.weight.T, enc(pg))[0]
    v = (g @ layer.v_proj.weight.T)[0]
    dh = D // H
    heads = []
    for h in range(H):
        sl = slice(h * dh, (h + 1) * dh)
        s = q[:, sl] @ k[:, sl].T / math.sqrt(dh)
        s[:, ~mask[0]] = float("-inf")
        heads.append(torch.softmax(s, -1) @ v[:, sl])
    msg = torch.nn.functional.layer_norm(torch.cat(heads, -1) @ layer.merge.weight.T, (D,),
                                         layer.norm1.weight, layer.norm1.bias)
    hid = torch.relu(torch.cat([x[0], msg], -1) @ layer.mlp[0].weight.T) @ layer.mlp[2].weight.T
    ref = x[0] + torch.nn.functional.layer_norm(hid, (D,), layer.norm2.weight, layer.norm2.bias)
    assert (out[0] - ref).abs().max() < 1e-12


def pad(x, extra, fill):
    return torch.cat([x, torch.full((x.shape[0], extra, x.shape[2]), fill, dtype=x.dtype)], 1)


def test_padding_does_not_change_valid_outputs():
    torch.manual_seed(1)
    net = InterleavedTransformer(D, H, ["self", "cross", "self", "cross"]).double()
    src = torch.randn(1, 6, D, dtype=torch.float64)
    tgt = torch.randn(1, 8, D, dtype=torch.float64)
    ps = torch.randn(1, 6, 3, dtype=torch.float64)
    pt = torch.randn(1, 8, 3, dtype=torch.float64)
    a_s, a_t = net(src, tgt, enc(ps), enc(pt))
    src_p, tgt_p = pad(src, 3, 7.0), pad(tgt, 5, -3.0)
    ps_p, pt_p = pad(ps, 3, 0.5), pad(pt, 5, 9.0)
    sm = torch.tensor([[True] * 6 + [False] * 3])
    tm = torch.tensor([[True] * 8 + [False] * 5])
    b_s, b_t = net(src_p, tgt_p, enc(ps_p), enc(pt_p), sm, tm)
    assert (b_s[:, :6] - a_s).abs().max() < 1e-12 and (b_t[:, :8] - a_t).abs().max() < 1e-12


def test_permutation_equivariance():
    torch.manual_seed(2)
    net = InterleavedTransformer(D, H, ["self", "cross"]).double()
    src = torch.randn(1, 6, D, dtype=torch.float64)
    tgt = torch.randn(1, 8, D, dtype=torch.float64)
    ps = torch.randn(1, 6, 3, dtype=torch.float64)
    pt = torch.randn(1, 8, 3, dtype=torch.float64)
    a_s, a_t = net(src, tgt, enc(ps), enc(pt))
    i, j = torch.randperm(6), torch.randperm(8)
    b_s, b_t = net(src[:, i], tgt[:, j], enc(ps[:, i]), enc(pt[:, j]))
    assert (b_s - a_s[:, i]).abs().max() < 1e-12 and (b_t - a_t[:, j]).abs().max() < 1e-12


def test_common_translation_leaves_outputs_unchanged():
    torch.manual_seed(3)
    net = InterleavedTransformer(D, H, ["self", "cross"]).double()
    src = torch.randn(1, 6, D, dtype=torch.float64)
    tgt = torch.randn(1, 8, D, dtype=torch.float64)
    ps = torch.randn(1, 6, 3, dtype=torch.float64) * 0.2
    pt = torch.randn(1, 8, 3, dtype=torch.float64) * 0.2
    shift = torch.tensor([0.31, -0.52, 0.17], dtype=torch.float64)
    a = net(src, tgt, enc(ps), enc(pt))
    b = net(src, tgt, enc(ps + shift), enc(pt + shift))
    c = net(src, tgt, enc(ps + shift), enc(pt))  # relative positions changed: outputs change
    assert max((x - y).abs().max() for x, y in zip(a, b)) < 1e-9
    assert max((x - y).abs().max() for x, y in zip(a, c)) > 1e-3


def test_fully_masked_keys_give_no_nan():
    layer = AttentionLayer(D, H)
    x = torch.randn(2, 4, D, requires_grad=True)
    g = torch.randn(2, 5, D, requires_grad=True)
    mask = torch.tensor([[False] * 5, [True, False, True, False, False]])
    out = layer(x, g, None, None, mask)
    out.square().sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(x.grad).all() and torch.isfinite(g.grad).all()
    assert (g.grad[0] == 0).all()  # nothing was read from the fully masked element


def test_bad_input_raises():
    with pytest.raises(ValueError):
        AttentionLayer(26, 4)
    with pytest.raises(ValueError):
        InterleavedTransformer(D, H, ["self", "positioning"])
    with pytest.raises(ValueError, match=r"\(1, 4, 12\)"):
        AttentionLayer(D, H)(torch.zeros(1, 4, 12), torch.zeros(1, 4, 12))
