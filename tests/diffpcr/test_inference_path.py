"""One inference path of a pair (``diffpcr.model.sample_and_extract``) for the matcher plugins, the results page,
the figures and the ablation.

``old_path`` is a frozen copy of the two-step code those callers used before (``encode_pair``, then
``DiffPCR.sample`` with a fresh device generator, then ``extract_correspondences``): every caller must still give
bit-identical correspondences (``torch.equal`` on indices, points and confidences).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from diffpcr.model import (PairMatch, encode_pair, extract_correspondences, inference, load_model, match_pair,
                           sample_and_extract)
from nonrigid.io import load_4dmatch_npz, pair_seed
from tests.helpers import tiny_config, tiny_model

REPO = Path(__file__).resolve().parents[2]
WEIGHTS = REPO / "diffpcr" / "weights" / "diffpcr_small.pt"
CAP = 1500  # points per cloud: a few superpoints, about a second per call


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return load_model(WEIGHTS)


@pytest.fixture(scope="module")
def pair():
    return load_4dmatch_npz(REPO / "nonrigid" / "data" / "demo_pair.npz", max_points=3000, seed=0,
                            name="demo/demo_pair.npz")


def old_path(model, pair, *, steps, init=None, eta=None, seed, max_points=CAP, trajectory=False, coarse=None,
             threshold=None):
    """The code of match_pair / the results page / the figures before sample_and_extract (a frozen copy):
    (final correspondences, per-step correspondences or None)."""
    cc = model.cfg.correspondence
    threshold = cc.threshold if threshold is None else threshold
    if coarse is None:
        coarse, _ = encode_pair(model, pair, max_points, seed)
    gen = torch.Generator(device=model.device).manual_seed(int(seed))
    with inference(model):
        lepard = model.lepard(coarse).matrix if trajectory else None
        result = model.sample(coarse, steps=steps, eta=eta, init=init, generator=gen, return_trajectory=trajectory)
    n, m = int(coarse.src_mask[0].sum()), int(coarse.tgt_mask[0].sum())

    def extract(matrix):
        return extract_correspondences(matrix[0, :n, :m], coarse.src_points[0, :n], coarse.tgt_points[0, :m],
                                       pair.src, pair.tgt, threshold, cc.mutual)

    per_step = None
    if trajectory:
        per_step = [extract(lepard)] + ([extract(e) for e in result.trajectory] if steps else [])
    return extract(result.matrix), per_step


def assert_same(a, b) -> None:
    for name in ("src_idx", "tgt_idx", "src_points", "tgt_points", "confidence"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and torch.equal(x, y), name


@pytest.mark.parametrize("steps, init, eta", [(0, None, None), (2, "gaussian", None), (2, "backbone", None),
                                              (2, "gaussian", 1.0)])
def test_sample_and_extract_is_the_old_path_bit_for_bit(model, pair, steps, init, eta):
    seed = pair_seed(pair.name, 3)
    match = sample_and_extract(model, pair, steps=steps, init=init, eta=eta, seed=seed, max_points=CAP)
    old, _ = old_path(model, pair, steps=steps, init=init, eta=eta, seed=seed)
    assert isinstance(match, PairMatch) and match.steps == steps and len(old) > 0
    assert_same(match.correspondences, old)
    assert_same(match_pair(model, pair, steps=steps, init=init, eta=eta, seed=seed, max_points=CAP), old)
    assert match.matrix.shape == (int(match.coarse.src_mask[0].sum()), int(match.coarse.tgt_mask[0].sum()))
    assert match.encode_s > 0 and match.sample_s > 0 and match.trajectory is None
    # the results page: encode once, sample each setting from the encoded pair
    again = sample_and_extract(model, pair, steps=steps, init=init, eta=eta, seed=seed, coarse=match.coarse)
    assert again.encode_s == 0.0 and again.coarse is match.coarse
    assert_same(again.correspondences, old)


@pytest.mark.parametrize("init", ["gaussian", "backbone"])
def test_trajectory_gives_every_steps_matches_as_the_figures_did(model, pair, init):
    seed = 4
    match = sample_and_extract(model, pair, steps=3, init=init, seed=seed, max_points=CAP, trajectory=True)
    _, old = old_path(model, pair, steps=3, init=init, seed=seed, trajectory=True)
    assert len(match.trajectory) == len(old) == 4
    for k in range(4):
        assert_same(match.correspondences_at(k), old[k])
        assert match.correspondences_at(k).meta["trajectory_step"] == k
    assert torch.equal(match.trajectory[-1], match.matrix)  # the last Ê_0 is the output (not compat_official)
    assert_same(match.correspondences_at(0), sample_and_extract(model, pair, steps=0, seed=seed,
                                                                max_points=CAP).correspondences)
    lepard_only = sample_and_extract(model, pair, steps=0, seed=seed, max_points=CAP, trajectory=True)
    assert len(lepard_only.trajectory) == 1
    assert_same(lepard_only.correspondences_at(0), old[0])
    with pytest.raises(ValueError, match="step must lie in"):
        match.correspondences_at(4)
    with pytest.raises(ValueError, match="trajectory=True"):
        sample_and_extract(model, pair, steps=0, seed=seed, max_points=CAP).correspondences_at(0)


def test_matcher_plugins_take_the_one_path(model, pair):
    from diffpcr.matcher import DiffPCRMatcher, OneShotMatcher

    for cls, options, steps in ((DiffPCRMatcher, {"steps": 2, "init": "backbone"}, 2), (OneShotMatcher, {}, 0)):
        # one grid: the old path matched the pair alone (the shifted copies are checked in test_matcher.py)
        matcher = cls({"weights": str(WEIGHTS), "max_points": CAP, "grid_offsets": 1, **options}, device="cpu",
                      seed=1)
        old, _ = old_path(matcher.model, pair, steps=steps, init=options.get("init"), seed=pair_seed(pair.name, 1))
        assert_same(matcher.match(pair), old)


def test_results_page_and_ablation_take_the_one_path(model, pair, monkeypatch):
    import benchmarks.ablation as ablation
    import benchmarks.results as results
    import diffpcr.model as model_module

    seed = pair_seed(pair.name, 0)
    coarse, encode_s = results._encode(model, pair, seed, torch.device("cpu"))
    for setting in (results.MatcherSetting("a", "a", 0), results.MatcherSetting("b", "b", 2, init="backbone"),
                    results.MatcherSetting("c", "c", 2, eta=1.0)):
        corr, seconds = results._sample_and_extract(model, coarse, pair, setting, seed, torch.device("cpu"))
        old, _ = old_path(model, pair, steps=setting.steps, init=setting.init, eta=setting.eta, seed=seed,
                          max_points=model.cfg.backbone.max_points)
        assert_same(corr, old)
        assert seconds > 0 and encode_s > 0

    calls = []
    real = model_module.sample_and_extract
    monkeypatch.setattr(model_module, "sample_and_extract", lambda *a, **k: calls.append(k) or real(*a, **k))
    ref = type("Ref", (), {"path": REPO / "nonrigid" / "data" / "demo_pair.npz", "name": pair.name})()
    monkeypatch.setattr(ablation, "SETTINGS", (("oneshot", 0, "gaussian"),))
    assert ablation.measure(WEIGHTS, [ref])["oneshot"]["num_correspondences"] > 0
    assert [k["steps"] for k in calls] == [0]


def test_compat_official_trajectory_ends_before_the_sigmoid():
    """With ``sampler.compat_official`` the output is sigmoid(E^0), not the last Ê_0 of the trajectory (the
    tests' tiny untrained model; threshold 0 so that every mutual maximum is a match)."""
    from diffpcr.config import with_compat_official
    from nonrigid.types import PointCloudPair
    from tests.helpers import sphere_clouds

    model = tiny_model(with_compat_official(tiny_config()))
    src, tgt = sphere_clouds(300, seed=1)
    pair = PointCloudPair(src=src, tgt=tgt, name="sphere")
    cap = model.cfg.backbone.max_points
    match = sample_and_extract(model, pair, steps=2, seed=0, threshold=0.0, trajectory=True)
    old, per_step = old_path(model, pair, steps=2, seed=0, trajectory=True, max_points=cap, threshold=0.0)
    assert len(match.trajectory) == 3 and not torch.equal(match.trajectory[-1], match.matrix)
    assert_same(match.correspondences, old)
    for k in range(3):
        assert len(per_step[k]) > 0
        assert_same(match.correspondences_at(k), per_step[k])
