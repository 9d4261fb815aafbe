"""The per-level optimiser: stopping rule, fallbacks, determinism, recovery of a known deformation."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

import ndp.optimizer as ndp_optimizer
from ndp.config import NDPConfig, preset
from ndp.losses import chamfer_l1
from ndp.optimizer import EarlyStopper, NDPOptimizer, resolve_loss_mode


def run_stopper(losses, **kwargs):
    """Index at which the stopper stops on the scripted sequence, and why (None: never)."""
    stopper = EarlyStopper(**kwargs)
    for i, value in enumerate(losses):
        reason = stopper.update(value)
        if reason is not None:
            return i, reason
    return None, None


def test_stopper_stops_below_stop_loss_before_stepping():
    assert run_stopper([0.5, 0.1, 5e-5, 0.2]) == (2, "stop_loss")


def test_stopper_constant_loss_stops_at_the_sixteenth_evaluation():
    # evaluation 0 is compared with L_prev = 1e6 (no stall); evaluations 1..15 each stall once
    assert run_stopper([0.3] * 100) == (15, "patience")


def test_stopper_counter_is_cumulative_never_reset():
    # stall, big change, stall, big change, ... : the 15th stall is evaluation 29
    seq, value = [1.0], 1.0
    for i in range(60):
        value = value if i % 2 == 0 else value * 0.9
        seq.append(value)
    assert run_stopper(seq) == (29, "patience")
    assert run_stopper(seq, patience=16) == (31, "patience")
    # the optional reset-on-progress rule never stops on this sequence
    assert run_stopper(seq, reset=True) == (None, None)
    assert run_stopper([0.3] * 100, reset=True) == (15, "patience")


def test_stopper_updates_prev_loss_on_every_evaluation():
    # a steady 0.05 % decrease stalls every time when L_prev follows L (the reference); a rule
    # that froze L_prev during stalls would see the gap exceed 0.1 % after two steps
    seq = [1.0 * (1 - 5e-4) ** i for i in range(100)]
    assert run_stopper(seq) == (15, "patience")


def test_stopper_initial_prev_and_tolerance():
    # first loss within 0.1 % of the initial L_prev counts as a stall
    stopper = EarlyStopper(initial=1.0, patience=1)
    assert stopper.update(0.9995) == "patience"
    stopper = EarlyStopper(initial=1.0, patience=1)
    assert stopper.update(0.99) is None and stopper.prev == 0.99


def test_stopper_non_finite_stops():
    assert run_stopper([1.0, 0.5, math.nan]) == (2, "non_finite")
    assert run_stopper([1.0, math.inf]) == (1, "non_finite")


def test_resolve_loss_mode():
    assert resolve_loss_mode("auto", 0, 0.0) == "chamfer"
    assert resolve_loss_mode("auto", 10, 0.0) == "landmark"
    assert resolve_loss_mode("auto", 10, 0.1) == "mixed"
    assert resolve_loss_mode("chamfer", 10, 0.1) == "chamfer"


def smooth_pair(n: int = 300, seed: int = 0):
    """Points on an ellipsoid, bent, rotated 10° and shifted; the target is shuffled.

    Returns src (n, 3), gt_warped (n, 3) (index-aligned with src) and tgt (n, 3).
    """
    gen = torch.Generator().manual_seed(seed)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=1)
    src = dirs * torch.tensor([0.4, 0.25, 0.15], dtype=torch.float64)
    bent = src.clone()
    bent[:, 2] += 0.08 * torch.sin(4 * src[:, 0])
    bent[:, 1] += 0.16 * src[:, 0] ** 2
    a = math.radians(10)
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                       dtype=torch.float64)
    gt = bent @ rot.T + torch.tensor([0.05, 0.0, -0.03], dtype=torch.float64)
    tgt = gt[torch.randperm(n, generator=gen)]
    return src.float(), gt.float(), tgt.float()


def epe(deformation, src, gt) -> float:
    with torch.no_grad():
        return float((deformation.warp(src) - gt).norm(dim=1).mean())


def test_chamfer_ndp_recovers_a_smooth_deformation():
    src, gt, tgt = smooth_pair()
    before = float((src - gt).norm(dim=1).mean())
    result = NDPOptimizer(preset("reference", max_iters=200)).fit(src, tgt)
    after = epe(result.deformation, src, gt)
    assert before > 0.08
    assert after < 0.1 * before, (before, after)
    assert len(result.loss_history) == 9 and result.iterations == [len(h) for h in result.loss_history]
    assert all(math.isfinite(v) for h in result.loss_history for v in h)


def test_landmark_ndp_recovers_from_oracle_landmarks():
    src, gt, tgt = smooth_pair()
    idx = torch.arange(0, 300, 3)
    result = NDPOptimizer(preset("lndp", max_iters=200, stop_loss=1e-6)).fit(src, tgt, src[idx], gt[idx])
    assert result.diagnostics["loss_mode"] == "landmark" and result.diagnostics["num_landmarks"] == 100
    assert epe(result.deformation, src, gt) < 0.01


def test_robust_landmark_loss_resists_gross_outliers():
    src, gt, tgt = smooth_pair()
    gen = torch.Generator().manual_seed(3)
    idx = torch.randperm(300, generator=gen)[:120]
    tgt_l = gt[idx].clone()
    tgt_l[:40] = tgt_l[:40] + 0.3 * torch.nn.functional.normalize(torch.randn(40, 3, generator=gen), dim=1)
    errors = {}
    for kind in ("l2", "geman_mcclure"):
        cfg = preset("lndp", max_iters=200, landmark_loss=kind, landmark_scale=0.03,
                     landmark_scale_adaptive=3.0, stop_loss=1e-7)
        errors[kind] = epe(NDPOptimizer(cfg).fit(src, tgt, src[idx], tgt_l).deformation, src, gt)
    assert errors["geman_mcclure"] < 0.5 * errors["l2"], errors


def test_same_seed_same_result_other_seed_other_result():
    src, _, tgt = smooth_pair(120)
    cfg = preset("reference", levels=3, max_iters=20)
    a = NDPOptimizer(cfg).fit(src, tgt)
    b = NDPOptimizer(cfg).fit(src, tgt)
    c = NDPOptimizer(cfg.replace(seed=1)).fit(src, tgt)
    with torch.no_grad():
        assert torch.equal(a.deformation.warp(src), b.deformation.warp(src))
        assert not torch.equal(a.deformation.warp(src), c.deformation.warp(src))
    assert a.loss_history == b.loss_history


def test_callbacks_see_every_evaluation():
    src, _, tgt = smooth_pair(80)
    seen = []
    result = NDPOptimizer(preset("reference", levels=3, max_iters=7)).fit(
        src, tgt, callbacks=[lambda level, it, loss: seen.append((level, it, loss))])
    assert len(seen) == sum(result.iterations)
    assert [s[2] for s in seen] == [v for h in result.loss_history for v in h]
    assert seen[0][:2] == (0, 0) and {s[0] for s in seen} == {0, 1, 2}


def test_each_level_works_on_the_previous_warped_samples():
    """With every point sampled, the last recorded loss equals the chamfer of the full warp."""
    src, _, tgt = smooth_pair(150)
    result = NDPOptimizer(preset("reference", levels=4, max_iters=60, samples=1000)).fit(src, tgt)
    assert result.stop_reasons[-1] in ("patience", "stop_loss")  # no step after the last evaluation
    with torch.no_grad():
        final = chamfer_l1(result.deformation.warp(src), tgt).item()
    assert final == pytest.approx(result.loss_history[-1][-1], rel=1e-4)


def test_max_iters_and_converged_flag():
    src, _, tgt = smooth_pair(80)
    result = NDPOptimizer(preset("reference", levels=2, max_iters=3)).fit(src, tgt)
    assert result.iterations == [3, 3] and result.stop_reasons == ["max_iters", "max_iters"]
    assert result.converged is False


@pytest.mark.parametrize("k", [0, 2])
def test_too_few_landmarks_fall_back_to_chamfer_with_a_warning(k):
    src, gt, tgt = smooth_pair(100)
    with pytest.warns(RuntimeWarning, match="falling back"):
        result = NDPOptimizer(preset("lndp", levels=3, max_iters=5)).fit(src, tgt, src[:k], gt[:k])
    assert result.diagnostics["fallback"] == "chamfer"
    assert result.diagnostics["loss_mode"] == "chamfer"
    assert result.deformation.diagnostics["fallback"] == "chamfer"
    assert all(math.isfinite(v) for h in result.loss_history for v in h)
    with torch.no_grad():
        assert torch.isfinite(result.deformation.warp(src)).all()


def test_zero_confidence_landmarks_do_not_count():
    src, gt, tgt = smooth_pair(100)
    cfg = preset("lndp", levels=2, max_iters=3, use_confidence=True)
    with pytest.warns(RuntimeWarning):
        result = NDPOptimizer(cfg).fit(src, tgt, src[:10], gt[:10], torch.zeros(10))
    assert result.diagnostics["fallback"] == "chamfer"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = NDPOptimizer(cfg).fit(src, tgt, src[:10], gt[:10], torch.ones(10))
    assert result.diagnostics["fallback"] is None and result.diagnostics["loss_mode"] == "landmark"


def test_auto_mode_uses_chamfer_without_landmarks_silently():
    src, _, tgt = smooth_pair(80)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = NDPOptimizer(preset("lndp", loss="auto", levels=2, max_iters=3)).fit(src, tgt)
    assert result.diagnostics["loss_mode"] == "chamfer" and result.diagnostics["fallback"] is None


def test_non_finite_loss_stops_the_level_and_keeps_finite_parameters(monkeypatch):
    src, gt, tgt = smooth_pair(80)
    real = ndp_optimizer.landmark_loss
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        loss = real(*args, **kwargs)
        return loss * math.nan if calls["n"] == 4 else loss

    monkeypatch.setattr(ndp_optimizer, "landmark_loss", flaky)
    result = NDPOptimizer(preset("lndp", levels=2, max_iters=10, stop_loss=0.0)).fit(src, tgt, src, gt)
    assert result.stop_reasons[0] == "non_finite" and result.diagnostics["non_finite_levels"] == [0]
    assert result.converged is False
    assert all(torch.isfinite(p).all() for p in result.deformation.parameters())
    with torch.no_grad():
        assert torch.isfinite(result.deformation.warp(src)).all()
    assert len(result.loss_history[1]) > 0  # the next level still ran


def test_mixed_mode_and_float64_and_motions_run():
    src, gt, tgt = smooth_pair(90)
    for cfg in (preset("mixed", levels=2, max_iters=2), preset("reference", levels=2, max_iters=2, motion="sim3"),
                preset("reference", levels=2, max_iters=2, motion="flow")):
        result = NDPOptimizer(cfg).fit(src.double(), tgt.double(), src[:20].double(), gt[:20].double(),
                                       torch.rand(20, dtype=torch.float64))
        assert result.deformation.src_mean.dtype == torch.float64
        assert result.iterations == [2, 2]
        assert all(math.isfinite(v) for h in result.loss_history for v in h)


def test_fit_rejects_bad_inputs():
    opt = NDPOptimizer(NDPConfig(levels=1, max_iters=1))
    good = torch.rand(10, 3)
    with pytest.raises(ValueError, match=r"\(10, 2\)"):
        opt.fit(torch.rand(10, 2), good)
    with pytest.raises(ValueError, match="non-finite"):
        opt.fit(good, torch.full((5, 3), math.nan))
    with pytest.raises(ValueError, match="both"):
        opt.fit(good, good, src_landmarks=good)
    with pytest.raises(ValueError, match="same shape"):
        opt.fit(good, good, good[:3], good[:4])


def test_annealed_robust_scale_follows_its_closed_form():
    """s_0 = max(floor, adaptive x median residual at level 0), then s_i = max(floor, s_0 / 2^i)."""
    src, gt, tgt = smooth_pair()
    idx = torch.arange(0, 300, 2)
    tgt_l = gt[idx] + 0.2  # every landmark 0.35 m off before the fit: a wide start
    cfg = preset("robust", levels=7, max_iters=3, landmark_scale=0.02, landmark_noise_factor=0.0)
    result = NDPOptimizer(cfg).fit(src, tgt, src[idx], tgt_l)
    centred = (src[idx] - src.mean(0)) - (tgt_l - tgt.mean(0))
    s0 = max(0.02, 3.0 * float(centred.norm(dim=1).median()))
    expected = [max(0.02, s0 * 0.5 ** i) for i in range(7)]
    assert result.diagnostics["robust_scale"] == pytest.approx(expected, rel=1e-6)
    assert expected[-1] == 0.02 and expected[0] > 0.5


def test_annealing_rejects_outliers_that_a_fixed_wide_scale_follows():
    src, gt, tgt = smooth_pair()
    gen = torch.Generator().manual_seed(4)
    idx = torch.randperm(300, generator=gen)[:150]
    tgt_l = gt[idx].clone()
    tgt_l[:120] = tgt_l[:120] + 0.4 * torch.nn.functional.normalize(torch.randn(120, 3, generator=gen), dim=1)  # 80 %
    wide = preset("robust", max_iters=100, landmark_scale_decay=1.0, landmark_normalize=False)
    annealed = preset("robust", max_iters=100)
    errors = {name: epe(NDPOptimizer(cfg).fit(src, tgt, src[idx], tgt_l).deformation, src, gt)
              for name, cfg in (("wide", wide), ("annealed", annealed))}
    assert errors["annealed"] < 0.5 * errors["wide"] and errors["annealed"] < 0.01, errors


def test_noise_floor_keeps_the_scale_at_the_residuals_noise_level():
    """With landmark_noise_factor, no level's scale goes below factor x the q-quantile residual at its start."""
    src, gt, tgt = smooth_pair()
    idx = torch.arange(0, 300, 2)
    gen = torch.Generator().manual_seed(5)
    tgt_l = gt[idx] + 0.06 * torch.nn.functional.normalize(torch.randn(len(idx), 3, generator=gen), dim=1)
    cfg = preset("robust", levels=6, max_iters=3, landmark_noise_factor=1.5)  # every match 6 cm off: noise level 6 cm
    scales = NDPOptimizer(cfg).fit(src, tgt, src[idx], tgt_l).diagnostics["robust_scale"]
    assert min(scales) > 1.5 * 0.05, scales  # the 30th-percentile residual stays near 6 cm in 3 steps per level
    exact = NDPOptimizer(cfg).fit(src, tgt, src[idx], gt[idx]).diagnostics["robust_scale"]
    assert exact[-1] < min(scales)
