"""The ``ndp`` back-end plugin, the presets and their YAML mirrors, and the cactus end-to-end checks."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from ndp.backend import NDPBackend
from ndp.config import PRESETS, NDPConfig, preset
from ndp.optimizer import NDPOptimizer
from ndp.pyramid import NeuralDeformationPyramid
from nonrigid.errors import InputError
from nonrigid.registry import BACKEND_GROUP, build_backend, load_plugin
from nonrigid.types import Correspondences, PointCloudPair, load_deformation

REPO = Path(__file__).resolve().parents[2]
TESTDATA = REPO / ".." / "shared" / "testdata"


def small_pair(n: int = 200, seed: int = 0) -> tuple[PointCloudPair, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    src = torch.rand(n, 3, generator=gen) * torch.tensor([0.5, 0.3, 0.2])
    gt = src + torch.stack([0.05 * torch.sin(3 * src[:, 1]), 0.02 + 0 * src[:, 0], 0.03 * src[:, 0]], 1)
    return PointCloudPair(src=src, tgt=gt[torch.randperm(n, generator=gen)]), gt


def oracle_correspondences(src: torch.Tensor, gt: torch.Tensor, idx: torch.Tensor) -> Correspondences:
    return Correspondences(idx, idx.clone(), src[idx], gt[idx], torch.ones(len(idx)))


def test_entry_point_builds_the_backend():
    assert load_plugin(BACKEND_GROUP, "ndp") is NDPBackend
    backend = build_backend("ndp", {"max_iters": 2}, device="cpu", seed=3)
    assert isinstance(backend, NDPBackend) and backend.seed == 3


@pytest.mark.parametrize("options", [{"nope": 1}, {"preset": "unknown"}, {"levels": "nine"},
                                     {"loss": "l1"}, {"levels": 0}, {"landmark_loss": "huber"}])
def test_bad_options_fail_at_construction(options):
    with pytest.raises(InputError):
        NDPBackend(options, device="cpu", seed=0)


def test_presets_and_yaml_mirrors():
    ref, lndp, mixed = preset("reference"), preset("lndp"), preset("mixed")
    assert (ref.levels, ref.loss, ref.trunc_cd, ref.samples, ref.patience) == (9, "chamfer", None, 2000, 15)
    assert (lndp.levels, lndp.loss, lndp.w_cd, lndp.trunc_cd, lndp.landmark_loss) == (10, "landmark", 0.0, 0.25, "l2")
    assert (ref.stop_loss, lndp.stop_loss, ref.patience_reset) == (1e-4, 1e-6, False)
    assert mixed.loss == "mixed" and mixed.w_cd > 0 and mixed.trunc_cd == 0.25
    assert preset("reference_consecutive") == ref.replace(patience_reset=True)
    # configs/ndp/*.yaml (pipeline configs generated from PRESETS): tests/nonrigid/test_presets.py
    assert NDPConfig.from_options(preset("lndp").to_dict()) == preset("lndp")  # every field spelled out
    assert NDPConfig.from_options({"preset": "lndp", "levels": 4}).levels == 4
    with pytest.raises(InputError, match="unknown"):
        NDPConfig.from_options({"preset": "lndp", "level": 4})
    assert yaml.safe_load(yaml.safe_dump(mixed.to_dict())) == mixed.to_dict()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_two_iteration_smoke_for_every_preset(name):
    pair, gt = small_pair()
    corr = oracle_correspondences(pair.src, gt, torch.arange(0, 200, 4))
    backend = NDPBackend({"preset": name, "max_iters": 2, "stop_loss": 0.0}, device="cpu", seed=0)
    deformation = backend.fit(pair, corr)
    assert isinstance(deformation, NeuralDeformationPyramid)
    diag = deformation.diagnostics
    assert diag["iterations"] == [2] * PRESETS[name].get("levels", 9)
    assert diag["levels"] == len(diag["iterations"]) == len(diag["final_loss"])
    assert diag["preset"] == name and diag["seconds"] > 0
    with torch.no_grad():
        assert torch.isfinite(deformation.warp(pair.src)).all()


def test_default_preset_depends_on_correspondences():
    pair, gt = small_pair()
    backend = NDPBackend({"max_iters": 2}, device="cpu", seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        no_corr = backend.fit(pair, None)
    assert no_corr.diagnostics["preset"] == "reference_consecutive" and no_corr.num_levels == 9
    assert no_corr.diagnostics["loss_mode"] == "chamfer" and no_corr.diagnostics["fallback"] is None
    with_corr = backend.fit(pair, oracle_correspondences(pair.src, gt, torch.arange(50)))
    assert with_corr.diagnostics["preset"] == "robust" and with_corr.num_levels == 10
    assert with_corr.diagnostics["loss_mode"] == "mixed" and with_corr.diagnostics["num_landmarks"] == 50


def test_empty_correspondences_fall_back_to_chamfer_and_record_it():
    pair, _ = small_pair()
    backend = NDPBackend({"max_iters": 3}, device="cpu", seed=0)
    with pytest.warns(RuntimeWarning, match="usable correspondence"):
        deformation = backend.fit(pair, Correspondences.empty(pair.src))
    diag = deformation.diagnostics
    assert diag["fallback"].startswith("chamfer") and diag["loss_mode"] == "chamfer" and diag["num_landmarks"] == 0
    assert diag["preset"] == "reference_consecutive" and deformation.num_levels == 9
    assert all(np.isfinite(v) for v in diag["final_loss"])
    with torch.no_grad():
        assert torch.isfinite(deformation.warp(pair.src)).all()


def test_auto_loss_with_mixed_preset_and_confidence():
    pair, gt = small_pair()
    corr = oracle_correspondences(pair.src, gt, torch.arange(30))
    backend = NDPBackend({"preset": "mixed", "loss": "auto", "max_iters": 2}, device="cpu", seed=0)
    assert backend.fit(pair, corr).diagnostics["loss_mode"] == "mixed"
    assert backend.fit(pair, None).diagnostics["loss_mode"] == "chamfer"


def test_seed_option_wins_over_pipeline_seed_and_results_are_reproducible():
    pair, _ = small_pair(100)
    a = NDPBackend({"levels": 2, "max_iters": 5}, device="cpu", seed=1).fit(pair)
    b = NDPBackend({"levels": 2, "max_iters": 5}, device="cpu", seed=1).fit(pair)
    c = NDPBackend({"levels": 2, "max_iters": 5, "seed": 1}, device="cpu", seed=7).fit(pair)
    assert a.diagnostics["config"]["seed"] == 1 and c.diagnostics["config"]["seed"] == 1
    with torch.no_grad():
        assert torch.equal(a.warp(pair.src), b.warp(pair.src))
        assert torch.equal(a.warp(pair.src), c.warp(pair.src))


def test_fitted_deformation_saves_and_loads_with_diagnostics(tmp_path):
    pair, _ = small_pair(100)
    deformation = NDPBackend({"levels": 3, "max_iters": 4}, device="cpu", seed=0).fit(pair)
    deformation.save(tmp_path / "deformation.pt")
    loaded = load_deformation(tmp_path / "deformation.pt")
    with torch.no_grad():
        assert torch.equal(loaded.warp(pair.src), deformation.warp(pair.src))
    assert loaded.diagnostics["iterations"] == deformation.diagnostics["iterations"]
    assert loaded.diagnostics["config"]["levels"] == 3


# --- the cactus pair: real meshes with exact per-vertex ground truth -------------------------------

def load_cactus():
    trimesh = pytest.importorskip("trimesh")
    folder = TESTDATA / "cactus"
    if not (folder / "cactus5.ply").is_file() or not (folder / "cactus13.ply").is_file():
        pytest.skip(f"test data not found under {folder}")
    src = torch.tensor(trimesh.load(folder / "cactus5.ply", process=False).vertices, dtype=torch.float32)
    tgt = torch.tensor(trimesh.load(folder / "cactus13.ply", process=False).vertices, dtype=torch.float32)
    assert src.shape == tgt.shape == (5261, 3)
    return src, tgt


@pytest.mark.slow
def test_cactus_chamfer_ndp():
    src, tgt = load_cactus()
    t0 = time.perf_counter()
    result = NDPOptimizer(preset("reference", seed=0)).fit(src, tgt)
    with torch.no_grad():
        warped = result.deformation.warp(src)
    before = float((src - tgt).norm(dim=1).mean())
    after = float((warped - tgt).norm(dim=1).mean())
    print(f"cactus chamfer NDP: EPE {1000 * before:.1f} -> {1000 * after:.1f} mm, "
          f"{time.perf_counter() - t0:.1f} s, iterations {result.iterations}")
    assert after < 0.025, after
    assert after < before / 4, (before, after)


@pytest.mark.slow
def test_cactus_oracle_landmark_ndp():
    src, tgt = load_cactus()
    idx = torch.randperm(src.shape[0], generator=torch.Generator().manual_seed(0))[:500]
    result = NDPOptimizer(preset("lndp", seed=0)).fit(src, tgt, src[idx], tgt[idx])
    with torch.no_grad():
        after = float((result.deformation.warp(src) - tgt).norm(dim=1).mean())
    print(f"cactus oracle-landmark NDP: EPE {1000 * after:.2f} mm, iterations {result.iterations}")
    assert result.diagnostics["loss_mode"] == "landmark"
    assert after < 0.005, after


def test_robust_fit_with_untrustworthy_matches_is_the_chamfer_only_fit():
    """Every match wrong: the robust fit trusts too few of them and the result is exactly chamfer-only NDP."""
    pair, gt = small_pair(300)
    gen = torch.Generator().manual_seed(1)
    idx = torch.arange(0, 300, 3)
    wrong = Correspondences(idx, idx.clone(), pair.src[idx], torch.rand(len(idx), 3, generator=gen) * 2 - 1,
                            torch.ones(len(idx)))
    options = {"max_iters": 20}
    with pytest.warns(RuntimeWarning, match="agree with the robust fit"):
        fitted = NDPBackend(options, device="cpu", seed=0).fit(pair, wrong)
    chamfer = NDPBackend(options, device="cpu", seed=0).fit(pair, None)
    diag = fitted.diagnostics
    assert diag["fallback"].startswith("chamfer: only") and diag["loss_mode"] == "chamfer"
    assert diag["rejected_fit"]["landmarks_trusted"] < preset("robust").min_trusted_landmarks
    with torch.no_grad():
        assert torch.equal(fitted.warp(pair.src), chamfer.warp(pair.src))


def test_robust_fit_with_clean_matches_keeps_them():
    pair, gt = small_pair(300)
    corr = oracle_correspondences(pair.src, gt, torch.arange(0, 300, 2))
    fitted = NDPBackend({"max_iters": 60}, device="cpu", seed=0).fit(pair, corr)
    diag = fitted.diagnostics
    assert diag["fallback"] is None and diag["landmarks_trusted"] == 150
    scales = diag["robust_scale"]
    assert all(b <= a for a, b in zip(scales, scales[1:])) and scales[-1] == preset("robust").landmark_scale
    with torch.no_grad():
        assert float((fitted.warp(pair.src) - gt).norm(dim=1).mean()) < 0.005


def far_moved_pair(wrong: float = 0.5, angle_deg: float = 179.0, shift: float = 10.0):
    """small_pair's target turned by ``angle_deg`` about z and shifted ``shift`` x (1, -0.5, 0.3) m, with 150
    oracle matches of which a fraction ``wrong`` point at random target points: (pair, ground-truth positions,
    correspondences)."""
    import math

    pair, gt = small_pair(300)
    a = math.radians(angle_deg)
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    trans = torch.tensor([1.0, -0.5, 0.3]) * shift
    tgt, gt = pair.tgt @ rot.T + trans, gt @ rot.T + trans
    corr = oracle_correspondences(pair.src, gt, torch.arange(0, 300, 2))
    gen = torch.Generator().manual_seed(3)
    bad = torch.rand(len(corr), generator=gen) < wrong
    tgt_l = corr.tgt_points.clone()
    tgt_l[bad] = tgt[torch.randint(0, 300, (int(bad.sum()),), generator=gen)]
    corr = Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points, tgt_l, corr.confidence)
    return PointCloudPair(src=pair.src, tgt=tgt), gt, corr


def test_rigid_rescue_recovers_a_large_motion_the_robust_fit_falls_back_on(tmp_path):
    """A half-turn and an 11.6 m shift with half of the matches wrong: the annealed fit from the identity trusts too
    few matches (chamfer-only, 0.3 m off); from the matches' RANSAC motion the same back-end lands within 2 mm, and
    the composed deformation (the fit, then the motion) saves, loads and warps like the one fitted."""
    from nonrigid.normalize import FramedDeformation

    pair, gt, corr = far_moved_pair()
    options = {"max_iters": 60}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = NDPBackend({**options, "rigid_rescue": False}, device="cpu", seed=0).fit(pair, corr)
        rescued = NDPBackend(options, device="cpu", seed=0).fit(pair, corr)  # the robust preset: rescue on
    with torch.no_grad():
        epe = {name: float((d.warp(pair.src) - gt).norm(dim=1).mean()) for name, d in
               (("plain", plain), ("rescued", rescued))}
    assert plain.diagnostics["fallback"].startswith("chamfer: only") and epe["plain"] > 0.1, epe
    info = rescued.diagnostics["rigid_rescue"]
    assert info["motion"] and info["inliers"] >= info["required"] == 75 and info["used"] == 150
    assert abs(info["angle_deg"] - 179.0) < 5.0 and not info["against_identity"]["prefers_identity"]
    assert isinstance(rescued, FramedDeformation) and epe["rescued"] < 0.002, epe
    rescued.save(tmp_path / "deformation.pt")
    loaded = load_deformation(tmp_path / "deformation.pt")
    with torch.no_grad():
        assert torch.equal(loaded.warp(pair.src), rescued.warp(pair.src))
    assert loaded.diagnostics["rigid_rescue"]["inliers"] == info["inliers"]


def test_rigid_rescue_needs_most_matches_to_share_one_motion():
    """70 % wrong matches: no rigid motion holds half of them, so the fallback stays the exact chamfer-only fit."""
    pair, _, corr = far_moved_pair(wrong=0.7, angle_deg=170.0, shift=3.0)
    options = {"max_iters": 20}
    with pytest.warns(RuntimeWarning, match="fitted without correspondences"):
        fitted = NDPBackend(options, device="cpu", seed=0).fit(pair, corr)
    chamfer = NDPBackend(options, device="cpu", seed=0).fit(pair, None)
    info = fitted.diagnostics["rigid_rescue"]
    assert not info["motion"] and info["inliers"] < info["required"] and "agree with one rigid motion" in info["reason"]
    with torch.no_grad():
        assert torch.equal(fitted.warp(pair.src), chamfer.warp(pair.src))


def test_rigid_rescue_guard_prefers_chamfer_from_the_identity_over_a_wrong_motion():
    """The guard against a wrong shared motion: the true deformation followed by a 90 degree turn about the
    source's centre loses to chamfer-only from the identity on a pair that needs no turn; the true one does not."""
    import math

    from nonrigid.deformations import IDWDeformation
    from nonrigid.normalize import FramedDeformation

    pair, gt = small_pair(300)
    idx = torch.arange(0, 300, 2)
    backend = NDPBackend({"max_iters": 60}, device="cpu", seed=0)
    cfg = backend._config(has_correspondences=True)
    true = IDWDeformation.from_anchors(pair.src, gt - pair.src, k=1, radius=None)  # the source onto its truth
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    verdicts = {}
    for name, rot in (("right", torch.eye(3)), ("wrong", turn)):
        rescued = FramedDeformation(true, 1.0, rot, pair.src.mean(0) - pair.src.mean(0) @ rot.T)
        _, info = backend._against_identity(pair.src, pair.tgt, pair.src[idx], gt[idx], torch.ones(len(idx)),
                                            rescued, cfg)
        verdicts[name] = info["prefers_identity"]
        assert set(info["signals"]) == {"rescued", "identity"}
    assert verdicts == {"right": False, "wrong": True}, verdicts
    assert math.isclose(cfg.rigid_rescue_thresh, 0.1)


def test_rigid_rescue_trust_fraction_tries_the_motion_where_few_of_many_matches_are_trusted():
    """With the fallback's count set low (2), the half-turn fit from the identity trusts 3 of 150 matches, enough to
    keep it (0.3 m off); ``rigid_rescue_trust_fraction`` 0.2 tries the matches' motion there too, and keeps it since
    its refit trusts far more matches: within 2 mm. At 0 the result is the fit from the identity, bit for bit."""
    from nonrigid.normalize import FramedDeformation

    pair, gt, corr = far_moved_pair()
    options = {"max_iters": 60, "min_trusted_landmarks": 2}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = NDPBackend({**options, "rigid_rescue_trust_fraction": 0.0}, device="cpu", seed=0).fit(pair, corr)
        plain = NDPBackend({**options, "rigid_rescue": False}, device="cpu", seed=0).fit(pair, corr)
        on = NDPBackend(options, device="cpu", seed=0).fit(pair, corr)  # the robust preset's default: 0.2
    with torch.no_grad():
        epe = {name: float((d.warp(pair.src) - gt).norm(dim=1).mean()) for name, d in
               (("off", off), ("on", on))}
        assert torch.equal(off.warp(pair.src), plain.warp(pair.src))
    assert "rigid_rescue" not in off.diagnostics and 2 <= off.diagnostics["landmarks_trusted"] < 30
    assert epe["off"] > 0.1 and epe["on"] < 0.002, epe
    info = on.diagnostics["rigid_rescue"]
    assert isinstance(on, FramedDeformation) and info["kept"] and "trusted" in info["trigger"]
    assert info["landmarks_trusted"] > info["rejected_fit"]["landmarks_trusted"]


def test_rigid_rescue_trust_fraction_keeps_the_fit_when_no_motion_is_shared():
    """70 % wrong matches and the trigger on: no motion holds half of them, so the fit from the identity is kept
    exactly as without the trigger, and the report says why."""
    pair, _, corr = far_moved_pair(wrong=0.7, angle_deg=170.0, shift=3.0)
    options = {"max_iters": 20, "min_trusted_landmarks": 1, "select_against_chamfer": False}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = NDPBackend({**options, "rigid_rescue": False}, device="cpu", seed=0).fit(pair, corr)
        on = NDPBackend({**options, "rigid_rescue_trust_fraction": 1.0}, device="cpu", seed=0).fit(pair, corr)
    info = on.diagnostics["rigid_rescue"]
    assert not info["kept"] and "identity is kept" in info["reason"]
    with torch.no_grad():
        assert torch.equal(on.warp(pair.src), off.warp(pair.src))
