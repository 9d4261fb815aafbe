"""Training throughput changes that must not change results: the neighbour sort, the upsample levels the backbone
never reads, the float32 kernel influences, the max-pool's gather, and the preprocessing cache (same batch
tensors without augmentation; with it, the design's promise: same points, flow and motion, topology of the
unaugmented clouds)."""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest
import torch

from diffpcr.data import FourDMatchPairs, collate
from diffpcr.kpconv import kernel_disposition, kernel_influence, max_pool
from diffpcr.model import DiffPCR, load_checkpoint
from diffpcr.preprocess import (_sort_by_distance_then_index, assemble_batch, build_batch, cloud_topology,
                                used_upsample_levels)
from diffpcr.train import TrainOptions, train
from tests.helpers import tiny_config


def _batches_equal(a, b) -> None:
    for name in ("points", "neighbours", "pools", "upsamples", "lengths"):
        for level, (x, y) in enumerate(zip(getattr(a, name), getattr(b, name))):
            assert x.dtype == y.dtype and torch.equal(x, y), f"{name}, level {level}"
    assert torch.equal(a.features, b.features)


def test_packed_sort_orders_as_lexsort_with_ties_and_dropped_entries():
    rng = np.random.default_rng(0)
    sq = rng.integers(0, 6, size=(200, 30)).astype(np.float32) * np.float32(0.25)  # many exact ties
    sq[rng.random(sq.shape) < 0.2] = np.inf
    local = np.stack([rng.permutation(1000)[:30] for _ in range(200)])
    got, keep = _sort_by_distance_then_index(sq, local)
    order = np.lexsort((local, sq), axis=1)
    assert np.array_equal(got, np.take_along_axis(local, order, axis=1))
    assert np.array_equal(keep, np.isfinite(np.take_along_axis(sq, order, axis=1)))
    got64, keep64 = _sort_by_distance_then_index(sq.astype(np.float64), local)  # the lexsort path
    assert np.array_equal(got64, got) and np.array_equal(keep64, keep)


@pytest.mark.parametrize("subsample_input", [False, True])
def test_assembled_batch_equals_build_batch(subsample_input):
    cfg = dataclasses.replace(tiny_config().backbone, subsample_input=subsample_input)
    rng = np.random.default_rng(1)
    clouds = [torch.from_numpy(rng.normal(scale=0.3, size=(n, 3))).float() for n in (300, 260, 240, 280)]
    src, tgt = clouds[0::2], clouds[1::2]
    for levels in (None, used_upsample_levels(cfg)):
        tops = [cloud_topology(c, cfg, levels) for c in clouds]
        _batches_equal(assemble_batch(src, tgt, tops, cfg), build_batch(src, tgt, cfg, levels))


def test_skipped_upsample_levels_leave_the_backbone_output_unchanged():
    cfg = tiny_config()
    model = DiffPCR(cfg).eval()
    rng = np.random.default_rng(2)
    src, tgt = (torch.from_numpy(rng.normal(scale=0.3, size=(n, 3))).float() for n in (350, 320))
    full = build_batch([src], [tgt], cfg.backbone)
    used = build_batch([src], [tgt], cfg.backbone, used_upsample_levels(cfg.backbone))
    for level in range(cfg.backbone.num_levels - 1):
        if level in used_upsample_levels(cfg.backbone):
            assert torch.equal(used.upsamples[level], full.upsamples[level])
        else:
            assert used.upsamples[level].shape == (full.points[level].shape[0], 0)
    with torch.no_grad():
        a, b = model.encode(full), model.encode(used)
    assert torch.equal(a.src_feats, b.src_feats) and torch.equal(a.tgt_feats, b.tgt_feats)


def test_float32_influences_match_float64_and_are_zero_at_the_centre():
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.normal(scale=0.05, size=(120, 3))).float()
    nbr = torch.from_numpy(np.argsort(((pts[:, None] - pts[None]) ** 2).sum(-1).numpy(), axis=1)[:, :10])
    nbr[:, -2:] = pts.shape[0]  # shadow slots
    kp = kernel_disposition(15, 0.05).float()
    got = kernel_influence(pts, pts, nbr, kp, 0.04)
    ref = kernel_influence(pts.double(), pts.double(), nbr, kp.double(), 0.04)
    assert got.dtype == torch.float32 and (got.double() - ref).abs().max() < 1e-6
    assert torch.equal(got[:, 0, 0], torch.ones(120))  # the self-neighbour on the centre kernel point: d = 0
    assert torch.equal(got[:, -2:], torch.zeros(120, 2, 15))


def test_max_pool_gives_the_amax_values_and_gradient():
    rng = np.random.default_rng(4)
    x = torch.from_numpy(rng.normal(size=(60, 7))).requires_grad_()
    nbr = torch.from_numpy(rng.integers(0, 61, size=(40, 9)))  # index 60 = shadow (a zero row)
    weights = torch.from_numpy(rng.normal(size=(40, 7)))
    (max_pool(x, nbr) * weights).sum().backward()
    got_grad = x.grad.clone()
    x.grad = None
    padded = torch.cat([x, x.new_zeros(1, 7)])
    ref = padded[nbr].amax(dim=1)
    (ref * weights).sum().backward()
    assert torch.equal(max_pool(x, nbr), ref)
    assert torch.allclose(got_grad, x.grad, rtol=0, atol=1e-15)


def _sample_sets(data, cfg, augment):
    plain = FourDMatchPairs(data / "train", cfg, augment=augment, seed=0)
    cached = FourDMatchPairs(data / "train", cfg, augment=augment, seed=0, cache_preprocessing=True)
    return plain, cached


def test_cache_without_augmentation_gives_the_same_batches_in_every_epoch(data):
    cfg = tiny_config()
    plain, cached = _sample_sets(data, cfg, augment=False)
    for epoch in (0, 1):
        items = [(epoch, 0), (epoch, 2)]
        a = collate([plain[i] for i in items], cfg.backbone)
        b = collate([cached[i] for i in items], cfg.backbone)
        _batches_equal(a.kp, b.kp)
    assert cached.cache_stats["pairs"] == 2  # computed in epoch 0, reused in epoch 1


def test_cache_with_augmentation_keeps_points_and_motion_and_the_unaugmented_topology(data):
    cfg = tiny_config()
    plain, cached = _sample_sets(data, cfg, augment=True)
    clean = FourDMatchPairs(data / "train", cfg, augment=False, seed=0)
    items = [(1, 0), (1, 1)]
    a = collate([plain[i] for i in items], cfg.backbone)
    b = collate([cached[i] for i in items], cfg.backbone)
    assert torch.equal(a.kp.points[0], b.kp.points[0])  # the augmented input, unchanged
    for x, y in zip(a.dense_src + a.s2t_flow + [a.rot, a.trans], b.dense_src + b.s2t_flow + [b.rot, b.trans]):
        assert torch.equal(x, y)
    reference = collate([clean[i] for i in items], cfg.backbone)  # the same pairs without augmentation
    for name in ("neighbours", "pools", "upsamples", "lengths"):
        for x, y in zip(getattr(reference.kp, name), getattr(b.kp, name)):
            assert torch.equal(x, y), name


def test_cached_rotation_moves_the_coarse_nodes_rigidly(data):
    cfg = tiny_config(train={"augment_noise": 0.0, "augment_rotation_prob": 1.0, "augment_rotation_deg": 180.0})
    cached = FourDMatchPairs(data / "train", cfg, augment=True, seed=0, cache_preprocessing=True)
    clean = FourDMatchPairs(data / "train", cfg, augment=False, seed=0)
    turned, still = cached[(0, 1)], clean[1]
    b = collate([turned], cfg.backbone).kp
    r = collate([still], cfg.backbone).kp
    # the rotated cloud is the one whose input moved; its nodes at every level are the rotated nodes
    rotated = 0
    for cloud, (moved, orig) in enumerate(((turned.src, still.src), (turned.tgt, still.tgt))):
        if torch.equal(moved, orig):
            continue
        rotated += 1
        a = torch.linalg.lstsq(orig.double(), moved.double()).solution  # moved = orig @ a
        for level in range(cfg.backbone.num_levels):
            rows = slice(0, int(r.lengths[level][0])) if cloud == 0 else slice(int(r.lengths[level][0]), None)
            assert torch.allclose(b.points[level][rows].double(), r.points[level][rows].double() @ a, atol=1e-5)
    assert rotated == 1


def test_train_with_the_cache_and_no_augmentation_ends_with_the_same_weights(tmp_path, data):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        plain = {"augment_noise": 0.0, "augment_rotation_prob": 0.0}
        train(tiny_config(train=plain), TrainOptions(data=data, out=tmp_path / "a", max_steps=4, val_steps=1,
                                                     progress=False))
        train(tiny_config(train={**plain, "cache_preprocessing": True}),
              TrainOptions(data=data, out=tmp_path / "b", max_steps=4, val_steps=1, progress=False, workers=1))
    finally:
        torch.set_num_threads(before)
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a.payload["step"] == b.payload["step"] == 4  # two epochs of two batches: the cache is reused
    for key, value in a.model_state.items():
        assert torch.equal(value, b.model_state[key]), key


def test_max_pool_sends_the_gradient_of_ties_to_the_first_maximal_slot():
    """Integer features (many exact ties), duplicate and shadow slots: the value is the amax and the gradient of
    each (query, channel) goes to the support row of its first maximal slot (a slot-by-slot twin)."""
    rng = np.random.default_rng(5)
    x = torch.from_numpy(rng.integers(-2, 3, size=(50, 6)).astype(np.float64)).requires_grad_()
    nbr = torch.from_numpy(rng.integers(0, 51, size=(37, 8)))
    weights = torch.from_numpy(rng.normal(size=(37, 6)))
    out = max_pool(x, nbr)
    (out * weights).sum().backward()
    padded = torch.cat([x.detach(), torch.zeros(1, 6, dtype=torch.float64)])
    assert torch.equal(out.detach(), padded[nbr].amax(dim=1))
    twin = torch.zeros(51, 6, dtype=torch.float64)
    for i in range(37):
        for c in range(6):
            column = [float(padded[j, c]) for j in nbr[i].tolist()]
            twin[int(nbr[i, column.index(max(column))]), c] += float(weights[i, c])
    assert torch.allclose(x.grad, twin[:50], rtol=0, atol=1e-12)


def test_fused_adam_takes_the_loop_adams_steps():
    from diffpcr.config import presets
    from diffpcr.train import build_optimizer

    cfg = presets()["small"].train
    gen = torch.Generator().manual_seed(0)
    fused_model = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Linear(7, 3))
    loop_model = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Linear(7, 3))
    loop_model.load_state_dict(fused_model.state_dict())
    fused = build_optimizer(fused_model, cfg)
    loop = torch.optim.Adam(loop_model.parameters(), lr=cfg.lr, betas=tuple(cfg.adam_betas),
                            weight_decay=cfg.weight_decay)
    assert fused.param_groups[0]["fused"] and not loop.param_groups[0]["fused"]
    for _ in range(5):
        x = torch.randn(11, 5, generator=gen)
        for model, opt in ((fused_model, fused), (loop_model, loop)):
            opt.zero_grad()
            model(x).square().sum().backward()
            opt.step()
    for a, b in zip(fused_model.parameters(), loop_model.parameters()):
        assert (a - b).abs().max() < 1e-6


def test_resuming_a_checkpoint_of_the_loop_adam_continues_fused():
    from types import SimpleNamespace

    from diffpcr.config import presets
    from diffpcr.train import build_optimizer, build_scheduler, resume_training

    cfg = presets()["small"].train
    model = torch.nn.Linear(4, 2)
    old = torch.optim.Adam(model.parameters(), lr=cfg.lr)  # as saved before the fused kernel
    model(torch.ones(1, 4)).sum().backward()
    old.step()
    saved = SimpleNamespace(payload={"optimizer": old.state_dict()}, model_state=model.state_dict())
    opt = build_optimizer(model, cfg)
    resume_training(saved, model, opt, build_scheduler(opt, cfg), 1)
    assert opt.param_groups[0]["fused"] and opt.param_groups[0]["lr"] == cfg.lr
    assert float(opt.state[model.weight]["step"]) == 1.0
    model(torch.ones(1, 4)).sum().backward()
    opt.step()  # the fused kernel runs on the loaded state
    assert float(opt.state[model.weight]["step"]) == 2.0


def test_keep_freed_memory_applies_on_glibc():
    import platform
    import subprocess
    import sys

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    # in a child, so that the test process keeps its allocator settings
    code = "from diffpcr.train import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"
