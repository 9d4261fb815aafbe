"""Training's validation scores matches as `nonrigid eval` does: the same correspondence_metrics, with the eval
settings of the config (`nonrigid train --set eval.match_thresh=...`), and the benchmarks follow the same rule."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from diffpcr.data import FourDMatchPairs
from diffpcr.model import load_checkpoint, load_model, match_pair
from diffpcr.train import DistInfo, validate
from nonrigid.cli import main as cli_main
from nonrigid.errors import InputError
from nonrigid.pipeline import EvalConfig, correspondence_metrics, evaluate
from tests.helpers import TINY_D, pair_folder, tiny_config, tiny_model

# An untrained tiny network keeps no match above the default threshold 0.2; with 0 every mutual match counts,
# so the pairs have tens of matches and IR / NFMR depend on the thresholds.
THRESHOLD_0 = {"threshold": 0.0}
TRAIN_SETS = [
    f"backbone.feature_dim={TINY_D}", "backbone.first_feats=8", "backbone.neighbour_limits=[6, 12, 22, 30]",
    f"transformer.feature_dim={TINY_D}", "transformer.n_heads=2", f"denoiser.feature_dim={TINY_D}",
    "denoiser.n_heads=2", "denoiser.n_layers=2", "correspondence.threshold=0.0",
]
ONE_PROCESS = DistInfo(0, 1, torch.device("cpu"), False)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """DIR/train with 1 pair and DIR/val with 2."""
    root = tmp_path_factory.mktemp("data")
    pair_folder(root / "train", count=1, n=400)
    pair_folder(root / "val", count=2, n=400, seed=10)
    return root


def _mean_metrics(model, dataset, eval_cfg, steps: int = 0, seed: int = 0) -> dict:
    """Mean IR / NFMR over the dataset's pairs, each pair scored by pipeline.evaluate (as `nonrigid eval` does)."""
    rows = []
    for index in range(len(dataset)):
        pair = dataset.load_pair(index)
        corr = match_pair(model, pair, steps=steps, seed=seed)
        rows.append(evaluate(pair, torch.zeros_like(pair.src), corr, eval_cfg))
    return {key: sum(r[key] for r in rows) / len(rows) for key in ("IR", "NFMR")}


def test_validate_scores_pairs_with_the_given_eval_settings_as_evaluate_does(data):
    cfg = tiny_config(correspondence=THRESHOLD_0)
    model = tiny_model(cfg)
    dataset = FourDMatchPairs(data / "val", cfg, augment=False, seed=0)
    seen = {}
    for thresh in (0.04, 0.3):
        eval_cfg = EvalConfig(match_thresh=thresh)
        got = validate(model, dataset, steps=0, seed=0, dist_info=ONE_PROCESS, eval_cfg=eval_cfg)
        want = _mean_metrics(model, dataset, eval_cfg)
        assert got["pairs"] == 2 and got["num_correspondences"] > 3
        assert got["IR"] == pytest.approx(want["IR"], rel=1e-12, abs=1e-12)
        assert got["NFMR"] == pytest.approx(want["NFMR"], rel=1e-12, abs=1e-12)
        seen[thresh] = got["IR"]
    assert seen[0.3] > seen[0.04]  # the threshold is used, not a fixed 0.04 m
    # no eval settings: the pipeline's eval defaults
    default = validate(model, dataset, steps=0, seed=0, dist_info=ONE_PROCESS)
    assert default["IR"] == seen[0.04]


def _train(out: Path, data: Path, *extra: str) -> list[str]:
    sets = []
    for item in [*TRAIN_SETS, *extra]:
        sets += ["--set", item]
    return ["train", "--preset", "small", *sets, "--data", str(data), "--val-steps", "0", "--out", str(out),
            "--quiet"]


def _last_val(run: Path) -> dict:
    return json.loads((run / "val_log.jsonl").read_text().splitlines()[-1])


def _check_logged_metrics(run: Path, data: Path, eval_cfg: EvalConfig) -> None:
    """The run's last validation row is what pipeline.evaluate gives for the same correspondences."""
    row = _last_val(run)
    ckpt = load_checkpoint(run / "last.pt")
    assert row["step"] == ckpt.payload["step"]
    dataset = FourDMatchPairs(data / "val", ckpt.config, augment=False, seed=0)
    want = _mean_metrics(load_model(run / "last.pt"), dataset, eval_cfg)
    assert row["IR"] == pytest.approx(want["IR"], rel=1e-12, abs=1e-12), run
    assert row["NFMR"] == pytest.approx(want["NFMR"], rel=1e-12, abs=1e-12), run


def test_train_set_eval_changes_validation_ir_as_it_changes_evals(tmp_path, data):
    default, loose = tmp_path / "default", tmp_path / "loose"
    loose_cfg = EvalConfig(match_thresh=0.3, nfmr_radius=0.5)
    assert cli_main([*_train(default, data), "--max-steps", "0"]) == 0
    assert cli_main([*_train(loose, data, "eval.match_thresh=0.3", "eval.nfmr_radius=0.5"), "--max-steps", "0"]) == 0
    assert _last_val(loose)["IR"] > _last_val(default)["IR"]
    _check_logged_metrics(default, data, EvalConfig())
    _check_logged_metrics(loose, data, loose_cfg)
    # the run records its eval settings (config.yaml, checkpoints), and a resumed run scores with them
    assert load_checkpoint(loose / "last.pt").payload["eval"] == dataclasses.asdict(loose_cfg)
    assert load_checkpoint(default / "last.pt").payload["eval"] == dataclasses.asdict(EvalConfig())
    assert "match_thresh: 0.3" in (loose / "config.yaml").read_text()
    assert cli_main(["train", "--resume", str(loose / "last.pt"), "--max-steps", "1", "--val-steps", "0",
                     "--quiet"]) == 0
    assert _last_val(loose)["step"] == 1
    _check_logged_metrics(loose, data, loose_cfg)
    # and the run's config.yaml starts a run with the same settings
    again = tmp_path / "again"
    assert cli_main(["train", "--config", str(loose / "config.yaml"), "--data", str(data), "--max-steps", "0",
                     "--val-steps", "0", "--out", str(again), "--quiet"]) == 0
    _check_logged_metrics(again, data, loose_cfg)
    assert load_checkpoint(again / "last.pt").payload["eval"] == dataclasses.asdict(loose_cfg)


def test_a_bad_eval_setting_is_an_input_error(tmp_path, data, capsys):
    assert cli_main([*_train(tmp_path / "r", data, "eval.nope=1"), "--max-steps", "0"]) == 2
    assert "nope" in capsys.readouterr().err


def test_ablation_scores_with_the_eval_section_of_its_set_options(data):
    from benchmarks.ablation import _eval_config

    assert _eval_config([]) == EvalConfig()
    assert _eval_config(["eval.match_thresh=0.3"]) == EvalConfig(match_thresh=0.3)
    with pytest.raises(InputError, match="only eval"):
        _eval_config(["backend.levels=1"])
    # the ablation's per-pair numbers are correspondence_metrics', which evaluate also reports
    cfg = tiny_config(correspondence=THRESHOLD_0)
    pair = FourDMatchPairs(data / "val", cfg, augment=False, seed=0).load_pair(0)
    corr = match_pair(tiny_model(cfg), pair, steps=0, seed=0)
    eval_cfg = EvalConfig(match_thresh=0.3)
    full = evaluate(pair, torch.zeros_like(pair.src), corr, eval_cfg)
    assert correspondence_metrics(pair, corr, eval_cfg) == {k: full[k] for k in ("IR", "NFMR", "num_correspondences")}
