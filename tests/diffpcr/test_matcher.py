"""Matcher plugins through the registry and the CLI, their options, determinism; the bench helpers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from diffpcr.config import SamplerConfig
from diffpcr.matcher import SHIPPED_WEIGHTS, DiffPCRMatcher, MatcherOptions
from diffpcr.model import save_checkpoint
from nonrigid.cli import main as cli_main
from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz
from nonrigid.registry import build_matcher
from tests.helpers import make_pair_npz, tiny_model


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return save_checkpoint(tmp_path_factory.mktemp("w") / "tiny.pt", tiny_model())


@pytest.fixture(scope="module")
def pair_path(tmp_path_factory):
    return make_pair_npz(tmp_path_factory.mktemp("p") / "pair.npz", n=500, seed=3)


def check_valid(corr, pair, threshold):
    k = len(corr)
    assert k > 0
    assert corr.src_idx.shape == (k,) and corr.tgt_idx.shape == (k,) and corr.confidence.shape == (k,)
    assert corr.src_points.shape == (k, 3) and corr.tgt_points.shape == (k, 3)
    assert corr.src_idx.dtype == torch.long and corr.tgt_idx.dtype == torch.long
    for values in (corr.src_points, corr.tgt_points, corr.confidence):
        assert bool(torch.isfinite(values).all())
    assert 0 <= int(corr.src_idx.min()) and int(corr.src_idx.max()) < pair.src.shape[0]
    assert 0 <= int(corr.tgt_idx.min()) and int(corr.tgt_idx.max()) < pair.tgt.shape[0]
    assert torch.all(corr.confidence > threshold) and torch.all(corr.confidence <= 1)
    # landmarks are superpoints: each lies within a coarse voxel of its nearest input point
    assert float((corr.src_points - pair.src[corr.src_idx]).norm(dim=1).max()) < 0.08 * 3 ** 0.5
    assert len(set(corr.src_idx.tolist())) <= k  # one row per mutual pair


def test_diffpcr_and_oneshot_through_the_registry(weights, pair_path):
    pair = load_4dmatch_npz(pair_path)
    diff = build_matcher("diffpcr", {"weights": str(weights), "steps": 2, "threshold": 0.0}, seed=1)
    assert diff.produces_matches
    corr = diff.match(pair)
    check_valid(corr, pair, 0.0)
    assert corr.meta["matcher"] == "diffpcr" and corr.meta["steps"] == 2 and corr.meta["eta"] == 0.0
    assert corr.meta["init"] == "gaussian" and corr.meta["threshold"] == 0.0
    assert corr.meta["num_superpoints"]["src"] > 0
    again = build_matcher("diffpcr", {"weights": str(weights), "steps": 2, "threshold": 0.0}, seed=1).match(pair)
    assert torch.equal(corr.src_idx, again.src_idx) and torch.equal(corr.confidence, again.confidence)

    one = build_matcher("oneshot", {"weights": str(weights), "threshold": 0.0})
    corr0 = one.match(pair)
    check_valid(corr0, pair, 0.0)
    assert corr0.meta["matcher"] == "oneshot" and corr0.meta["steps"] == 0 and corr0.meta["init"] is None


def test_sampler_options_change_the_result(weights, pair_path):
    pair = load_4dmatch_npz(pair_path)
    base = {"weights": str(weights), "steps": 2, "threshold": 0.0}
    a = build_matcher("diffpcr", base).match(pair)
    b = build_matcher("diffpcr", base | {"init": "backbone"}).match(pair)
    c = build_matcher("diffpcr", base | {"eta": 1.0}).match(pair)
    assert b.meta["init"] == "backbone" and c.meta["eta"] == 1.0
    assert not torch.equal(a.confidence, b.confidence) or not torch.equal(a.src_idx, b.src_idx)
    check_valid(c, pair, 0.0)  # what η = 1 does is checked below
    strict = build_matcher("diffpcr", base | {"threshold": 0.9, "mutual": False}).match(pair)
    assert torch.all(strict.confidence > 0.9)


def _backbone_run(weights, pair, eta, seed):
    """The whole matrix Ê_0 (every entry kept, row-major) from the backbone start (E^T = the Lepard matrix, so no
    random draw for it)."""
    options = {"weights": str(weights), "steps": 3, "init": "backbone", "eta": eta, "threshold": -1e9,
               "mutual": False, "grid_offsets": 1}
    return build_matcher("diffpcr", options, seed=seed).match(pair)


def test_eta_0_is_deterministic_and_eta_1_draws_noise_from_the_seed(weights, pair_path):
    """η scales DDIM's σ_t: at η = 0 the chain from the backbone matrix draws nothing, so the seed cannot change its
    result; at η = 1 each step but the last adds σ_t z, z drawn from the seeded generator."""
    pair = load_4dmatch_npz(pair_path)
    assert pair.src.shape[0] <= build_matcher("diffpcr", {"weights": str(weights)}).max_points  # no subsampling
    zero = [_backbone_run(weights, pair, 0.0, seed) for seed in (1, 2)]
    one = [_backbone_run(weights, pair, 1.0, seed) for seed in (1, 2, 1)]
    for corr in zero + one:
        assert len(corr) == corr.meta["num_superpoints"]["src"] * corr.meta["num_superpoints"]["tgt"]
    assert torch.equal(zero[0].confidence, zero[1].confidence) and torch.equal(zero[0].tgt_idx, zero[1].tgt_idx)
    assert torch.equal(one[0].confidence, one[2].confidence)  # seeded: the same seed, the same draws
    assert not torch.allclose(one[0].confidence, one[1].confidence, rtol=0, atol=1e-6)
    assert not torch.allclose(one[0].confidence, zero[0].confidence, rtol=0, atol=1e-6)


def test_eta_1_is_ancestral_ddpm_sampling(weights, pair_path):
    """With η = 1 each DDIM update is a draw from DDPM's posterior q(E^s | E^t, Ê_0) (s < t, the skipped chain's
    α = ᾱ_t / ᾱ_s): mean (√ᾱ_s (1 − α) Ê_0 + √α (1 − ᾱ_s) E^t) / (1 − ᾱ_t), variance (1 − ᾱ_s) (1 − α) / (1 − ᾱ_t).
    A chain written in that form, with the matcher's generator, must give the matcher's matrix."""
    from diffpcr.diffusion import timestep_pairs
    from diffpcr.model import encode_pair, extract_correspondences, inference
    from nonrigid.io import pair_seed

    pair = load_4dmatch_npz(pair_path)
    matcher = build_matcher("diffpcr", {"weights": str(weights), "steps": 3, "init": "backbone", "eta": 1.0,
                                        "threshold": -1e9, "mutual": False, "grid_offsets": 1}, seed=1)
    got = matcher.match(pair)
    model = matcher.model
    coarse, gen = encode_pair(model, pair, matcher.max_points, pair_seed(pair.name, 1))
    abar = model.schedule.alphas_cumprod.double()
    with inference(model):
        x = model.lepard(coarse).matrix.double()
        chain = timestep_pairs(3, model.schedule.num_steps, None)
        for i, (t, s) in enumerate(chain):
            e0 = model.denoiser(x.float(), torch.full((1,), t, dtype=torch.long), coarse).e0_hat.double()
            if i == len(chain) - 1:
                break  # the matrix is this last Ê_0
            alpha = abar[t] / abar[s]
            mean = (abar[s].sqrt() * (1 - alpha) * e0 + alpha.sqrt() * (1 - abar[s]) * x) / (1 - abar[t])
            std = ((1 - abar[s]) * (1 - alpha) / (1 - abar[t])).sqrt()
            x = mean + std * torch.randn(x.shape, generator=gen, dtype=torch.float32).double()
    n, m = got.meta["num_superpoints"]["src"], got.meta["num_superpoints"]["tgt"]
    want = extract_correspondences(e0[0, :n, :m].float(), coarse.src_points[0, :n], coarse.tgt_points[0, :m],
                                   pair.src, pair.tgt, -1e9, False)
    assert torch.equal(got.src_idx, want.src_idx) and torch.equal(got.tgt_idx, want.tgt_idx)
    torch.testing.assert_close(got.confidence, want.confidence, rtol=0, atol=1e-6)  # they are ~1e-2


def test_every_sampler_field_is_a_diffpcr_option(weights):
    sampler = {f.name for f in dataclasses.fields(SamplerConfig)}
    assert not sampler & {f.name for f in dataclasses.fields(MatcherOptions)}
    m = DiffPCRMatcher({"weights": str(weights), "start_step": 500, "steps": 5}, device=torch.device("cpu"), seed=0)
    assert m.sampler.start_step == 500 and m.sampler.steps == 5


def test_grid_cap_takes_the_seed_out_of_a_capped_cloud(weights, pair_path):
    """Above ``max_points`` the default ``grid`` cap feeds the network the same points whatever the seed (at η = 0
    from the backbone matrix nothing else is drawn, so the matches are equal); ``random`` draws a subset per seed."""
    from diffpcr.model import prepare_clouds
    from diffpcr.preprocess import grid_cap_indices

    pair = load_4dmatch_npz(pair_path)
    options = {"weights": str(weights), "steps": 2, "init": "backbone", "eta": 0.0, "threshold": -1e9,
               "mutual": False, "max_points": 300}
    grid = [build_matcher("diffpcr", options, seed=seed).match(pair) for seed in (1, 2)]
    assert grid[0].meta["cap"] == "grid" and len(grid[0]) > 0
    assert torch.equal(grid[0].src_idx, grid[1].src_idx) and torch.equal(grid[0].confidence, grid[1].confidence)
    src, tgt = prepare_clouds(pair, 300)
    assert torch.equal(src, pair.src[grid_cap_indices(pair.src, 300)]) and len(src) <= 300 and len(tgt) <= 300
    a, b = (prepare_clouds(pair, 300, torch.Generator().manual_seed(s), cap="random")[0] for s in (1, 2))
    assert len(a) == len(b) == 300 and not torch.equal(a, b)


@pytest.mark.parametrize("options, where", [
    ({"init": "zeros"}, "matcher.init"),
    ({"eta": 2.0}, "matcher.eta"),
    ({"steps": 0}, "matcher.steps"),
    ({"steps": "many"}, "matcher.steps"),
    ({"colour": 1}, "colour"),
    ({"max_points": 0}, "matcher.max_points"),
    ({"cap": "farthest"}, "matcher.cap"),
    ({"grid_offsets": 0}, "matcher.grid_offsets"),
    ({"grid_support": 1.5}, "matcher.grid_support"),
    ({"grid_support_radius": 0.0}, "matcher.grid_support_radius"),
])
def test_bad_options_raise_input_error(weights, options, where):
    with pytest.raises(InputError, match=where.replace(".", r"\.")):
        build_matcher("diffpcr", {"weights": str(weights), **options})


def test_oneshot_has_no_sampler_options_and_bad_weights_are_input_errors(weights, tmp_path):
    with pytest.raises(InputError, match="steps"):
        build_matcher("oneshot", {"weights": str(weights), "steps": 3})
    with pytest.raises(InputError, match="not found"):
        build_matcher("diffpcr", {"weights": str(tmp_path / "none.pt")})
    with pytest.raises(InputError, match="preset 'small'"):
        build_matcher("diffpcr", {"weights": str(weights), "preset": "paper"})


def test_no_shipped_weights_asks_for_matcher_weights(monkeypatch, tmp_path):
    import diffpcr.matcher as matcher_module

    monkeypatch.setattr(matcher_module, "SHIPPED_WEIGHTS", tmp_path / "absent.pt")
    with pytest.raises(InputError, match="matcher.weights"):
        build_matcher("diffpcr", {})


def test_shipped_weights_load_and_match():
    """The package ships weights (diffpcr/weights/diffpcr_small.pt): the default matcher builds from them and
    matches the bundled demo pair (4000 / 3619 points) with valid, mostly correct correspondences."""
    from nonrigid.demo import demo_pair_path
    from nonrigid.metrics import coarse_gt_target, inlier_ratio

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    matcher = build_matcher("diffpcr", {}, seed=0)
    assert matcher.weights == SHIPPED_WEIGHTS and matcher.model.cfg.preset == "small"
    assert SHIPPED_WEIGHTS.stat().st_size < 20e6
    pair = load_4dmatch_npz(demo_pair_path())
    corr = matcher.match(pair)
    check_valid(corr, pair, matcher.threshold)
    assert corr.meta["matcher"] == "diffpcr" and corr.meta["steps"] == matcher.sampler.steps
    assert corr.meta["weights"] == str(SHIPPED_WEIGHTS)
    # the default: 4 copies on shifted grids; within each copy's rows, mutual matches (no superpoint twice)
    counts = corr.meta["offset_counts"]
    assert corr.meta["grid_offsets"] == 4 == len(counts) and len(corr) <= sum(counts)
    first = slice(0, counts[0])
    assert len(torch.unique(corr.src_points[first], dim=0)) == counts[0] == len(torch.unique(corr.tgt_points[first],
                                                                                            dim=0))
    # and no (source, target) pair twice over all copies
    assert len(torch.unique(torch.cat([corr.src_points, corr.tgt_points], dim=1), dim=0)) == len(corr)
    # trained, not random: a random pairing of these superpoints is right about 1 % of the time
    rot, trans = pair.gt_rigid()
    gt_tgt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
    assert inlier_ratio(corr.src_points, corr.tgt_points, gt_tgt, thresh=0.04) > 15.0
    shuffled = corr.tgt_points[torch.randperm(len(corr), generator=torch.Generator().manual_seed(0))]
    assert inlier_ratio(corr.src_points, shuffled, gt_tgt, thresh=0.04) < 10.0


def test_run_command_end_to_end_with_the_diffpcr_matcher(weights, pair_path, tmp_path):
    out = tmp_path / "run"
    code = cli_main(["run", "--pair", str(pair_path), "--matcher", "diffpcr", "--set", f"matcher.weights={weights}",
                     "--set", "matcher.steps=2", "--set", "matcher.init=backbone", "--set", "matcher.eta=0.5",
                     "--set", "matcher.threshold=0.0", "--backend", "rigid", "--pruner", "none", "--no-preview",
                     "--out", str(out), "--quiet"])  # untrained weights: the default pruner would drop every match
    assert code == 0
    data = np.load(out / "correspondences.npz")
    assert data["src_idx"].shape[0] > 0
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["IR"] is not None and metrics["num_correspondences"] == data["src_idx"].shape[0]


def test_run_command_with_the_default_backend(weights, pair_path, tmp_path):
    pytest.importorskip("ndp.backend")
    out = tmp_path / "run_ndp"
    code = cli_main(["run", "--pair", str(pair_path), "--matcher", "diffpcr", "--set", f"matcher.weights={weights}",
                     "--set", "matcher.steps=2", "--no-preview", "--out", str(out), "--quiet"])
    assert code == 0 and (out / "deformation.pt").is_file()


def test_run_command_bad_matcher_option_is_exit_code_2(weights, pair_path, tmp_path, capsys):
    code = cli_main(["run", "--pair", str(pair_path), "--matcher", "diffpcr", "--set", f"matcher.weights={weights}",
                     "--set", "matcher.init=sideways", "--out", str(tmp_path / "x"), "--quiet"])
    assert code == 2 and "matcher.init" in capsys.readouterr().err


def test_grid_offsets_are_the_halton_points_times_the_spacing():
    from diffpcr.model import grid_offsets

    want = np.array([[0, 0, 0], [1 / 2, 1 / 3, 1 / 5], [1 / 4, 2 / 3, 2 / 5], [3 / 4, 1 / 9, 3 / 5],
                     [1 / 8, 4 / 9, 4 / 5], [5 / 8, 7 / 9, 1 / 25]])
    np.testing.assert_allclose(grid_offsets(6, 0.08).numpy(), want * 0.08, rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid_offsets(1, 0.5).numpy(), [[0, 0, 0]], atol=0)
    with pytest.raises(ValueError, match="count >= 1"):
        grid_offsets(0, 0.08)


def test_first_of_duplicates_against_a_slow_twin():
    from diffpcr.model import _first_of_duplicates

    rng = np.random.default_rng(0)
    rows = torch.from_numpy(rng.integers(0, 4, size=(200, 2)).astype(np.float64))
    conf = torch.from_numpy(rng.integers(0, 3, size=200) / 3.0)
    best = {}
    for i in range(200):  # the highest confidence per distinct row, the first of equals
        key = tuple(rows[i].tolist())
        if key not in best or float(conf[i]) > float(conf[best[key]]):
            best[key] = i
    assert _first_of_duplicates(rows, conf).tolist() == sorted(best.values())
    assert _first_of_duplicates(rows[:0], conf[:0]).tolist() == []


def test_grid_support_against_a_slow_twin():
    """Chunked, vectorised support counts equal a loop over every pair of matches, on random matches of 5 copies
    with exact repeats, near repeats and lone matches."""
    from diffpcr.model import grid_support

    rng = np.random.default_rng(4)
    base = rng.uniform(0, 1, size=(60, 6))
    rows, copy = [], []
    for c in range(5):
        pick = rng.random(60) < 0.6
        rows.append(base[pick] + rng.normal(0, 0.02, size=(int(pick.sum()), 6)) * (c % 2))
        copy += [c] * int(pick.sum())
    rows = torch.from_numpy(np.concatenate(rows))
    copy = torch.tensor(copy)
    radius = 0.03
    want = []
    for i in range(len(rows)):
        hit = set()
        for j in range(len(rows)):
            if int(copy[j]) != int(copy[i]) and float((rows[j, :3] - rows[i, :3]).norm()) < radius \
                    and float((rows[j, 3:] - rows[i, 3:]).norm()) < radius:
                hit.add(int(copy[j]))
        want.append(len(hit))
    for chunk in (7, 1024):
        assert grid_support(rows[:, :3], rows[:, 3:], copy, radius, chunk=chunk).tolist() == want
    assert grid_support(rows[:0, :3], rows[:0, 3:], copy[:0], radius).tolist() == []


def test_merge_copies_keeps_what_enough_other_grids_repeat():
    """Closed form: three copies; a match all three give (to within the radius), one two give, one only one
    gives, and one whose source repeats but whose target does not. q = 1 keeps the first (once: the exact
    repeat merged, the higher confidence kept), q = 0.5 the first two, q = 0 every distinct row."""
    from diffpcr.model import merge_copies
    from nonrigid.types import Correspondences

    def copy(rows, conf):
        pts = torch.tensor(rows, dtype=torch.float64)
        return Correspondences(torch.arange(len(rows)), torch.arange(len(rows)), pts[:, :3], pts[:, 3:],
                               torch.tensor(conf, dtype=torch.float64), {"matcher": "m"})

    a, b, lone, half = [0, 0, 0, 1, 1, 1], [5, 0, 0, 6, 0, 0], [9, 9, 9, 3, 3, 3], [0, 5, 0, 2, 2, 2]
    parts = [copy([a, b, lone, half], [0.5, 0.5, 0.9, 0.5]),
             copy([a, [5.01, 0, 0, 6, 0, 0], [0, 5, 0, 8, 8, 8]], [0.7, 0.4, 0.5]),
             copy([[0.01, 0, 0, 1, 1, 1.01]], [0.3])]
    every = merge_copies(parts)
    assert len(every) == 4 + 3 + 1 - 1 and "grid_support" not in every.meta  # a given twice exactly: once
    assert every.meta["offset_counts"] == [4, 3, 1] and every.meta["grid_offsets"] == 3
    full = merge_copies(parts, support=1.0, support_radius=0.05)
    assert full.src_points.tolist() == [[0, 0, 0], [0.01, 0, 0]] and full.confidence.tolist() == [0.7, 0.3]
    assert full.meta["grid_support"] == {"fraction": 1.0, "radius": 0.05, "copies_needed": 2, "given": 8, "kept": 3}
    half_kept = merge_copies(parts, support=0.5, support_radius=0.05)
    assert sorted(map(tuple, half_kept.src_points.tolist())) == [(0, 0, 0), (0.01, 0, 0), (5, 0, 0), (5.01, 0, 0)]
    assert half_kept.meta["grid_support"]["copies_needed"] == 1


def test_grid_offsets_option_matches_translated_copies_and_moves_them_back(weights, pair_path):
    """``grid_offsets`` K: the first rows are the pair's own matches, the k-th copy's rows are the matches of the
    pair translated by the k-th offset, moved back by it; 1 is the plain matcher."""
    import dataclasses as dc

    from diffpcr.model import grid_offsets, match_pair
    from diffpcr.preprocess import level_grid_sizes

    pair = load_4dmatch_npz(pair_path)
    options = {"weights": str(weights), "steps": 2, "init": "backbone", "threshold": 0.0}
    plain = build_matcher("diffpcr", options | {"grid_offsets": 1}, seed=1).match(pair)
    assert torch.equal(match_pair(build_matcher("diffpcr", options, seed=1).model, pair, steps=2, init="backbone",
                                  threshold=0.0, seed=matcher_seed(pair)).src_points, plain.src_points)
    matcher = build_matcher("diffpcr", options | {"grid_offsets": 3}, seed=1)
    assert matcher.info()["grid_offsets"] == 3
    corr = matcher.match(pair)
    counts = corr.meta["offset_counts"]
    assert corr.meta["grid_offsets"] == 3 and len(counts) == 3 and counts[0] == len(plain)
    assert len(corr) <= sum(counts) and len(corr) > len(plain)
    check_valid(corr, pair, 0.0)
    assert torch.equal(corr.src_points[:len(plain)], plain.src_points)
    assert torch.equal(corr.src_idx[:len(plain)], plain.src_idx)
    cfg = matcher.model.cfg.backbone
    shift = grid_offsets(3, level_grid_sizes(cfg)[cfg.coarse_level])[1].to(pair.src)
    moved = dc.replace(pair, src=pair.src + shift, tgt=pair.tgt + shift)
    second = match_pair(matcher.model, moved, steps=2, init="backbone", threshold=0.0, seed=matcher_seed(pair))
    assert counts[1] == len(second)
    assert not torch.equal(second.src_points - shift, plain.src_points[:len(second)]) or len(second) != len(plain)
    rows = torch.cat([corr.src_points, corr.tgt_points], dim=1)
    for s, t in zip(second.src_points - shift, second.tgt_points - shift):  # every row of copy 2 is in the result
        assert float((rows - torch.cat([s, t])).abs().max(dim=1).values.min()) < 1e-6
    assert len(torch.unique(rows, dim=0)) == len(corr)  # no superpoint pair twice


def test_grid_support_option_keeps_a_subset_of_the_shifted_grids_matches():
    """The plugin option on the shipped weights and the demo pair (trained matches repeat across grids; an
    untrained network's do not): the matches are those of the same copies without the test, minus the ones too
    few other copies repeat; the radius is in coarse voxels; report.json's matcher info has both."""
    from diffpcr.preprocess import level_grid_sizes
    from nonrigid.demo import demo_pair_path

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    pair = load_4dmatch_npz(demo_pair_path())
    options = {"steps": 2, "grid_offsets": 3}
    every = build_matcher("diffpcr", options, seed=1).match(pair)
    matcher = build_matcher("diffpcr", options | {"grid_support": 0.5, "grid_support_radius": 0.5}, seed=1)
    assert matcher.info()["grid_support"] == 0.5 and matcher.info()["grid_support_radius"] == 0.5
    kept = matcher.match(pair)
    cfg = matcher.model.cfg.backbone
    info = kept.meta["grid_support"]
    assert info["radius"] == pytest.approx(0.5 * level_grid_sizes(cfg)[cfg.coarse_level])
    assert info["copies_needed"] == 1
    assert info["given"] == sum(kept.meta["offset_counts"]) and len(kept) <= info["kept"] <= info["given"]
    rows = {tuple(r) for r in torch.cat([every.src_points, every.tgt_points], 1).tolist()}
    assert 0 < len(kept) < len(every)
    assert all(tuple(r) in rows for r in torch.cat([kept.src_points, kept.tgt_points], 1).tolist())


def matcher_seed(pair):
    from nonrigid.io import pair_seed

    return pair_seed(pair.name, 1)
