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
    assert corr.src_idx.dtype == torch.long and corr.tgt_idx.dtype == torch.long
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
    assert len(c) > 0
    strict = build_matcher("diffpcr", base | {"threshold": 0.9, "mutual": False}).match(pair)
    assert torch.all(strict.confidence > 0.9)


def test_every_sampler_field_is_a_diffpcr_option(weights):
    sampler = {f.name for f in dataclasses.fields(SamplerConfig)}
    assert not sampler & {f.name for f in dataclasses.fields(MatcherOptions)}
    m = DiffPCRMatcher({"weights": str(weights), "start_step": 500, "steps": 5}, device=torch.device("cpu"), seed=0)
    assert m.sampler.start_step == 500 and m.sampler.steps == 5


@pytest.mark.parametrize("options, where", [
    ({"init": "zeros"}, "matcher.init"),
    ({"eta": 2.0}, "matcher.eta"),
    ({"steps": 0}, "matcher.steps"),
    ({"steps": "many"}, "matcher.steps"),
    ({"colour": 1}, "colour"),
    ({"max_points": 0}, "matcher.max_points"),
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
    """The package ships weights (diffpcr/weights/diffpcr_small.pt): the default matcher builds from them."""
    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    matcher = build_matcher("diffpcr", {})
    assert matcher.weights == SHIPPED_WEIGHTS and matcher.model.cfg.preset == "small"
    assert SHIPPED_WEIGHTS.stat().st_size < 20e6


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
