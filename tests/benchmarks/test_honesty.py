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
