"""ndp/select.py: the fit signals against slow twins and closed forms, the rule, and the back-end's use of it."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from ndp.backend import NDPBackend
from ndp.select import (agreeing, fit_signals, holdout_is_void, knn_indices, prefer_chamfer, rule_tests, used_landmarks,
                        void_prefers_chamfer)
from nonrigid.types import Correspondences, PointCloudPair


def _cloud(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _rotation(axis, angle: float) -> torch.Tensor:
    axis = torch.tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    k = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_knn_matches_a_slow_twin():
    pts = _cloud(150, 3)
    got = knn_indices(pts, 5, chunk=32)  # several chunks
    for i in range(len(pts)):
        dists = sorted(((float((pts[i] - pts[j]).norm()), j) for j in range(len(pts)) if j != i))
        assert set(got[i].tolist()) == {j for _, j in dists[:5]}
    assert knn_indices(pts[:1], 5).shape == (1, 0)


def test_signals_match_slow_twins():
    src, tgt = _cloud(120, 1), _cloud(90, 2)

    def warp(p):
        return p + 0.1 * torch.sin(3 * p)

    got = fit_signals(src, tgt, warp, samples=1000, k=4)
    w = warp(src)
    one = np.mean([min(float((a - b).norm()) for b in tgt) for a in w])
    two = np.mean([min(float((a - b).norm()) for b in w) for a in tgt])
    assert got["chamfer"] == pytest.approx(0.5 * (one + two), rel=1e-9)
    rel = []
    for i in range(len(src)):
        nearest = sorted(range(len(src)), key=lambda j: float((src[i] - src[j]).norm()) if j != i else math.inf)[:4]
        for j in nearest:
            before = float((src[i] - src[j]).norm())
            rel.append(abs(float((w[i] - w[j]).norm()) - before) / before)
    assert got["distortion"] == pytest.approx(float(np.mean(rel)), rel=1e-9)
    assert got["points"] == 120


def test_closed_forms_rigid_and_scaling():
    src = _cloud(200, 4)
    rot, shift = _rotation([1, 2, 3], 2.0), torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    rigid = fit_signals(src, src @ rot.T + shift, lambda p: p @ rot.T + shift, samples=500)
    assert rigid["chamfer"] < 1e-12 and rigid["distortion"] < 1e-12
    for s in (0.5, 1.3):
        scaled = fit_signals(src, s * src, lambda p, s=s: s * p, samples=500)
        assert scaled["chamfer"] < 1e-12 and scaled["distortion"] == pytest.approx(abs(s - 1), rel=1e-9)


def test_agreement_matches_a_slow_twin():
    src, tgt = _cloud(80, 7), _cloud(70, 8)
    src_l, tgt_l = _cloud(40, 9), _cloud(40, 10)

    def warp(p):
        return p + 0.2 * torch.cos(2 * p)

    for radius in (0.3, 0.6, 1.0):
        got = fit_signals(src, tgt, warp, landmarks=(src_l, tgt_l), radius=radius)
        inside = sum(float((warp(src_l[i:i + 1])[0] - tgt_l[i]).norm()) < radius for i in range(40))
        assert got["agreement"] == pytest.approx(inside / 40, rel=1e-12) and got["landmarks"] == 40
    exact = fit_signals(src, tgt, warp, landmarks=(src_l, warp(src_l)), radius=1e-9)
    assert exact["agreement"] == 1.0
    for landmarks, radius in ((None, 0.5), ((src_l, tgt_l), None), ((src_l[:0], tgt_l[:0]), 0.5)):
        none = fit_signals(src, tgt, warp, landmarks=landmarks, radius=radius)
        assert none["agreement"] is None and none["landmarks"] == 0


def test_signals_use_seeded_subsets():
    src, tgt = _cloud(5000, 5), _cloud(4000, 6)

    def warp(p):
        return p

    a = fit_signals(src, tgt, warp, samples=300, seed=7)
    assert a == fit_signals(src, tgt, warp, samples=300, seed=7)
    assert a["points"] == 300 and a != fit_signals(src, tgt, warp, samples=300, seed=8)


@pytest.mark.parametrize("chamfer, distortion, expected", [
    ((0.5, 1.0), (2.0, 1.0), True),    # much better data, twice the distortion: still chamfer
    ((0.8, 1.0), (1.0, 1.0), False),   # not clearly better data
    ((0.5, 1.0), (2.1, 1.0), False),   # more than twice as distorted
    ((1.0, 1.0), (0.0, 0.0), False),   # equal data: the matches stay
])
def test_rule(chamfer, distortion, expected):
    matched = {"chamfer": chamfer[1], "distortion": distortion[1]}
    other = {"chamfer": chamfer[0], "distortion": distortion[0]}
    assert prefer_chamfer(matched, other, 0.75, 2.0) is expected


@pytest.mark.parametrize("chamfer, distortion, agreement, ratios, expected", [
    (0.4, 3.0, (0.5, 0.6), (0.5, 1.0, 0.8), True),     # more distorted, but keeps 83 % of the matched fit's inliers
    (0.4, 3.0, (0.4, 0.6), (0.5, 1.0, 0.8), False),    # more distorted and carries the matches away
    (0.4, 0.9, (0.0, 0.6), (0.5, 1.0, 0.8), True),     # carries them away but is less distorted (wrong matches)
    (0.6, 0.5, (0.6, 0.6), (0.5, 1.0, 0.8), False),    # the data test is always required
    (0.4, 3.0, (0.6, 0.6), (0.5, 1.0, None), False),   # agreement test off: distortion alone
    (0.4, 3.0, (None, None), (0.5, 1.0, 0.8), False),  # no correspondences measured: distortion alone
    (0.4, 3.0, (0.4, 0.6), (0.5, None, 0.6), True),    # distortion test off: agreement alone
    (0.4, 3.0, (0.4, 0.6), (0.5, None, None), True),   # both off: the data test alone
])
def test_rule_with_agreement(chamfer, distortion, agreement, ratios, expected):
    matched = {"chamfer": 1.0, "distortion": 1.0, "agreement": agreement[1]}
    other = {"chamfer": chamfer, "distortion": distortion, "agreement": agreement[0]}
    assert prefer_chamfer(matched, other, *ratios) is expected


def test_rule_tests_name_the_test_that_passed_and_the_dropped_ones():
    matched = {"chamfer": 1.0, "distortion": 1.0, "agreement": 0.6}
    other = {"chamfer": 0.4, "distortion": 3.0, "agreement": 0.6}
    assert rule_tests(matched, other, 0.5, 1.0, 0.9) == {"chamfer": True, "distortion": False, "agreement": True}
    assert rule_tests(matched, other, 0.5, None, None) == {"chamfer": True, "distortion": None, "agreement": None}
    assert rule_tests(matched, {**other, "agreement": None}, 0.5, 1.0, 0.9)["agreement"] is None


def test_used_landmarks_are_the_positive_weight_ones_when_weighted():
    src_l, tgt_l = _cloud(6, 11), _cloud(6, 12)
    weights = torch.tensor([1.0, 0.0, 0.5, 0.0, 2.0, 0.1], dtype=torch.float64)
    s, t, w = used_landmarks(src_l, tgt_l, weights, use_confidence=True)
    assert torch.equal(s, src_l[[0, 2, 4, 5]]) and torch.equal(t, tgt_l[[0, 2, 4, 5]])
    assert torch.equal(w, weights[[0, 2, 4, 5]])
    s, t, w = used_landmarks(src_l, tgt_l, weights, use_confidence=False)
    assert torch.equal(s, src_l) and torch.equal(t, tgt_l) and torch.equal(w, weights)


def _complete_pair(n: int = 400) -> PointCloudPair:
    gen = torch.Generator().manual_seed(0)
    src = torch.rand(n, 3, generator=gen) * torch.tensor([0.5, 0.3, 0.2])
    tgt = src + torch.tensor([0.02, 0.0, 0.01])
    return PointCloudPair(src=src, tgt=tgt[torch.randperm(n, generator=gen)])


def test_backend_drops_consistently_wrong_matches_on_complete_surfaces():
    """Matches that all fold one half of the source onto the other (smooth and mutually consistent, so the robust
    fit trusts them) against two complete copies of one surface: chamfer-only explains the data better and is
    less distorted, and the back-end returns it, saying why."""
    pair = _complete_pair()
    idx = torch.arange(0, 400, 4)
    src_l = pair.src[idx]
    folded = src_l.clone()
    folded[:, 0] = 0.25 - (folded[:, 0] - 0.25).abs() * 0.2 + 0.02
    corr = Correspondences(idx, idx.clone(), src_l, folded, torch.ones(len(idx)))
    options = {"max_iters": 40, "levels": 5}
    with pytest.warns(RuntimeWarning, match="explains the surfaces better"):
        fitted = NDPBackend({**options, "select_refit": False}, device="cpu", seed=0).fit(pair, corr)
    diag = fitted.diagnostics
    sel = diag["selection"]
    assert sel["chosen"] == "chamfer" and diag["fallback"].startswith("chamfer: the chamfer-only fit")
    assert diag["preset"] == "reference_consecutive" and diag["config"]["loss"] == "chamfer"
    assert sel["signals"]["chamfer"]["chamfer"] <= 0.75 * sel["signals"]["matched"]["chamfer"]
    chamfer_only = NDPBackend({**options, "select_against_chamfer": False}, device="cpu", seed=0).fit(pair, None)
    with torch.no_grad():
        assert torch.equal(fitted.warp(pair.src), chamfer_only.warp(pair.src))
    # the refit on the few folded matches near the fold that chamfer-only carries within the radius loses to it
    with pytest.warns(RuntimeWarning, match="explains the surfaces better"):
        refitted = NDPBackend({**options, "select_refit": True}, device="cpu", seed=0).fit(pair, corr)
    assert refitted.diagnostics["selection"]["chosen"] == "chamfer"
    assert not refitted.diagnostics["selection"]["refit"]["kept"]
    with torch.no_grad():
        assert torch.equal(refitted.warp(pair.src), chamfer_only.warp(pair.src))


def test_backend_keeps_exact_matches_and_can_be_switched_off():
    pair = _complete_pair()
    idx = torch.arange(0, 400, 2)
    corr = Correspondences(idx, idx.clone(), pair.src[idx], pair.src[idx] + torch.tensor([0.02, 0.0, 0.01]),
                           torch.ones(len(idx)))
    fitted = NDPBackend({"max_iters": 40, "levels": 5}, device="cpu", seed=0).fit(pair, corr)
    sel = fitted.diagnostics["selection"]
    assert sel["chosen"] == "matched" and fitted.diagnostics["fallback"] is None
    # agreement: every match measured, within the matched fit's own trust radius, for both fits
    assert sel["agreement_radius"] == sel["matched_fit"]["trust_radius"] and sel["agreement_ratio"] == 0.9
    trusted = sel["matched_fit"]["landmarks_trusted"] / sel["matched_fit"]["landmarks_given"]
    assert sel["signals"]["matched"]["landmarks"] == sel["signals"]["chamfer"]["landmarks"] == len(idx)
    assert sel["signals"]["matched"]["agreement"] == pytest.approx(trusted, abs=1.0 / len(idx))
    off = NDPBackend({"max_iters": 40, "levels": 5, "select_against_chamfer": False}, device="cpu", seed=0)
    assert "selection" not in off.fit(pair, corr).diagnostics


def test_agreeing_matches_a_slow_twin():
    src_l, tgt_l = _cloud(50, 11), _cloud(50, 12)

    def warp(p):
        return 0.5 * p + 0.3

    for radius in (0.2, 0.5):
        got = agreeing(warp, src_l, tgt_l, radius)
        twin = [float((0.5 * src_l[i] + 0.3 - tgt_l[i]).norm()) < radius for i in range(50)]
        assert got.tolist() == twin


def _shifted_region(pair: PointCloudPair, step: int, fraction: float, noise: float = 0.0) -> Correspondences:
    """Matches of every ``step``-th source point (the pair's motion is the shift of _complete_pair), exact up to
    Gaussian ``noise`` (m per axis), the ``fraction`` of them with the smallest x all moved by 0.15 along x:
    consistent with each other, and wrong (the contamination benchmark's structured error)."""
    idx = torch.arange(0, pair.src.shape[0], step)
    src_l = pair.src[idx]
    tgt_l = src_l + torch.tensor([0.02, 0.0, 0.01])
    tgt_l = tgt_l + noise * torch.randn(tgt_l.shape, generator=torch.Generator().manual_seed(3))
    wrong = src_l[:, 0].argsort()[:int(round(fraction * len(idx)))]
    tgt_l[wrong] += torch.tensor([0.15, 0.0, 0.0])
    return Correspondences(idx, idx.clone(), src_l, tgt_l, torch.ones(len(idx)))


def test_refit_on_the_matches_chamfer_only_agrees_with():
    """75 % of the matches consistently wrong on two complete copies of a surface: the rule keeps chamfer-only, and
    with select_refit the back-end refits with every other match of those that fit carries to within the agreement
    radius (here the right ones) and checks the rest; the refit is closer to the true motion than chamfer-only."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.75)
    options = {"max_iters": 40, "levels": 5}
    chamfer_only = NDPBackend({**options, "select_against_chamfer": False}, device="cpu", seed=0).fit(pair, None)
    with pytest.warns(RuntimeWarning, match="explains the surfaces better"):
        plain = NDPBackend({**options, "select_refit": False}, device="cpu", seed=0).fit(pair, corr)
    assert plain.diagnostics["selection"]["chosen"] == "chamfer" and "refit" not in plain.diagnostics["selection"]
    fitted = NDPBackend({**options, "select_refit": True}, device="cpu", seed=0).fit(pair, corr)
    diag = fitted.diagnostics
    sel = diag["selection"]
    refit = sel["refit"]
    assert sel["chosen"] == "refit" and refit["kept"] and diag["fallback"] is None
    assert refit["radius"] == sel["agreement_radius"]
    assert diag["refit"].startswith(f"refit with 25 of the {refit['agreeing']} of {len(corr)} correspondences")
    with torch.no_grad():
        inside = (chamfer_only.warp(corr.src_points) - corr.tgt_points).norm(dim=1) < refit["radius"]
        held_out = torch.nonzero(inside).flatten()[1::2]
        twin = float((fitted.warp(corr.src_points[held_out]) - corr.tgt_points[held_out]).norm(dim=1).median())
    assert refit["agreeing"] == int(inside.sum()) == 50
    assert refit["fitted"] == diag["landmarks_given"] == 25 and refit["held_out"] == 25
    assert refit["held_out_median"]["refit"] == pytest.approx(twin, rel=1e-5)
    assert refit["held_out_ratio"] <= refit["required_ratio"] == 0.5
    assert diag["config"]["loss"] == "mixed" and diag["preset"] == "robust"
    truth = pair.src + torch.tensor([0.02, 0.0, 0.01])
    with torch.no_grad():
        epe = {name: float((f.warp(pair.src) - truth).norm(dim=1).mean()) for name, f in
               (("refit", fitted), ("chamfer", chamfer_only))}
    assert epe["refit"] < 0.5 * epe["chamfer"]


def test_refit_needs_enough_agreeing_matches():
    """With fewer than min_trusted_landmarks matches agreeing with the kept chamfer-only fit there is nothing to
    refit with: chamfer-only stays, and the selection says why."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.98)  # 4 right matches of 200
    with pytest.warns(RuntimeWarning, match="explains the surfaces better"):
        fitted = NDPBackend({"max_iters": 40, "levels": 5, "select_refit": True}, device="cpu", seed=0).fit(pair, corr)
    sel = fitted.diagnostics["selection"]
    assert sel["chosen"] == "chamfer" and not sel["refit"]["kept"]
    assert sel["refit"]["agreeing"] == 4 and "agree with the chamfer-only fit" in sel["refit"]["reason"]


def test_refit_with_matches_only_as_precise_as_chamfer_only_is_dropped():
    """Right matches with 2 cm of noise (learned node matches are centimetres off): chamfer-only carries them to
    within the radius, but a refit to half of them does not carry the other half closer than chamfer-only does, so
    the back-end keeps chamfer-only and says why."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.75, noise=0.02)
    with pytest.warns(RuntimeWarning, match="explains the surfaces better"):
        fitted = NDPBackend({"max_iters": 40, "levels": 5, "select_refit": True}, device="cpu", seed=0).fit(pair, corr)
    refit = fitted.diagnostics["selection"]["refit"]
    assert fitted.diagnostics["selection"]["chosen"] == "chamfer" and not refit["kept"]
    assert refit["agreeing"] >= 8 and refit["held_out_ratio"] > 0.5 and "no closer" in refit["reason"]


def _fixed_warp(shift):
    """A stand-in optimiser result whose deformation moves every point by ``shift`` (the chamfer-only fit)."""
    from types import SimpleNamespace

    return SimpleNamespace(deformation=SimpleNamespace(warp=lambda p: p + shift.to(p.dtype)))


def test_holdout_agreement_of_exact_matches_against_slow_twins():
    """Exact matches of the pair's motion: a fit to every other one carries the held-out ones to their targets, a
    chamfer-only fit that does not move carries none of them; both fractions against slow twins."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 4, 0.0)
    backend = NDPBackend({"max_iters": 40, "levels": 5, "select_holdout": True}, device="cpu", seed=0)
    cfg = backend._config(has_correspondences=True)
    still = _fixed_warp(torch.zeros(3))
    radius = 0.01
    info = backend._holdout_agreement(pair.src, pair.tgt, (corr.src_points, corr.tgt_points), corr.confidence, still,
                                      cfg, radius)
    assert info["used"] == 100 and info["fitted"] == 50 and info["held_out"] == 50
    # the chamfer-only stand-in leaves every held-out source point 0.0224 m from its target
    held = range(1, 100, 2)
    twin = sum(float((corr.src_points[i] - corr.tgt_points[i]).norm()) < radius for i in held) / 50
    assert info["agreement"]["chamfer"] == twin == 0.0
    assert info["agreement"]["half"] >= 0.9 and not info["prefers_chamfer"]
    assert info["half_fit"]["landmarks_given"] == 50
    # the true motion as the chamfer-only fit: it carries every held-out match, so it is preferred
    truth = _fixed_warp(torch.tensor([0.02, 0.0, 0.01]))
    info = backend._holdout_agreement(pair.src, pair.tgt, (corr.src_points, corr.tgt_points), corr.confidence, truth,
                                      cfg, radius)
    assert info["agreement"]["chamfer"] == 1.0 and info["prefers_chamfer"]


@pytest.mark.parametrize("num_wrong", [140, 194])
def test_holdout_agreement_prefers_chamfer_when_the_matches_add_nothing(num_wrong):
    """70 % of the targets random: the right 30 % are all a fit to half the matches can carry, and a chamfer-only
    fit on the true motion carries as many of the held-out ones, so it is preferred. 97 % random: it still carries
    as many, but fewer than min_trusted_landmarks, which is no evidence either way: not preferred."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.0)
    gen = torch.Generator().manual_seed(5)
    wrong = torch.randperm(len(corr), generator=gen)[:num_wrong]
    tgt_l = corr.tgt_points.clone()
    tgt_l[wrong] = pair.tgt[torch.randint(0, pair.tgt.shape[0], (num_wrong,), generator=gen)]
    backend = NDPBackend({"max_iters": 40, "levels": 5, "select_holdout": True}, device="cpu", seed=0)
    cfg = backend._config(has_correspondences=True)
    truth = _fixed_warp(torch.tensor([0.02, 0.0, 0.01]))
    info = backend._holdout_agreement(pair.src, pair.tgt, (corr.src_points, tgt_l), corr.confidence, truth, cfg,
                                      0.04)
    right = torch.ones(len(corr), dtype=torch.bool)
    right[wrong] = False
    assert info["agreement"]["chamfer"] >= float(right[1::2].double().mean()) - 1e-6
    assert info["agreement"]["half"] <= info["agreement"]["chamfer"] / cfg.select_agreement_ratio
    held = torch.arange(1, len(corr), 2)
    twin = sum(float((corr.src_points[i] + torch.tensor([0.02, 0.0, 0.01]) - tgt_l[i]).norm()) < 0.04 for i in held)
    assert info["chamfer_carries"] == twin
    assert info["prefers_chamfer"] == (twin >= cfg.min_trusted_landmarks) == (num_wrong == 140)


def test_holdout_agreement_needs_enough_matches():
    pair = _complete_pair()
    corr = _shifted_region(pair, 40, 0.0)  # 10 matches < 2 x min_trusted_landmarks
    backend = NDPBackend({"max_iters": 40, "levels": 5, "select_holdout": True}, device="cpu", seed=0)
    cfg = backend._config(has_correspondences=True)
    info = backend._holdout_agreement(pair.src, pair.tgt, (corr.src_points, corr.tgt_points), corr.confidence,
                                      _fixed_warp(torch.zeros(3)), cfg, 0.04)
    assert info["required"] == 16 and info["used"] == 10 and not info["prefers_chamfer"]
    assert "agreement" not in info and "decides" in info["reason"]


@pytest.mark.parametrize("prefers", [True, False])
def test_backend_asks_the_holdout_test_only_where_agreement_decides(monkeypatch, prefers):
    """Ratios that make the chamfer test pass and both other tests fail: the rule alone keeps the matched fit; with
    select_holdout the held-out test decides (here a stand-in), and the back-end records it."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.0)
    calls = []

    def stand_in(self, src, tgt, landmarks, weights, chamfer, cfg, radius):
        calls.append(int(landmarks[0].shape[0]))
        return {"prefers_chamfer": prefers, "held_out": 100, "agreement": {"half": 0.5, "chamfer": 0.6},
                "reason": "stand-in"}

    monkeypatch.setattr(NDPBackend, "_holdout_agreement", stand_in)
    options = {"max_iters": 40, "levels": 5, "select_chamfer_ratio": 100.0, "select_distortion_ratio": 0.0,
               "select_agreement_ratio": 100.0}
    plain = NDPBackend({**options, "select_holdout": False}, device="cpu", seed=0).fit(pair, corr)
    assert plain.diagnostics["selection"]["chosen"] == "matched" and plain.diagnostics["selection"]["holdout"] is None
    assert not calls
    if prefers:
        with pytest.warns(RuntimeWarning, match="did not see"):
            fitted = NDPBackend({**options, "select_holdout": True}, device="cpu", seed=0).fit(pair, corr)
    else:
        fitted = NDPBackend({**options, "select_holdout": True}, device="cpu", seed=0).fit(pair, corr)
    sel = fitted.diagnostics["selection"]
    assert calls == [len(corr)] and sel["holdout"]["reason"] == "stand-in"
    assert sel["chosen"] == ("chamfer" if prefers else "matched")
    if prefers:
        assert "did not see" in fitted.diagnostics["fallback"] and "60% of 100, against 50%" in sel["reason"]
        assert fitted.diagnostics["config"]["loss"] == "chamfer"
    # the chamfer test failing (ratio 0): the held-out test is not asked
    calls.clear()
    NDPBackend({**options, "select_chamfer_ratio": 0.0, "select_holdout": True}, device="cpu", seed=0).fit(pair, corr)
    assert not calls


@pytest.mark.parametrize("half, ratio, chosen", [(0, 100.0, "chamfer"), (0, None, "matched"), (0, 0.0, "matched"),
                                                 (8, 100.0, "matched")])
def test_void_holdout_lets_the_distortion_decide(monkeypatch, half, ratio, chosen):
    """The held-out test ran and neither the half fit nor chamfer-only carries min_trusted_landmarks (8) of the held-out
    matches: with select_void_distortion_ratio set, chamfer-only is kept when it is at most that times as distorted
    (100: always here; 0: never, its distortion is positive); off (None), or with the half fit carrying 8, the matched
    fit stays as before."""
    pair = _complete_pair()
    corr = _shifted_region(pair, 2, 0.0)

    def stand_in(self, src, tgt, landmarks, weights, chamfer, cfg, radius):
        return {"prefers_chamfer": False, "held_out": 10, "half_carries": half, "chamfer_carries": 1,
                "agreement": {"half": half / 10, "chamfer": 0.1}, "reason": "stand-in"}

    monkeypatch.setattr(NDPBackend, "_holdout_agreement", stand_in)
    options = {"max_iters": 40, "levels": 5, "select_chamfer_ratio": 100.0, "select_distortion_ratio": 0.0,
               "select_agreement_ratio": 100.0, "select_holdout": True, "select_void_distortion_ratio": ratio}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitted = NDPBackend(options, device="cpu", seed=0).fit(pair, corr)
    sel = fitted.diagnostics["selection"]
    assert sel["chosen"] == chosen
    assert bool(sel["holdout"].get("void")) == (chosen == "chamfer")
    if chosen == "chamfer":
        assert "no evidence either way" in fitted.diagnostics["fallback"] and "carries 0, chamfer-only 1" in sel["reason"]


@pytest.mark.parametrize("holdout, void", [
    (None, False),  # the held-out test was not asked
    ({"held_out": 0, "half_carries": 0, "chamfer_carries": 0}, False),  # asked, but nothing could be held out
    ({"held_out": 20, "half_carries": 7, "chamfer_carries": 7}, True),  # both below 8
    ({"held_out": 20, "half_carries": 8, "chamfer_carries": 0}, False),  # the half fit is evidence
    ({"held_out": 20, "half_carries": 0, "chamfer_carries": 8}, False),  # chamfer-only is evidence
])
def test_holdout_is_void_by_its_definition(holdout, void):
    assert holdout_is_void(holdout, 8) is void


@pytest.mark.parametrize("ratio, c_distortion, expected", [(1.25, 0.125, True), (1.25, 0.1251, False),
                                                          (None, 0.01, False), (0.0, 0.0, True)])
def test_void_prefers_chamfer_compares_the_distortions(ratio, c_distortion, expected):
    """Closed-form cases of distortion_c ≤ ratio · distortion_m on a void held-out test (1.25 · 0.1 = 0.125 is
    kept: the comparison is inclusive); a test that was evidence never lets the rule decide."""
    void = {"held_out": 20, "half_carries": 1, "chamfer_carries": 2}
    matched, chamfer = {"distortion": 0.1}, {"distortion": c_distortion}
    assert void_prefers_chamfer(void, matched, chamfer, 8, ratio) is expected
    evidence = {**void, "half_carries": 9}
    assert void_prefers_chamfer(evidence, matched, chamfer, 8, ratio) is False
