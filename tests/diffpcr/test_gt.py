"""E⁰ from ground truth: mutual NN against a loop twin, padding, the full GT chain on a synthetic pair."""

from __future__ import annotations

import torch

from nonrigid.flow import idw_interpolate
from nonrigid.ops import uniform_rotation
from diffpcr.gt import coarse_gt_flow, coarse_gt_matrix, gt_warp, mutual_nn_matrix


def loop_mutual(src, tgt, radius):
    n, m = len(src), len(tgt)
    d = [[float(((src[i] - tgt[j]) ** 2).sum().sqrt()) for j in range(m)] for i in range(n)]
    out = torch.zeros(n, m)
    for i in range(n):
        j = min(range(m), key=lambda jj: d[i][jj])
        i_back = min(range(n), key=lambda ii: d[ii][j])
        if i_back == i and d[i][j] < radius:
            out[i, j] = 1
    return out


def test_mutual_nn_matches_loop_twin_with_padding():
    gen = torch.Generator().manual_seed(0)
    src = torch.rand(2, 30, 3, generator=gen, dtype=torch.float64)
    tgt = torch.rand(2, 25, 3, generator=gen, dtype=torch.float64)
    sm = torch.zeros(2, 30, dtype=torch.bool)
    tm = torch.zeros(2, 25, dtype=torch.bool)
    sm[0], tm[0] = True, True
    sm[1, :17], tm[1, :20] = True, True
    src[1, 17:] = tgt[1, 20:23].repeat(5, 1)[:13]  # padded nodes sitting on padded targets: must not match
    got = mutual_nn_matrix(src, tgt, sm, tm, radius=0.15)
    for b, (n, m) in enumerate(((30, 25), (17, 20))):
        ref = loop_mutual(src[b, :n], tgt[b, :m], 0.15)
        assert torch.equal(got[b, :n, :m].float(), ref)
        assert got[b].sum() == ref.sum()
    assert got[0].sum() > 3  # the test is not vacuous
    assert (got.sum(2) <= 1).all() and (got.sum(1) <= 1).all()


def test_coarse_gt_flow_is_idw_and_layouts_agree():
    gen = torch.Generator().manual_seed(1)
    dense = [torch.rand(80, 3, generator=gen, dtype=torch.float64), torch.rand(50, 3, generator=gen, dtype=torch.float64)]
    flow = [torch.randn(80, 3, generator=gen, dtype=torch.float64), torch.randn(50, 3, generator=gen, dtype=torch.float64)]
    nodes = torch.rand(2, 10, 3, generator=gen, dtype=torch.float64)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 7:] = False
    got = coarse_gt_flow(nodes, mask, dense, flow)
    for b in range(2):
        ref = idw_interpolate(nodes[b], dense[b], flow[b], k=3, radius=None)
        n = int(mask[b].sum())
        assert (got[b, :n] - ref[:n]).abs().max() < 1e-14
    assert (got[1, 7:] == 0).all()
    padded = torch.zeros(2, 80, 3, dtype=torch.float64)
    padded_flow = torch.zeros(2, 80, 3, dtype=torch.float64)
    for b in range(2):
        padded[b, : len(dense[b])], padded_flow[b, : len(dense[b])] = dense[b], flow[b]
    again = coarse_gt_flow(nodes, mask, padded, padded_flow, dense_lengths=torch.tensor([80, 50]))
    assert (again - got).abs().max() < 1e-14


def test_gt_matrix_recovers_a_known_permutation():
    gen = torch.Generator().manual_seed(2)
    n_dense, n = 400, 40
    dense = torch.rand(n_dense, 3, generator=gen, dtype=torch.float64)
    dflow = 0.05 * torch.sin(3 * dense)  # smooth deformation
    nodes = dense[torch.randperm(n_dense, generator=gen)[:n]]  # coarse nodes on dense points: IDW is exact there
    rot = uniform_rotation(gen, dtype=torch.float64)
    trans = torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)
    # 4DMatch relation: target = R (s + flow) + t
    warped = (nodes + 0.05 * torch.sin(3 * nodes)) @ rot.T + trans
    perm = torch.randperm(n, generator=gen)
    keep = perm[:30]  # 10 source nodes have no counterpart in the target
    tgt = warped[keep] + 1e-3 * torch.randn(30, 3, generator=gen, dtype=torch.float64)
    tgt = torch.cat([tgt, torch.rand(6, 3, generator=gen, dtype=torch.float64) + 5.0])  # far-away extras
    mat = coarse_gt_matrix(nodes[None], tgt[None], torch.ones(1, n, dtype=torch.bool), torch.ones(1, 36, dtype=torch.bool),
                           [dense], [dflow], rot[None], trans[None], radius=0.024)
    expect = torch.zeros(n, 36, dtype=torch.float64)
    expect[keep, torch.arange(30)] = 1.0
    assert torch.equal(mat[0], expect)
    assert mat.dtype == torch.float64


def test_gt_warp_formula():
    gen = torch.Generator().manual_seed(3)
    c = torch.randn(1, 5, 3, generator=gen, dtype=torch.float64)
    f = torch.randn(1, 5, 3, generator=gen, dtype=torch.float64)
    rot = uniform_rotation(gen, dtype=torch.float64)[None]
    t = torch.randn(1, 3, generator=gen, dtype=torch.float64)
    ref = torch.stack([rot[0] @ (c[0, i] + f[0, i]) + t[0] for i in range(5)])
    assert (gt_warp(c, f, rot, t)[0] - ref).abs().max() < 1e-14
