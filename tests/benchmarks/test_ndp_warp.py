"""``bench --only ndp_warp``: both warp paths timed on the same points, with the same output."""

from __future__ import annotations

import benchmarks.ndp as ndp_bench


def test_ndp_warp_times_both_paths_and_they_agree(monkeypatch):
    monkeypatch.setattr(ndp_bench, "WARP_POINTS", 5000)
    out = ndp_bench.bench_ndp_warp({"backend": {"name": "ndp", "levels": 3, "warp_chunk": 1024}}, 2, None, True)
    assert out["points"] == 5000 and out["levels"] == 3 and out["no_grad_chunk"] == 1024
    assert len(out["seconds_all"]["no_grad"]) == len(out["seconds_all"]["layers"]) == 2
    assert out["no_grad_seconds"] == min(out["seconds_all"]["no_grad"]) > 0
    assert out["no_grad_over_layers"] == out["no_grad_seconds"] / out["layers_seconds"]
    assert out["max_abs_difference"] < 1e-5
