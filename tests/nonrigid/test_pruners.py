"""The correspondence pruners: slow twins of the consistency graph and the clique support, hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nonrigid.errors import InputError
from nonrigid.pruners import (ConsistencyPruner, NoPruner, clique_support, cloud_extent, length_compatibility)
from nonrigid.registry import available, build_pruner, PRUNER_GROUP
from nonrigid.types import Correspondences, PointCloudPair


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _corr(src: np.ndarray, tgt: np.ndarray) -> Correspondences:
    k = len(src)
    idx = torch.arange(k)
    return Correspondences(idx, idx.clone(), torch.as_tensor(src, dtype=torch.float32),
                           torch.as_tensor(tgt, dtype=torch.float32), torch.ones(k), {"matcher": "test"})


def _pair(src: np.ndarray, tgt: np.ndarray, name: str = "test") -> PointCloudPair:
    return PointCloudPair(torch.as_tensor(src, dtype=torch.float32), torch.as_tensor(tgt, dtype=torch.float32), name)


def _twin_compatibility(src, tgt, radius, tol_abs, tol_rel):
    k = len(src)
    nb = np.zeros((k, k), bool)
    comp = np.zeros((k, k), bool)
    for i in range(k):
        for j in range(k):
            if i == j:
                continue
            ds = math.dist(src[i], src[j])
            dt = math.dist(tgt[i], tgt[j])
            nb[i, j] = ds < radius
            comp[i, j] = nb[i, j] and abs(dt - ds) <= tol_abs + tol_rel * ds
    return nb, comp


def _twin_support(comp: np.ndarray) -> np.ndarray:
    k = len(comp)
    out = np.zeros(k, np.int64)
    for i in range(k):
        commons = sorted((sum(comp[i, m] and comp[m, j] for m in range(k)) for j in range(k) if comp[i, j]),
                         reverse=True)
        h = 0
        for q in range(1, len(commons) + 1):
            if commons[q - 1] >= q - 1:
                h = q
        out[i] = h
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compatibility_and_support_match_slow_twins(seed):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, (40, 3))
    tgt = src @ _rotation(rng.normal(size=3), 0.7).T + 0.3
    tgt[rng.permutation(40)[:15]] = rng.uniform(-1, 1, (15, 3))  # some wrong targets
    graph = length_compatibility(torch.as_tensor(src), torch.as_tensor(tgt), 1.5, 0.05, 0.05)
    nb, comp = _twin_compatibility(src, tgt, 1.5, 0.05, 0.05)
    assert np.array_equal(graph.neighbours.numpy(), nb)
    assert np.array_equal(graph.compatible.numpy(), comp)
    support = clique_support(graph.compatible).numpy()
    twin = _twin_support(comp)
    assert np.array_equal(support, twin), f"max |diff| {np.abs(support - twin).max()} at {np.abs(support - twin).argmax()}"


def test_clique_support_closed_form():
    # a clique of 6 (support 5 each) plus an isolated pair (support 1) and an isolated match (0)
    comp = np.zeros((9, 9), bool)
    comp[:6, :6] = True
    comp[6, 7] = comp[7, 6] = True
    np.fill_diagonal(comp, False)
    assert clique_support(torch.as_tensor(comp)).tolist() == [5] * 6 + [1, 1, 0]
    assert clique_support(torch.zeros(0, 0, dtype=torch.bool)).numel() == 0


def test_rigid_set_with_random_outliers():
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.5, 0.5, (300, 3))
    tgt = src @ _rotation(np.array([1.0, 2.0, 0.5]), 1.0).T + np.array([0.2, 0.0, -0.1])
    wrong = rng.permutation(300)[:240]  # 80 % outliers
    tgt[wrong] = rng.uniform(-0.5, 0.5, (240, 3))
    inliers = set(range(300)) - set(wrong.tolist())
    strict = ConsistencyPruner({"relative_support": 0.4}, device=torch.device("cpu"), seed=0)
    kept_strict = set(strict.prune(_pair(src, tgt), _corr(src, tgt)).src_idx.tolist())
    assert len(kept_strict & inliers) >= 0.9 * len(inliers) and len(kept_strict - inliers) <= 0.05 * len(wrong)
    out = ConsistencyPruner({}, device=torch.device("cpu"), seed=0).prune(_pair(src, tgt), _corr(src, tgt))
    kept = set(out.src_idx.tolist())
    assert len(kept & inliers) >= 0.9 * len(inliers)
    assert len(kept - inliers) <= 0.2 * len(wrong)  # 4 in 5 outliers gone; the robust back-end handles the rest
    record = out.meta["prune"]
    assert record["in"] == 300 and record["kept"] == len(out)
    assert record["dropped"]["inconsistent"] == 300 - len(out)
    assert torch.all((out.confidence > 0) & (out.confidence <= 1))


def test_two_part_articulated_set_keeps_both_parts():
    rng = np.random.default_rng(1)
    arm_a = rng.uniform([-1.0, -0.1, -0.1], [0.0, 0.1, 0.1], (120, 3))
    arm_b = rng.uniform([0.0, -0.1, -0.1], [1.0, 0.1, 0.1], (120, 3))
    src = np.concatenate([arm_a, arm_b])
    # part b bends 60 degrees about the joint at the origin; part a stays
    tgt = np.concatenate([arm_a, arm_b @ _rotation(np.array([0.0, 0.0, 1.0]), math.pi / 3).T])
    wrong = rng.permutation(240)[:60]
    tgt[wrong] = rng.uniform(-1, 1, (60, 3))
    for options, max_wrong in (({}, 0.5 * len(wrong)), ({"relative_support": 0.4}, 3)):
        out = ConsistencyPruner(options, device=torch.device("cpu"), seed=0).prune(_pair(src, tgt), _corr(src, tgt))
        kept = set(out.src_idx.tolist())
        for part in (set(range(120)), set(range(120, 240))):
            inliers = part - set(wrong.tolist())
            assert len(kept & inliers) >= 0.85 * len(inliers), options
        assert len(kept & set(wrong.tolist())) <= max_wrong, options


def test_empty_and_single_match():
    src = np.random.default_rng(2).uniform(-1, 1, (50, 3))
    pair = _pair(src, src)
    pruner = ConsistencyPruner({}, device=torch.device("cpu"), seed=0)
    empty = pruner.prune(pair, Correspondences.empty(pair.src))
    assert len(empty) == 0 and empty.meta["prune"]["in"] == 0 and empty.meta["prune"]["kept"] == 0
    one = pruner.prune(pair, _corr(src[:1], src[:1]))
    assert len(one) == 0 and one.meta["prune"]["dropped"] == {"inconsistent": 1}


def test_non_finite_matches_are_dropped_and_counted():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.5, 0.5, (60, 3))
    tgt = src + 0.1
    tgt[0] = np.nan
    out = ConsistencyPruner({}, device=torch.device("cpu"), seed=0).prune(_pair(src, src + 0.1), _corr(src, tgt))
    assert out.meta["prune"]["dropped"]["non_finite"] == 1
    assert 0 not in out.src_idx.tolist() and len(out) >= 55


def test_pruner_is_unit_free():
    rng = np.random.default_rng(4)
    src = rng.uniform(-0.5, 0.5, (200, 3))
    tgt = src @ _rotation(np.array([0.0, 1.0, 1.0]), 0.5).T
    tgt[rng.permutation(200)[:120]] = rng.uniform(-0.5, 0.5, (120, 3))
    pruner = ConsistencyPruner({}, device=torch.device("cpu"), seed=0)
    metres = pruner.prune(_pair(src, tgt), _corr(src, tgt))
    millimetres = pruner.prune(_pair(src * 1000, tgt * 1000), _corr(src * 1000, tgt * 1000))
    assert metres.src_idx.tolist() == millimetres.src_idx.tolist()
    assert cloud_extent(torch.as_tensor(src * 1000)) == pytest.approx(1000 * cloud_extent(torch.as_tensor(src)))


def test_none_pruner_and_registry():
    assert {"none", "consistency"} <= set(available(PRUNER_GROUP))
    src = np.random.default_rng(5).uniform(-1, 1, (10, 3))
    out = build_pruner("none").prune(_pair(src, src), _corr(src, src + 5))
    assert len(out) == 10 and out.meta["prune"] == {"pruner": "none", "in": 10, "kept": 10, "dropped": {}}
    assert isinstance(build_pruner("none"), NoPruner)
    with pytest.raises(InputError, match="unknown pruner"):
        build_pruner("nope")
    with pytest.raises(InputError, match="unknown option"):
        build_pruner("consistency", {"radiuss": 1.0})
    with pytest.raises(InputError, match="null_quantile"):
        build_pruner("consistency", {"null_quantile": 1.5})


def test_run_records_the_pruning_in_report_and_metrics(tmp_path):
    import json

    from nonrigid.cli import main
    from tests.helpers import make_pair_npz

    pair = make_pair_npz(tmp_path / "pair.npz", n=400)
    fast = ["--set", "backend.max_iters=3", "--set", "matcher.max_matches=120", "--no-preview", "--quiet"]
    assert main(["run", "--pair", str(pair), "--matcher", "gt", "--out", str(tmp_path / "a")] + fast) == 0
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    prune = report["diagnostics"]["prune"]
    assert prune["pruner"] == "consistency" and prune["in"] == 120 and prune["kept"] == 120  # exact matches
    assert report["config"]["pruner"] == {"name": "consistency"} and "prune" in report["timings_s"]
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert metrics["pruned"]["num_correspondences"] == 120 and metrics["pruned"]["IR"] == 100.0
    assert main(["run", "--pair", str(pair), "--matcher", "gt", "--pruner", "none", "--out", str(tmp_path / "b")]
                + fast) == 0
    assert json.loads((tmp_path / "b" / "report.json").read_text())["diagnostics"]["prune"]["pruner"] == "none"
    # without a matcher there is nothing to prune: no prune stage, no record
    assert main(["run", "--pair", str(pair), "--matcher", "none", "--out", str(tmp_path / "c"),
                 "--set", "backend.max_iters=3", "--no-preview", "--quiet"]) == 0
    report = json.loads((tmp_path / "c" / "report.json").read_text())
    assert "prune" not in report["diagnostics"] and "prune" not in report["timings_s"]
    assert main(["run", "--pair", str(pair), "--pruner", "nope", "--out", str(tmp_path / "d")] + fast) == 2
