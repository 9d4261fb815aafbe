"""The matcher timing benchmark (``bench --only matcher``): its pair and its timing fields."""

import pytest

from tests.helpers import sphere_clouds, tiny_model



def test_time_model_reports_every_field_and_the_ratio():
    from benchmarks.matcher import time_model

    src, tgt = sphere_clouds()
    out = time_model(tiny_model(), src, tgt, repeats=1, steps=2)
    for key in ("preprocess_s", "backbone_forward_s", "reverse_step_s", "num_superpoints_src", "num_superpoints_tgt"):
        assert out[key] > 0
    assert out["ratio"] == pytest.approx(out["reverse_step_s"] / out["backbone_forward_s"])
    assert len(out["reverse_step_all_s"]) == 1 and out["steps_timed"] == 2


def test_bench_pair_is_4dmatch_size_at_the_paper_coarse_grid(testdata_or_none):
    from benchmarks.matcher import bench_pair
    from diffpcr.config import presets
    from diffpcr.preprocess import grid_subsample, level_grid_sizes

    src, tgt, label = bench_pair(testdata_or_none)
    coarse = level_grid_sizes(presets()["paper"].backbone)[2]
    counts = [grid_subsample(x, coarse).points.shape[0] for x in (src, tgt)]
    assert all(1500 <= c <= 2600 for c in counts), (counts, label)
    assert src.shape[0] > 15000 and tgt.shape[0] > 15000


@pytest.fixture
def testdata_or_none():
    from tests.conftest import TESTDATA

    return TESTDATA if TESTDATA.is_dir() else None


def test_procedural_bench_pair_is_4dmatch_size():
    from benchmarks.matcher import procedural_pair
    from diffpcr.preprocess import grid_subsample

    src, tgt = procedural_pair()
    counts = [grid_subsample(x, 0.04).points.shape[0] for x in (src, tgt)]
    assert all(1500 <= c <= 2600 for c in counts), counts
