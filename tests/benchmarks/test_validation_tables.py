"""benchmarks.validation_tables: the select table's rules and the default back-end's refit rows, on hand-made rows."""

from __future__ import annotations

import pytest

from benchmarks.validation_tables import markdown, rule_label, select_rules
from ndp.config import preset


def _fit(epe: float, chamfer: float, distortion: float, agreement: float) -> dict:
    return {"EPE": epe, "AccR": 100.0 * (1 - epe), "chamfer": chamfer, "distortion": distortion,
            "agreement": agreement}


def _rows() -> list:
    keep_matched = {"kind": "synthetic", "pair": "a", "matches": 50,
                    "matched": _fit(0.02, 0.010, 0.05, 0.9), "chamfer": _fit(0.30, 0.008, 0.20, 0.1)}
    keep_chamfer = {"kind": "cactus meshes", "pair": "b", "matches": 80,
                    "matched": _fit(0.04, 0.020, 0.10, 0.5), "chamfer": _fit(0.010, 0.004, 0.05, 0.5),
                    "default": {"EPE": 0.006, "AccR": 99.0, "chosen": "refit", "refit": {"kept": True}}}
    return [keep_matched, keep_chamfer]


def test_select_rules_apply_the_default_rule_and_the_refit_rows():
    robust = preset("robust")
    default = rule_label(robust.select_chamfer_ratio, robust.select_distortion_ratio, robust.select_agreement_ratio)
    table = select_rules(_rows())
    rule = table["rules"][default]
    assert rule["default"] and rule["chosen"] == ["matched", "chamfer"]
    assert rule["EPE"] == pytest.approx((0.02 + 0.010) / 2)
    # the back-end's own result replaces the rule's pick where it ran
    assert rule["with_refit"]["EPE"] == pytest.approx((0.02 + 0.006) / 2)
    assert rule["with_refit"]["refits_kept"] == 1 and rule["with_refit"]["refits_tried"] == 1
    assert table["means"]["oracle"]["EPE"] == pytest.approx((0.02 + 0.010) / 2)
    text = markdown("select", {"pairs": _rows(), **table})
    assert "| cactus meshes: b | 80 |" in text and "refit (6.0 mm) |" in text
    assert "refit kept on 1 of 1" in text


def test_select_rules_without_refit_rows_have_no_refit_line():
    rows = [{k: v for k, v in row.items() if k != "default"} for row in _rows()]
    table = select_rules(rows)
    assert all("with_refit" not in rule for rule in table["rules"].values())
    assert "refit kept" not in markdown("select", {"pairs": rows, **table})


def test_select_rules_report_the_held_out_agreement_rows():
    """A row where the agreement test decides carries the default back-end's result (held-out agreement): it
    replaces the rule's pick in ``with_holdout`` and the chosen column says so."""
    rows = _rows()
    rows.append({"kind": "synthetic", "pair": "c", "matches": 60, "matched": _fit(0.05, 0.030, 0.05, 0.4),
                 "chamfer": _fit(0.03, 0.010, 0.20, 0.3),
                 "holdout": {"EPE": 0.03, "AccR": 97.0, "chosen": "chamfer", "holdout": {"prefers_chamfer": True}}})
    robust = preset("robust")
    default = rule_label(robust.select_chamfer_ratio, robust.select_distortion_ratio, robust.select_agreement_ratio)
    table = select_rules(rows)
    rule = table["rules"][default]
    assert rule["chosen"] == ["matched", "chamfer", "matched"]
    assert rule["EPE"] == pytest.approx((0.02 + 0.010 + 0.05) / 3)
    assert rule["with_holdout"]["EPE"] == pytest.approx((0.02 + 0.010 + 0.03) / 3)
    assert rule["with_holdout"]["chamfer_kept"] == 1 and rule["with_holdout"]["tried"] == 1
    text = markdown("select", {"pairs": rows, **table})
    assert "| synthetic: c | 60 |" in text and "chamfer (held out) |" in text
    assert "chamfer-only kept on 1 of 1" in text
