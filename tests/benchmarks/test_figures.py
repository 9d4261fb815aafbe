"""Figures: the metric-vs-steps plot (image written, rows validated) and the reverse-sampling panels (image size,
per-step IR and match counts equal to those of match_pair computed independently, green/red lines, determinism)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from benchmarks.figures import plot_metric_vs_steps, render_sampling_steps
from diffpcr.model import match_pair
from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz
from nonrigid.metrics import coarse_gt_target, inlier_ratio
from tests.helpers import make_pair_npz, tiny_model

PANEL = (160, 120)


def _rows():
    rows = []
    for name, base in (("4DMatch", 80.0), ("4DLoMatch", 55.0)):
        rows += [{"dataset": name, "steps": s, "IR": base + s ** 0.5, "NFMR": base + 3 + s ** 0.4, "extra": 1}
                 for s in (0, 1, 2, 3, 10, 20)]
    return rows


def test_plot_metric_vs_steps_writes_png(tmp_path):
    out = plot_metric_vs_steps(_rows(), tmp_path / "sub" / "steps.png")
    assert out == tmp_path / "sub" / "steps.png"
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size == (1200, 480)  # 10 × 4 in at 120 dpi
        rgb = np.asarray(img.convert("RGB"))
    assert (rgb.reshape(-1, 3).std(axis=0) > 10).all()  # something was drawn on the white canvas
    assert [p.name for p in out.parent.iterdir()] == ["steps.png"]  # no temporary file left behind
    # one dataset with its one-shot point only, and with the steps rows only
    plot_metric_vs_steps([{"dataset": "a", "steps": 0, "IR": 1.0, "NFMR": 2.0}], tmp_path / "one.png")
    plot_metric_vs_steps([{"dataset": "a", "steps": 5, "IR": 1.0, "NFMR": 2.0}], tmp_path / "two.png")
    assert (tmp_path / "one.png").stat().st_size > 0 and (tmp_path / "two.png").stat().st_size > 0


def test_plot_metric_vs_steps_rejects_bad_rows(tmp_path):
    rows = _rows()
    del rows[3]["IR"]
    with pytest.raises(ValueError, match="row 3 has no key 'IR'"):
        plot_metric_vs_steps(rows, tmp_path / "x.png")
    with pytest.raises(ValueError, match="non-empty list"):
        plot_metric_vs_steps([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="'steps' must be an int >= 0"):
        plot_metric_vs_steps([{"dataset": "a", "steps": -1, "IR": 1.0, "NFMR": 2.0}], tmp_path / "x.png")
    with pytest.raises(ValueError, match="'NFMR' must be a finite number"):
        plot_metric_vs_steps([{"dataset": "a", "steps": 1, "IR": 1.0, "NFMR": float("nan")}], tmp_path / "x.png")
    with pytest.raises(ValueError, match="second row for dataset 'a' at steps 1"):
        plot_metric_vs_steps([{"dataset": "a", "steps": 1, "IR": 1.0, "NFMR": 2.0}] * 2, tmp_path / "x.png")
    with pytest.raises(InputError, match="extension"):
        plot_metric_vs_steps(_rows(), tmp_path / "x.gif")
    assert not any(tmp_path.iterdir())


@pytest.fixture(scope="module")
def model_and_pair(tmp_path_factory):
    """An untrained tiny model that keeps every mutual match (threshold 0), and a 500-point sphere pair."""
    model = tiny_model()
    model.cfg = dataclasses.replace(model.cfg, correspondence=dataclasses.replace(model.cfg.correspondence,
                                                                                    threshold=0.0))
    pair = load_4dmatch_npz(make_pair_npz(tmp_path_factory.mktemp("p") / "pair.npz", n=500, seed=3))
    return model, pair


def _errors(pair, corr) -> torch.Tensor:
    """(K,) |GT warp of each matched source superpoint − its matched target superpoint|, metres."""
    rot, trans = pair.gt_rigid()
    gt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
    return (gt - corr.tgt_points).norm(dim=1)


def _hue_pixels(rgb: np.ndarray) -> tuple[int, int]:
    """(green, red) pixel counts: strongly saturated line colours, not the grey points or black text."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return int(((g - r > 60) & (g - b > 60)).sum()), int(((r - g > 80) & (r - b > 80)).sum())


def test_render_sampling_steps_matches_match_pair(tmp_path, offscreen, model_and_pair):
    model, pair = model_and_pair
    steps, seed = 2, 5
    # Independent reference: the matcher's own path, one call per number of steps.
    corr0 = match_pair(model, pair, steps=0, seed=seed)
    corr2 = match_pair(model, pair, steps=steps, seed=seed)
    err0 = _errors(pair, corr0)
    assert len(corr0) >= 6
    thresh = float(err0.median())  # about half of the one-shot matches are inliers: IR is neither 0 nor 100
    rot, trans = pair.gt_rigid()
    want = []
    for corr in (corr0, corr2):
        gt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
        want.append(inlier_ratio(corr.src_points, corr.tgt_points, gt, thresh=thresh))
    assert 0.0 < want[0] < 100.0

    model.train()
    out = render_sampling_steps(model, pair, tmp_path / "steps.png", steps=steps, show=(0, 1, 2), seed=seed,
                                thresh=thresh, panel_size=PANEL)
    assert model.training  # restored
    assert all(p.grad is None for p in model.parameters())
    assert out["steps"] == [0, 1, 2] and len(out["IR"]) == 3 and len(out["num"]) == 3
    assert out["num"][0] == len(corr0) and out["num"][2] == len(corr2)
    assert out["IR"][0] == pytest.approx(want[0], abs=1e-9)
    assert out["IR"][2] == pytest.approx(want[1], abs=1e-9)

    with Image.open(tmp_path / "steps.png") as img:
        assert img.format == "PNG" and img.size == (3 * PANEL[0], PANEL[1])
        rgb = np.asarray(img.convert("RGB"))
    green, red = _hue_pixels(rgb[:, : PANEL[0]])  # the step-0 panel has inliers and outliers
    assert green > 0 and red > 0, (green, red)
    assert [p.name for p in tmp_path.iterdir()] == ["steps.png"]

    # same seed: same numbers and the same image
    again = render_sampling_steps(model, pair, tmp_path / "again.png", steps=steps, show=(0, 1, 2), seed=seed,
                                  thresh=thresh, panel_size=PANEL)
    assert again == out
    with Image.open(tmp_path / "again.png") as img:
        assert np.array_equal(np.asarray(img.convert("RGB")), rgb)


def test_render_sampling_steps_thresholds_and_bad_input(tmp_path, offscreen, model_and_pair):
    model, pair = model_and_pair
    # show = (0,) needs no denoiser call; a huge threshold makes every match an inlier (all green)
    out = render_sampling_steps(model, pair, tmp_path / "zero.png", steps=0, show=(0,), thresh=10.0,
                                panel_size=PANEL)
    assert out["IR"] == [100.0] and out["num"][0] == len(match_pair(model, pair, steps=0, seed=0))
    with Image.open(tmp_path / "zero.png") as img:
        assert img.size == PANEL
        green, red = _hue_pixels(np.asarray(img.convert("RGB")))
    assert green > 0 and red == 0, (green, red)

    with pytest.raises(ValueError, match=r"show \[0, 3\] has steps \[3\] outside \[0, steps = 2\]"):
        render_sampling_steps(model, pair, tmp_path / "x.png", steps=2, show=(0, 3))
    with pytest.raises(ValueError, match="ground truth"):
        render_sampling_steps(model, dataclasses.replace(pair, gt_s2t_flow=None), tmp_path / "x.png", steps=2,
                              show=(0,))
    with pytest.raises(InputError, match="extension"):
        render_sampling_steps(model, pair, tmp_path / "x.txt", steps=0, show=(0,))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["zero.png"]
