"""The contamination benchmark's pure parts: the contaminated sets, the summary with the oracle pruner, the checks."""

import torch

from benchmarks.contamination import (FRACTIONS, KINDS, METHODS, NUM_MATCHES, ORACLE, SHIFT, check_criteria,
                                      contaminate, render, summarize)
from nonrigid.pruners import cloud_extent
from nonrigid.types import Correspondences, PointCloudPair


CELL = 0.02
"""Target grid spacing: snapping a shifted target moves it by at most half a cell diagonal."""


def _grid(step: float) -> torch.Tensor:
    axis = torch.arange(0.0, 1.0 + 1e-9, step, dtype=torch.float64)
    return torch.cartesian_prod(axis, axis, axis).float()


def _pair_and_matches(num: int = 200):
    src = _grid(0.1)
    tgt = _grid(CELL)
    gen = torch.Generator().manual_seed(3)
    src_idx = torch.randperm(src.shape[0], generator=gen)[:num]
    tgt_idx = torch.cdist(src[src_idx], tgt).argmin(dim=1)  # the identity deformation's true targets
    corr = Correspondences(src_idx, tgt_idx, src[src_idx], tgt[tgt_idx], torch.full((num,), 0.5), {"matcher": "gt"})
    return PointCloudPair(src, tgt, name="grid"), corr


def test_uniform_contamination_replaces_exactly_round_f_k_targets_by_target_points():
    pair, corr = _pair_and_matches()
    out, wrong = contaminate(pair, corr, 0.8, "uniform", torch.Generator().manual_seed(0))
    assert int(wrong.sum()) == round(0.8 * len(corr))
    assert torch.equal(out.tgt_idx[~wrong], corr.tgt_idx[~wrong])
    assert torch.equal(out.tgt_points, pair.tgt[out.tgt_idx])
    assert torch.equal(out.src_points, corr.src_points)
    assert torch.all(out.confidence == 1)


def test_structured_contamination_shifts_one_source_region_by_one_vector():
    pair, corr = _pair_and_matches()
    count = round(0.5 * len(corr))
    out, wrong = contaminate(pair, corr, 0.5, "structured", torch.Generator().manual_seed(1))
    assert int(wrong.sum()) == count
    assert torch.equal(out.tgt_idx[~wrong], corr.tgt_idx[~wrong])
    # one region: some wrong match has every wrong source within a radius no right source is inside
    src = corr.src_points
    region = any(
        (src[wrong] - src[i]).norm(dim=1).max() <= (src[~wrong] - src[i]).norm(dim=1).min()
        for i in torch.nonzero(wrong).flatten().tolist())
    assert region
    # one vector: where the shifted target stayed inside the target cube, the moves agree to the snapping error
    # (half a cell diagonal each) and their length is SHIFT x the source's extent
    moves = out.tgt_points[wrong] - corr.tgt_points[wrong]
    shifted = corr.tgt_points[wrong] + moves.median(dim=0).values
    inside = ((shifted > 2 * CELL) & (shifted < 1 - 2 * CELL)).all(dim=1)
    assert inside.sum() >= 10
    half_diagonal = 0.5 * CELL * 3**0.5
    spread = (moves[inside] - moves[inside].median(dim=0).values).norm(dim=1).max()
    assert spread <= 2 * half_diagonal + 1e-6
    length = moves[inside].mean(dim=0).norm()
    assert abs(float(length) - SHIFT * float(cloud_extent(pair.src))) <= half_diagonal
    assert torch.equal(out.tgt_points, pair.tgt[out.tgt_idx])


def test_no_contamination_at_f_zero_and_a_clear_error_for_an_unknown_kind():
    pair, corr = _pair_and_matches()
    out, wrong = contaminate(pair, corr, 0.0, "structured", torch.Generator().manual_seed(0))
    assert out is corr and not wrong.any()
    try:
        contaminate(pair, corr, 0.5, "sideways", torch.Generator().manual_seed(0))
    except ValueError as err:
        assert "sideways" in str(err)
    else:
        raise AssertionError("an unknown kind must raise")


def _rows(default_epe: dict, oracle_epe: dict, chamfer: float = 0.02) -> list:
    """One pair's rows: ``default_epe`` / ``oracle_epe`` by (kind, fraction); the other methods at 2 x default."""
    rows = [{"method": "chamfer", "kind": "none", "fraction": 0.0, "EPE": chamfer, "AccR": 90.0}]
    cells = [("clean", 0.0)] + [(kind, f) for kind in KINDS for f in FRACTIONS[1:]]
    for kind, fraction in cells:
        epe = default_epe.get((kind, fraction), 0.001)
        for method in METHODS:
            rows.append({"method": method, "kind": kind, "fraction": fraction, "AccR": 80.0, "kept": 100,
                         "fallback": None, "EPE": epe if method == "default" else 2 * epe})
        if fraction > 0:
            rows.append({"method": ORACLE, "kind": kind, "fraction": fraction, "AccR": 99.0, "kept": None,
                         "fallback": None, "EPE": oracle_epe.get((kind, fraction), 0.0005)})
    return rows


def test_summary_and_checks_carry_the_oracle_pruner_beside_the_default():
    rows = _rows({("structured", 0.8): 0.018}, {("structured", 0.8): 0.0102})
    summary = summarize(rows)
    assert summary["chamfer"]["EPE"] == 0.02
    assert summary["structured"]["0.8"][ORACLE]["EPE"] == 0.0102
    assert summary["structured"]["0"][ORACLE]["pairs"] == 0 and summary["structured"]["0"][ORACLE]["EPE"] is None
    checks = {c["check"]: c for c in check_criteria(summary)}
    half = checks["structured f=0.8: default EPE <= max(chamfer/2, 1.5 x its f=0 EPE)"]
    assert not half["ok"] and abs(half["limit"] - 0.01) < 1e-12 and half["oracle"] == 0.0102
    assert checks["f=0: default EPE <= 1.5 x LNDP"]["oracle"] is None
    assert checks["uniform f=0.8: default EPE <= chamfer-only"]["ok"]
    assert all(c["ok"] for name, c in checks.items() if "structured f=0.8" not in name or "chamfer/2" not in name)
    results = {"command": "nonrigid bench --only contamination", "date": "today", "machine": "cpu",
               "sets": {"toy": {"summary": summary, "info": {"split": "test", "root": "x"}, "pair_names": ["p"],
                                "checks": check_criteria(summary)}}}
    page = render(results)
    assert "| oracle pruner EPE |" in page
    assert "| structured | 0.8 | 18.0 | 80.0 | 100 | 0 | 10.2 | 99.0 | 36.0 |" in page
    assert "**FAIL**: structured f=0.8: default EPE <= max(chamfer/2, 1.5 x its f=0 EPE) (18.0 mm vs 10.0 mm; " \
           "oracle pruner 10.2 mm)" in page
    assert "| clean | 0 | 1.0 | 80.0 | 100 | 0 | – | – | 2.0 |" in page


def test_the_benchmark_keeps_its_match_count():
    assert NUM_MATCHES == 300
