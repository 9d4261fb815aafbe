"""KPFCN backbone: shapes and padding, translation invariance on the grid lattice, gradients, batch composition
under each norm, shadow columns, and the paper-size layout (built on the meta device)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from diffpcr.backbone import KPFCNBackbone, level_widths
from diffpcr.config import BackboneConfig
from diffpcr.preprocess import build_batch
from diffpcr.types import CoarseFeatures


def tiny_cfg(**kw) -> BackboneConfig:
    base = dict(first_subsampling_dl=0.03, first_feats=8, feature_dim=12, neighbour_limits=[16, 16, 16, 16],
                grid_arithmetic="float64")
    base.update(kw)
    return BackboneConfig(**base)


def shell(seed: int, n: int, dtype=torch.float64, radius=0.3) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    r = radius * (1 + 0.15 * torch.rand(n, 1, generator=gen, dtype=torch.float64))
    return (d * r).to(dtype)


def model(cfg: BackboneConfig, dtype=torch.float64, seed=0) -> KPFCNBackbone:
    torch.manual_seed(seed)
    return KPFCNBackbone(cfg).to(dtype)


def test_shapes_padding_and_masks_for_two_pairs():
    cfg = tiny_cfg()
    srcs, tgts = [shell(0, 190), shell(1, 110)], [shell(2, 150), shell(3, 230)]
    batch = build_batch(srcs, tgts, cfg)
    net = model(cfg)
    with torch.no_grad():
        out = net(batch)
        stacked = net.encode(batch)
    assert isinstance(out, CoarseFeatures)
    counts = batch.lengths[2].tolist()
    n_src, n_tgt = counts[0::2], counts[1::2]
    assert n_src[0] != n_src[1] and n_tgt[0] != n_tgt[1]  # padding really happens
    B, N, M = 2, max(n_src), max(n_tgt)
    assert out.src_points.shape == (B, N, 3) and out.tgt_points.shape == (B, M, 3)
    assert out.src_feats.shape == (B, N, 12) and out.tgt_feats.shape == (B, M, 12)
    assert out.src_mask.dtype == torch.bool and out.src_mask.sum(1).tolist() == n_src
    assert out.tgt_mask.sum(1).tolist() == n_tgt
    assert out.src_input_lengths.tolist() == [190, 110] and out.tgt_input_lengths.tolist() == [150, 230]
    # valid rows are the stacked coarse level, in order; padded rows are zeros
    pts = batch.points[2].split(counts)
    feats = stacked.split(counts)
    for b in range(B):
        assert torch.equal(out.src_points[b, :n_src[b]], pts[2 * b])
        assert torch.equal(out.tgt_points[b, :n_tgt[b]], pts[2 * b + 1])
        assert torch.equal(out.src_feats[b, :n_src[b]], feats[2 * b])
        assert torch.equal(out.tgt_feats[b, :n_tgt[b]], feats[2 * b + 1])
        assert torch.all(out.src_feats[b, n_src[b]:] == 0) and torch.all(out.src_points[b, n_src[b]:] == 0)
        assert torch.all(out.tgt_feats[b, n_tgt[b]:] == 0)
    assert torch.all(out.src_mask[:, :1])  # every cloud has coarse nodes
    assert torch.isfinite(stacked).all()


def test_translation_by_coarsest_voxel_multiples_is_exact_and_other_shifts_are_not():
    # KPConv sees relative positions only, and the grid anchored at floor(min/dl)·dl is the absolute lattice
    # floor(p/dl): a shift by a multiple of the coarsest voxel (dl_3 = 8·dl_0, a multiple of every dl_l) maps
    # every voxel of every level onto a voxel, so memberships, neighbour sets and features are unchanged
    # (float64 grid arithmetic: float32 keys round differently for shifted points near voxel faces).
    cfg = tiny_cfg()
    src, tgt = shell(4, 200), shell(5, 180)
    net = model(cfg)
    dl_max = cfg.first_subsampling_dl * 2 ** (cfg.num_levels - 1)
    shift = torch.tensor([3.0, -2.0, 5.0], dtype=torch.float64) * dl_max
    with torch.no_grad():
        base = net(build_batch([src], [tgt], cfg))
        moved = net(build_batch([src + shift], [tgt - 2 * shift], cfg))
        off = net(build_batch([src + 0.37 * cfg.first_subsampling_dl], [tgt], cfg))
    assert moved.src_feats.shape == base.src_feats.shape
    err = max((moved.src_feats - base.src_feats).abs().max().item(),
              (moved.tgt_feats - base.tgt_feats).abs().max().item())
    assert err < 1e-9, f"features changed by {err} under a lattice translation"
    assert (moved.src_points - shift - base.src_points).abs().max() < 1e-12
    assert (moved.tgt_points + 2 * shift - base.tgt_points).abs().max() < 1e-12
    # a shift that is not a lattice multiple moves voxel boundaries relative to the points: features change
    if off.src_feats.shape == base.src_feats.shape:
        assert (off.src_feats - base.src_feats).abs().max() > 1e-3
    else:
        assert off.src_feats.shape[1] != base.src_feats.shape[1]


def test_gradients_reach_every_parameter():
    cfg = tiny_cfg(grid_arithmetic="float32")
    batch = build_batch([shell(6, 150, torch.float32), shell(7, 120, torch.float32)],
                        [shell(8, 140, torch.float32), shell(9, 160, torch.float32)], cfg)
    net = model(cfg, torch.float32)
    out = net(batch)
    gen = torch.Generator().manual_seed(1)
    loss = (out.src_feats * torch.randn(out.src_feats.shape, generator=gen) * out.src_mask[..., None]).sum() + \
        (out.tgt_feats * torch.randn(out.tgt_feats.shape, generator=gen) * out.tgt_mask[..., None]).sum()
    loss.backward()
    names = [name for name, _ in net.named_parameters()]
    assert any("levels.3" in n for n in names) and any("strided.2" in n for n in names)
    for name, p in net.named_parameters():
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"
        assert p.grad.abs().sum() > 0, f"{name} has an all-zero gradient"


@pytest.mark.parametrize("norm,independent", [("instance_stack", False), ("instance_cloud", True),
                                               ("group", True)])
def test_batch_composition_dependence_per_norm(norm, independent):
    # The reference norm (InstanceNorm1d over the stacked batch) makes a pair's features depend on the other
    # pairs of its batch; per-cloud instance norm and group norm do not.
    cfg = tiny_cfg(norm=norm)
    pair0 = ([shell(10, 160)], [shell(11, 140)])
    other = (shell(12, 200, radius=0.5), shell(13, 120, radius=0.2))
    net = model(cfg)
    with torch.no_grad():
        alone = net(build_batch(*pair0, cfg))
        together = net(build_batch(pair0[0] + [other[0]], pair0[1] + [other[1]], cfg))
    n = alone.src_feats.shape[1]
    diff = (together.src_feats[0, :n] - alone.src_feats[0]).abs().max().item()
    if independent:
        assert diff < 1e-10
    else:
        assert diff > 1e-4


def test_extra_shadow_columns_in_conv_neighbours_change_nothing():
    cfg = tiny_cfg()
    batch = build_batch([shell(14, 150)], [shell(15, 160)], cfg)
    net = model(cfg)
    padded = dataclasses.replace(batch, neighbours=[
        torch.cat([nbr, torch.full((nbr.shape[0], 5), nbr.shape[0])], dim=1) for nbr in batch.neighbours])
    with torch.no_grad():
        a, b = net.encode(batch), net.encode(padded)
    # each shadow term is an exact zero; only the BLAS summation order over the wider matrix may differ
    assert (a - b).abs().max().item() < 1e-12


def test_paper_layout_and_dtype_check():
    cfg = BackboneConfig()  # paper / 4DMatch: first_feats 128, d 528
    assert level_widths(cfg) == [256, 512, 1024, 2048]
    with torch.device("meta"):
        net = KPFCNBackbone(cfg)
    assert net.simple.conv.weights.shape == (15, 1, 128)
    assert net.levels[0][0].conv.weights.shape == (15, 64, 64)  # resnetb 128 → 256, bottleneck 64
    assert net.strided[2].conv.weights.shape == (15, 256, 256)  # level 2 → 3, width 1024
    assert net.levels[3][1].unary2.linear.weight.shape == (2048, 512)
    (head,) = net.decoder
    assert head.linear.weight.shape == (1024, 3072)  # upsampled 2048 ‖ skip 1024 → 1024
    assert net.coarse_out.weight.shape == (528, 1024) and net.coarse_out.bias is not None
    assert abs(net.levels[2][0].conv.radius - 2.5 * 0.04) < 1e-15  # level 2 grid 0.04 m
    # a float64 batch into a float32 model is refused with the dtypes named
    small = tiny_cfg()
    batch = build_batch([shell(16, 100)], [shell(17, 100)], small)
    with pytest.raises(ValueError, match="float64.*float32"):
        KPFCNBackbone(small)(batch)
