"""The pyramid: shapes, parameter count, frequencies, Rodrigues, identity start, save/load."""

from __future__ import annotations

import math

import pytest
import torch

from ndp.config import NDPConfig, preset
from ndp.pyramid import NDPLevel, NeuralDeformationPyramid, encode, level_frequency, rotate_axis_angle
from nonrigid.ops.se3 import axis_angle_to_matrix
from nonrigid.types import load_deformation


def _randomise(pyramid: NeuralDeformationPyramid, seed: int = 0, scale: float = 1.0) -> None:
    """Give every parameter a clearly non-initial value, so that a round trip is a real check."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in pyramid.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=gen, dtype=p.dtype))


def test_parameters_per_level_match_the_reference_count():
    pyramid = NeuralDeformationPyramid(preset("reference"))
    assert pyramid.num_levels == 9
    counts = [sum(p.numel() for p in level.parameters()) for level in pyramid.levels]
    # 6*128+128 + 2*(128*128+128) + 2*(128*3+3)
    assert counts == [34_694] * 9
    assert NeuralDeformationPyramid(preset("lndp")).num_levels == 10
    sim3 = sum(p.numel() for p in NDPLevel(1.0, motion="sim3").parameters())
    flow = sum(p.numel() for p in NDPLevel(1.0, motion="flow").parameters())
    assert (sim3, flow) == (34_694 + 129, 34_694 - 387)


def test_frequency_schedule_is_one_power_of_two_per_level():
    pyramid = NeuralDeformationPyramid(NDPConfig(levels=10, k0=-8))
    got = [level.frequency for level in pyramid.levels]
    assert got == [2.0 ** (i - 7) for i in range(10)]
    assert got[0] == 1 / 128 and got[8] == 2.0 and got[9] == 4.0
    assert level_frequency(0, -3) == 0.25


def test_encoding_is_sin_cos_per_axis_without_raw_xyz_or_pi():
    pts = torch.tensor([[0.3, -1.2, 2.5], [0.0, 0.0, 0.0]], dtype=torch.float64)
    f = 0.5
    got = encode(pts, f)
    x, y, z = pts[0].tolist()
    want0 = [math.sin(f * x), math.cos(f * x), math.sin(f * y), math.cos(f * y), math.sin(f * z), math.cos(f * z)]
    assert got.shape == (2, 6)
    assert torch.allclose(got[0], torch.tensor(want0, dtype=torch.float64), atol=1e-15)
    assert torch.equal(got[1], torch.tensor([0.0, 1.0] * 3, dtype=torch.float64))


@pytest.mark.parametrize("angle", [0.0, 1e-7, 5e-5, 1e-4, 2e-4, 0.3, 2.0, math.pi - 1e-3])
def test_vector_rodrigues_matches_the_matrix_twin(angle):
    gen = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(64, 3, generator=gen, dtype=torch.float64), dim=1)
    v = (angle * axis).requires_grad_()
    x = torch.randn(64, 3, generator=gen, dtype=torch.float64).requires_grad_()
    fast = rotate_axis_angle(v, x)
    slow = (axis_angle_to_matrix(v) @ x[..., None])[..., 0]
    assert torch.allclose(fast, slow, atol=1e-12), (fast - slow).abs().max()
    g = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    gv_fast, gx_fast = torch.autograd.grad(fast, (v, x), g)
    gv_slow, gx_slow = torch.autograd.grad(slow, (v, x), g)
    assert torch.isfinite(gv_fast).all() and torch.isfinite(gx_fast).all()
    assert torch.allclose(gv_fast, gv_slow, atol=1e-9), (gv_fast - gv_slow).abs().max()
    assert torch.allclose(gx_fast, gx_slow, atol=1e-12)


def test_rodrigues_is_a_rotation():
    gen = torch.Generator().manual_seed(2)
    v = torch.randn(100, 3, generator=gen, dtype=torch.float64)
    x = torch.randn(100, 3, generator=gen, dtype=torch.float64)
    y = rotate_axis_angle(v, x)
    assert torch.allclose(y.norm(dim=1), x.norm(dim=1), atol=1e-12)  # isometry
    assert torch.allclose((y * v).sum(1), (x * v).sum(1), atol=1e-12)  # the axis component is kept


def test_fresh_pyramid_is_near_identity_after_centring():
    gen = torch.Generator().manual_seed(3)
    pyramid = NeuralDeformationPyramid(preset("reference"))
    pyramid.reset_parameters(torch.Generator().manual_seed(0))
    src = torch.rand(500, 3, generator=gen) - 0.5
    pyramid.src_mean.copy_(torch.tensor([0.1, 0.2, 0.3]))
    pyramid.tgt_mean.copy_(torch.tensor([-1.0, 0.5, 2.0]))
    with torch.no_grad():
        warped = pyramid.warp(src)
    expected = src - pyramid.src_mean + pyramid.tgt_mean
    shift = (warped - expected).norm(dim=1)
    # heads are scaled by 0.001: each level moves a point by O(1e-3) only
    assert shift.max() < 0.03, shift.max()
    assert shift.max() > 0  # but it is a learnt field, not a hard-coded identity


def test_zero_rotation_gives_finite_values_and_gradients():
    level = NDPLevel(1.0)
    with torch.no_grad():
        level.rot_head.weight.zero_()
        level.rot_head.bias.zero_()
    pts = torch.randn(50, 3).requires_grad_()
    out = level(pts)
    out.square().sum().backward()
    assert torch.isfinite(out).all()
    grads = [p.grad for p in level.parameters()] + [pts.grad]
    assert all(torch.isfinite(g).all() for g in grads)
    assert level.rot_head.weight.grad.abs().sum() > 0  # the rotation can still start to learn


def test_warp_equals_composition_of_levels_in_centred_space():
    pyramid = NeuralDeformationPyramid(NDPConfig(levels=4, width=16))
    _randomise(pyramid, scale=0.3)
    pyramid.src_mean.copy_(torch.tensor([1.0, 2.0, 3.0]))
    pyramid.tgt_mean.copy_(torch.tensor([0.5, -0.5, 0.0]))
    pts = torch.randn(40, 3)
    with torch.no_grad():
        full = pyramid.warp(pts)
        centred = pts - pyramid.src_mean
        by_parts = pyramid.warp_levels(pyramid.warp_levels(centred, upto=2), start=2) + pyramid.tgt_mean
        manual = centred
        for level in pyramid.levels:
            manual = level(manual)
    assert torch.allclose(full, by_parts, atol=1e-6)
    assert torch.allclose(full, manual + pyramid.tgt_mean, atol=1e-6)
    with pytest.raises(ValueError):
        pyramid.warp_levels(centred, upto=5)


def test_warp_is_chunked_dtype_preserving_and_checks_shapes():
    pyramid = NeuralDeformationPyramid(NDPConfig(levels=3, width=16, warp_chunk=7))
    _randomise(pyramid, scale=0.3)
    pts = torch.randn(45, 3, dtype=torch.float64)
    with torch.no_grad():
        chunked = pyramid.warp(pts)
        pyramid.config = pyramid.config.replace(warp_chunk=1000)
        whole = pyramid.warp(pts)
    assert chunked.dtype == torch.float64 and chunked.shape == (45, 3)
    assert torch.allclose(chunked, whole, atol=1e-6)
    assert pyramid.warp(torch.zeros(0, 3)).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        pyramid.warp(torch.zeros(5, 2))


def test_double_precision_pyramid():
    pyramid = NeuralDeformationPyramid(NDPConfig(levels=2, width=8)).double()
    pts = torch.randn(10, 3, dtype=torch.float64)
    out = pyramid.warp(pts)
    assert out.dtype == torch.float64 and torch.isfinite(out).all()


@pytest.mark.parametrize("motion", ["se3", "sim3", "flow"])
def test_save_load_round_trip_restores_the_warp(tmp_path, motion):
    cfg = NDPConfig(levels=3, width=32, motion=motion)
    pyramid = NeuralDeformationPyramid(cfg)
    _randomise(pyramid, seed=5, scale=0.2)
    pyramid.src_mean.copy_(torch.tensor([0.3, -0.1, 0.7]))
    pyramid.tgt_mean.copy_(torch.tensor([-0.2, 0.4, 0.1]))
    pyramid.diagnostics = {"iterations": [3, 4, 5], "fallback": None}
    path = tmp_path / "deformation.pt"
    pyramid.save(path)
    loaded = load_deformation(path)
    assert isinstance(loaded, NeuralDeformationPyramid)
    assert loaded.config == cfg
    assert loaded.diagnostics == {"iterations": [3, 4, 5], "fallback": None}
    pts = torch.randn(100, 3)
    with torch.no_grad():
        assert torch.equal(loaded.warp(pts), pyramid.warp(pts))
    assert torch.equal(loaded.src_mean, pyramid.src_mean) and torch.equal(loaded.tgt_mean, pyramid.tgt_mean)
    # a fresh pyramid of the same config warps differently: the state dict did the work
    with torch.no_grad():
        assert not torch.allclose(NeuralDeformationPyramid(cfg).warp(pts), pyramid.warp(pts))


def test_init_kwargs_are_the_plain_config():
    cfg = preset("lndp", width=64)
    pyramid = NeuralDeformationPyramid(cfg)
    kwargs = pyramid.init_kwargs()
    assert kwargs == cfg.to_dict()
    assert all(isinstance(v, (int, float, str, bool, type(None))) for v in kwargs.values())
    assert NeuralDeformationPyramid(**kwargs).config == cfg


@pytest.mark.parametrize("motion", ["se3", "sim3", "flow"])
def test_the_no_grad_path_equals_the_layer_by_layer_one(motion):
    """NDPLevel.move without autograd (fused heads, in-place ReLUs) against the autograd path written out here with
    nn.Linear calls, in double precision, for every motion kind."""
    pyramid = NeuralDeformationPyramid(NDPConfig(levels=3, width=16, motion=motion)).double()
    _randomise(pyramid, scale=0.5)
    pts = torch.randn(300, 3, dtype=torch.float64)
    want = pts - pyramid.src_mean
    for level in pyramid.levels:
        h = torch.relu(level.input(level.encode(want)))
        for layer in level.hidden:
            h = torch.relu(layer(h))
        trans = level.output_scale * level.trans_head(h)
        if motion == "flow":
            want = want + trans
            continue
        moved = rotate_axis_angle(level.output_scale * level.rot_head(h), want, level.rotation_eps)
        if motion == "sim3":
            moved = (1.0 + level.output_scale * level.scale_head(h)) * moved
        want = moved + trans
    want = want + pyramid.tgt_mean
    with torch.no_grad():
        fast = pyramid.warp(pts)
    assert (fast - pts).abs().max() > 1e-3  # the levels move the points
    torch.testing.assert_close(fast, want, rtol=0, atol=1e-12)
    with torch.enable_grad():
        torch.testing.assert_close(pyramid.warp(pts), want, rtol=0, atol=1e-12)
