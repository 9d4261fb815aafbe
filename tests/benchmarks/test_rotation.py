"""The rotation benchmark's pairs: the target in the source's frame turned by exactly the angle, ground truth
kept consistent; the summary's means."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from benchmarks.rotation import _axis_angle, summarise, view_at_angle
from nonrigid.io import load_4dmatch_npz
from tests.helpers import make_pair_npz


@pytest.mark.parametrize("degrees", [0.0, 90.0, 180.0])
def test_view_at_angle_turns_the_views_by_exactly_the_angle(tmp_path, degrees):
    path = make_pair_npz(tmp_path / "a" / "cam1_0000_cam2_0001.npz", n=200, seed=3, angle=0.7)
    pair = load_4dmatch_npz(path, max_points=None)
    axis = np.array([1.0, -2.0, 0.5])
    turned = view_at_angle(pair, axis, degrees)
    rot, trans = turned.gt_rigid()
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(rot.double())) - 1.0) / 2.0))))
    assert abs(angle - degrees) < 1e-3
    # where each source point lands, before and after: the same points of the turned target
    r0, t0 = pair.gt_rigid()
    before = (pair.src + pair.gt_s2t_flow) @ r0.T + t0  # in the stored target frame
    aligned = (before - t0) @ r0  # in the source frame
    after = (pair.src + pair.gt_s2t_flow) @ rot.T + trans
    c = ((pair.tgt - t0) @ r0).mean(0)
    a = torch.from_numpy(_axis_angle(axis, degrees)).float()
    assert torch.allclose(after, (aligned - c) @ a.T + c, atol=1e-4)


def test_summary_means_per_variant_and_angle():
    rows = [{"variant": v, "angle_deg": a, "IR": ir, "NFMR": 2 * ir, "residual_angle_deg": 0.0}
            for v in ("matcher", "rigid_init") for a in (0.0, 90.0) for ir in (10.0, 30.0)]
    s = summarise(rows)
    assert s["matcher"]["90"]["IR"] == 20.0 and s["rigid_init"]["0"]["NFMR"] == 40.0
    assert s["matcher"]["0"]["IR_std"] == 10.0 and s["matcher"]["0"]["cases"] == 2


def test_evaluate_pairs_matches_on_the_pairs_own_grid(tmp_path):
    """End to end on a tiny model: a row per (angle, axis, variant), the plugin on one grid whatever its default
    (so the figures of every shipped file compare), and that recorded."""
    from benchmarks.rotation import VARIANTS, evaluate_pairs
    from diffpcr.model import save_checkpoint
    from tests.helpers import tiny_model

    weights = save_checkpoint(tmp_path / "tiny.pt", tiny_model())
    (tmp_path / "s4dm" / "val" / "shape").mkdir(parents=True)
    make_pair_npz(tmp_path / "s4dm" / "val" / "shape" / "pair.npz", n=300, seed=2)
    out = evaluate_pairs([tmp_path / "s4dm"], pairs=1, axes=1, angles=(0.0, 90.0), weights=str(weights), quiet=True)
    assert out["grid_offsets"] == 1 and out["pairs"] == ["s4dm/shape/pair.npz"]
    assert len(out["rows"]) == 2 * len(VARIANTS)
    assert {(r["angle_deg"], r["variant"]) for r in out["rows"]} == {(a, v) for a in (0.0, 90.0) for v in VARIANTS}
    assert all(0.0 <= r["IR"] <= 100.0 and r["seconds"] > 0 for r in out["rows"])
