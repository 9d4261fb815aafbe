"""The results page reports no pair that chose a setting, and says which data chose each one."""

import json

from benchmarks.results import CACTUS_POSE_PAIRS, CACTUS_TUNING_POSES, render_page
from tests.helpers import REPO


def test_no_reported_cactus_pair_uses_a_pose_of_the_tuning_pair():
    assert CACTUS_TUNING_POSES == (5, 13)
    assert not {pose for pair in CACTUS_POSE_PAIRS for pose in pair} & set(CACTUS_TUNING_POSES)
    assert len(set(CACTUS_POSE_PAIRS)) == len(CACTUS_POSE_PAIRS)


def test_page_header_lists_which_data_chose_each_setting():
    results = json.loads((REPO / "docs" / "results.json").read_text())  # the committed page's data
    page = render_page(results)
    header = page.split("| setting | chosen on |", 1)[1].split("\n\n", 1)[0]
    for setting in ("Diff-PCR start", "w_cd", "pruner", "reference_consecutive"):
        assert setting in header
    assert "validation" in header and "tuning pair" in header
    assert "Nothing was tuned" not in page


def test_a_failed_pipeline_row_counts_as_the_identity_like_eval():
    from benchmarks.results import _summary_of

    ok = {"status": "ok", "EPE": 0.01, "AccS": 90.0, "AccR": 95.0, "Outlier": 1.0, "vis": None, "occ": None}
    failed = {"status": "error", "error": "boom",
              "identity_metrics": {"EPE": 0.2, "AccS": 0.0, "AccR": 10.0, "Outlier": 100.0, "vis": None, "occ": None}}
    summary = _summary_of([ok, failed])
    assert summary["EPE"] == 0.5 * (0.01 + 0.2) and summary["AccR"] == 0.5 * (95.0 + 10.0)
    assert summary["successful_only"]["EPE"] == 0.01
    assert (summary["pairs"], summary["failed"], summary["failed_as_identity"]) == (1, 1, 1)
    assert _summary_of([ok])["EPE"] == 0.01 and "successful_only" not in _summary_of([ok])
