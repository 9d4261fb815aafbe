"""The results page (``nonrigid bench --results``): tables and raw rows on a tiny checkpoint and two synthetic
pairs, the 4DMatch-F selection of the test split, a rerun from the cache that computes nothing, skip notes for
missing data, the matcher rows against the matcher plugins, and the claims computed from the numbers."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import torch

from diffpcr.model import save_checkpoint
from benchmarks.results import (CACTUS_POSE_PAIRS, GRID_OFFSETS, REFERENCE_STEPS, SECTIONS, SUPPORTED,
                                cactus_pose_pairs, check_claims, matcher_settings, paired_difference,
                                pipeline_row_specs, render_page, selection_record)
from nonrigid.cli import main
from nonrigid.errors import InputError
from nonrigid.io import load_4dmatch_npz
from nonrigid.registry import build_matcher
from nonrigid.pipeline import correspondence_metrics
from tests.helpers import make_pair_npz, tiny_config, tiny_model

# NDP shrunk to one level and two iterations: the page's plumbing is under test here, not NDP.
TINY_NDP = ["--set", "backend.levels=1", "--set", "backend.max_iters=2"]


def offscreen_rendering() -> tuple[bool, str]:
    """Whether VTK can render off screen on this machine (decided once, before and apart from the page's code):
    (True, the render window class) or (False, why not)."""
    from nonrigid.viz import check_offscreen_rendering

    try:
        return True, check_offscreen_rendering()
    except RuntimeError as exc:
        return False, str(exc)


def assert_png_with_content(path: Path, size: tuple[int, int] | None = None) -> None:
    """``path`` is a readable PNG image (of ``size`` = (width, height) when given) that is not one flat colour."""
    from PIL import Image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG"
        if size is not None:
            assert image.size == size, (image.size, size)
        pixels = np.asarray(image.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) > 10, f"{path} is blank"


@pytest.fixture(scope="module", autouse=True)
def light_plugins():
    """Keep the CPU cost small: one torch thread and a short CPD fit in the CPD row. The sampling-steps figure is
    the real one (benchmarks.figures.render_sampling_steps), wrapped to count its calls (the list yielded)."""
    import benchmarks.figures as figures
    import benchmarks.results as results_module

    real_specs = results_module.pipeline_row_specs
    real_render = figures.render_sampling_steps
    calls = []

    def short_cpd(*args, **kwargs):
        specs = real_specs(*args, **kwargs)
        return [dataclasses.replace(s, backend={**s.backend, "max_iterations": 5, "rigid_iterations": 5})
                if s.backend["name"] == "cpd" else s for s in specs]

    def counted_render(model, pair, out, **kwargs):
        calls.append(pair.name)
        return real_render(model, pair, out, **kwargs)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(results_module, "pipeline_row_specs", short_cpd)
        mp.setattr(figures, "render_sampling_steps", counted_render)
        yield calls
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    weights = save_checkpoint(root / "tiny.pt", tiny_model())
    ablation = save_checkpoint(root / "tiny_no_t.pt", tiny_model(tiny_config(denoiser={"use_timestep": False})))
    data = root / "s4dm"
    # a near-rigid pair that sorts first (4DMatch-F must drop it), two deforming pairs, one more kept pair beyond
    # --pairs 2, and a training pair that must never be used
    make_pair_npz(data / "test" / "a_rigid" / "cam1_0000_cam2_0001.npz", n=400, seed=9, amplitude=0.0)
    for i in range(3):
        make_pair_npz(data / "test" / f"shape{i}" / f"cam1_{i:04d}_cam2_{i + 1:04d}.npz", n=400, seed=i)
    make_pair_npz(data / "train" / "a_train" / "cam1_0000_cam2_0001.npz", n=400, seed=5)
    return {"root": root, "weights": weights, "ablation": ablation, "data": data}


def page_args(inputs, out: Path, cache: Path, *extra) -> list[str]:
    root = inputs["root"]
    return ["bench", "--results", "--weights", str(inputs["weights"]), "--ablation-weights", str(inputs["ablation"]),
            "--data-4dmatch", str(inputs["data"]), "--data-4dlomatch", str(root / "missing"), "--pairs", "2",
            "--steps-list", "1,2", "--cactus-pairs", "1", "--testdata", str(root / "no_testdata"), *TINY_NDP,
            "--out", str(out), "--cache", str(cache), "--quiet", *extra]


@pytest.fixture(scope="module")
def page(inputs):
    out, cache = inputs["root"] / "docs", inputs["root"] / "cache"
    assert main(page_args(inputs, out, cache)) == 0
    return {"out": out, "cache": cache, "results": json.loads((out / "results.json").read_text()),
            "text": (out / "RESULTS.md").read_text()}


def test_page_has_the_tables_the_commands_and_the_skip_notes(page, inputs):
    text = page["text"]
    for needle in ("# Results", "### Matcher", "### Pipeline", "| oneshot (0 steps) |", "| diffpcr S=1 |",
                   "| diffpcr S=2 |", f"| diffpcr S={REFERENCE_STEPS}, backbone init |",
                   f"| diffpcr S={REFERENCE_STEPS}, η=1 |", "no timestep conditioning", "| none + NDP (chamfer) |",
                   "| gt + NDP (upper bound) |", "CPD", "EPE (m)", "IR (%)", "s / pair", "## Claims checked",
                   "<!-- paper numbers: see README -->", "nonrigid bench --results", "sha256"):
        assert needle in text, needle
    # missing inputs: a note with the reason, not a crash
    assert "Skipped: --data-4dlomatch" in text and "no such folder" in text
    assert "Skipped: cactus meshes not found" in text and "Skipped: moose depth pair not found" in text
    sections = page["results"]["sections"]
    assert sections["4dlomatch"]["status"] == "skipped"
    assert sections["cactus"]["status"] == "skipped" and sections["moose"]["status"] == "skipped"
    # the command on the page regenerates it: same inputs, NDP overrides included
    command = page["results"]["command"]
    assert f"--data-4dmatch {inputs['data']}" in command and "--set backend.levels=1" in command
    assert "--steps-list 1,2" in command and "--pairs 2" in command
    assert sections["4dmatch"]["command"] in text


def test_the_test_split_is_4dmatch_f_filtered_then_cut(page):
    section = page["results"]["sections"]["4dmatch"]
    assert section["status"] == "ok"
    assert section["pairs"] == ["shape0/cam1_0000_cam2_0001.npz", "shape1/cam1_0001_cam2_0002.npz"]
    info = section["selection"]
    assert info["split"] == "test" and info["dropped"] == 1 and info["examined"] == 3 and info["available"] == 4


def test_shifted_grids_row_matches_more_and_keeps_the_old_rows_keys(page):
    """The matcher table's grid-offsets row: the plugins' path with 4 copies (at least the matches of one grid from
    the same start; the tiny model of this page may find none, test_matcher.py checks that copies add matches),
    timed as a whole; a setting with one grid keys its cached rows as before the field existed."""
    import dataclasses

    from benchmarks.results import GRID_OFFSETS, MatcherSetting, _setting_id

    matcher = page["results"]["sections"]["4dmatch"]["matcher"]
    key = f"diffpcr_s20_backbone_offsets{GRID_OFFSETS}"
    assert key in matcher["order"] and GRID_OFFSETS == 4
    many, one = matcher["summary"][key], matcher["summary"]["diffpcr_s20_backbone"]
    assert many["num_correspondences"] >= one["num_correspondences"] and many["seconds"] > 0
    rows = [r for r in matcher["rows"] if r["setting"] == key]
    assert rows and all(r["encode_s"] is None and r["seconds"] > 0 for r in rows)
    plain = MatcherSetting("diffpcr_s20", "diffpcr S=20", 20)
    assert _setting_id(plain) == {k: v for k, v in dataclasses.asdict(plain).items()
                                  if k not in ("grid_offsets", "grid_support")}
    assert _setting_id(dataclasses.replace(plain, grid_offsets=4))["grid_offsets"] == 4
    assert _setting_id(dataclasses.replace(plain, grid_offsets=4, grid_support=0.5))["grid_support"] == 0.5


def test_pipeline_labels_name_the_plugins_default_grid_offsets(monkeypatch):
    """The learned pipeline rows match with the plugins' defaults, so their labels say how many grids that is."""
    import diffpcr.matcher as plugin

    labels = {s.key: s.label for s in pipeline_row_specs(Path("w.pt"), {}, diffpcr_init="backbone")}
    g = plugin.MatcherOptions().grid_offsets
    assert labels["oneshot+ndp"] == f"oneshot ({g} grid offsets) + NDP"
    assert labels["diffpcr+ndp"] == f"diffpcr (S={REFERENCE_STEPS}, backbone init, {g} grid offsets) + NDP"
    monkeypatch.setattr(plugin, "MatcherOptions", dataclasses.make_dataclass(
        "MatcherOptions", [("grid_offsets", int, 1)]))
    labels = {s.key: s.label for s in pipeline_row_specs(Path("w.pt"), {})}
    assert labels["oneshot+ndp"] == "oneshot + NDP" and labels["diffpcr+ndp"] == f"diffpcr (S={REFERENCE_STEPS}) + NDP"


def test_every_setting_has_a_row_per_pair_with_finite_metrics(page):
    matcher = page["results"]["sections"]["4dmatch"]["matcher"]
    keys = [s.key for s in matcher_settings([1, 2])]
    assert matcher["order"] == keys
    assert {r["setting"] for r in matcher["rows"]} == set(keys)
    assert len(matcher["rows"]) == 2 * len(keys)
    for key in keys:
        summary = matcher["summary"][key]
        assert summary["pairs"] == 2 and summary["failed"] == 0, (key, summary)
        assert math.isfinite(summary["IR"]) and math.isfinite(summary["NFMR"]) and summary["seconds"] > 0
    pipeline = page["results"]["sections"]["4dmatch"]["pipeline"]
    for key in ("none+ndp", "oneshot+ndp", "diffpcr+ndp", "gt+ndp"):
        summary = pipeline["summary"][key]
        assert summary["pairs"] == 2, (key, summary)
        for subset in (summary, summary["vis"], summary["occ"]):
            assert all(math.isfinite(subset[k]) for k in ("EPE", "AccS", "AccR", "Outlier"))
    assert pipeline["summary"]["none+ndp"]["IR"] is None  # no correspondences, no IR
    assert pipeline["summary"]["gt+ndp"]["IR"] == pytest.approx(100.0)
    # CPD (nonrigid.cpd, numpy only) runs wherever the package does: its row is measured, never "not available"
    cpd = pipeline["summary"]["cpd"]
    assert "unavailable" not in cpd, cpd
    assert cpd["pairs"] == 2 and cpd["failed"] == 0, cpd
    for subset in (cpd, cpd["vis"], cpd["occ"]):
        assert all(math.isfinite(subset[k]) for k in ("EPE", "AccS", "AccR", "Outlier")), cpd
    assert cpd["seconds"] > 0
    line = next(ln for ln in page["text"].splitlines() if ln.startswith(f"| {pipeline['labels']['cpd']} |"))
    assert "not available" not in line and line.endswith("| 2 |"), line


def test_pipeline_rows_record_which_fit_the_back_end_kept(page):
    """Every NDP row with correspondences says which fit was kept and on what signals; rows without any say none."""
    for row in page["results"]["sections"]["4dmatch"]["pipeline"]["rows"]:
        record = row.get("selection")
        if row["setting"] in ("none+ndp", "cpd"):
            assert record is None, row
            continue
        assert record["chosen"] in ("matched", "chamfer", "refit", "fallback"), row
        if record["chosen"] in ("chamfer", "fallback"):
            assert row["fallback"].startswith("chamfer"), row
        else:
            assert row["fallback"] is None, row
        if record["chosen"] != "fallback":
            assert set(record) >= {"matched", "chamfer"}
            assert all(record[f]["distortion"] >= 0 and record[f]["chamfer"] >= 0 for f in ("matched", "chamfer"))


def test_selection_record_reads_the_back_end_diagnostics():
    assert selection_record({}) is None  # no correspondences: no choice
    assert selection_record({"fallback": "chamfer: only 3 landmarks"}) == {"chosen": "fallback"}
    signals = {"matched": {"chamfer": 0.1, "distortion": 0.03, "agreement": 0.09, "points": 5},
               "chamfer": {"chamfer": 0.02, "distortion": 0.16, "agreement": 0.07, "points": 5}}
    holdout = {"held_out": 114, "half_carries": 4, "chamfer_carries": 7, "radius": 0.04}
    record = selection_record({"selection": {"chosen": "matched", "signals": signals, "holdout": holdout}})
    assert record == {"chosen": "matched",
                      "matched": {"chamfer": 0.1, "distortion": 0.03, "agreement": 0.09},
                      "chamfer": {"chamfer": 0.02, "distortion": 0.16, "agreement": 0.07},
                      "holdout": {"held_out": 114, "half_carries": 4, "chamfer_carries": 7, "void": None}}
    rescue = {"used": 60, "inliers": 58, "required": 30, "motion": True, "kept": True, "angle_deg": 148.8,
              "against_identity": {"prefers_identity": False, "signals": {}}}
    record = selection_record({"selection": {"chosen": "matched", "signals": signals}, "rigid_rescue": rescue})
    assert record["rigid_rescue"] == {"used": 60, "inliers": 58, "motion": True, "kept": True, "angle_deg": 148.8,
                                      "identity_kept": False}


def test_matcher_rows_are_what_the_matcher_plugins_return(page, inputs):
    """Encoding once and sampling per setting must give the plugins' correspondences (same seed rule)."""
    rows = page["results"]["sections"]["4dmatch"]["matcher"]["rows"]
    name = "shape1/cam1_0001_cam2_0002.npz"
    pair = load_4dmatch_npz(inputs["data"] / "test" / name, name=name)
    for plugin, options, setting in (("oneshot", {}, "oneshot"), ("diffpcr", {"steps": 2}, "diffpcr_s2"),
                                     ("diffpcr", {"steps": REFERENCE_STEPS, "eta": 1.0},
                                      f"diffpcr_s{REFERENCE_STEPS}_eta1")):
        corr = build_matcher(plugin, {"weights": str(inputs["weights"]), **options}, seed=0).match(pair)
        expected = correspondence_metrics(pair, corr)
        row = next(r for r in rows if r["pair"] == name and r["setting"] == setting)
        assert row["num_correspondences"] == expected["num_correspondences"], setting
        assert row["IR"] == pytest.approx(expected["IR"], abs=1e-9) and row["NFMR"] == pytest.approx(expected["NFMR"])


def test_rerun_with_the_same_cache_computes_nothing(page, inputs, monkeypatch, tmp_path, light_plugins):
    import benchmarks.results as results_module
    from nonrigid.pipeline import Pipeline

    def refuse(*args, **kwargs):
        raise AssertionError("a cached row was recomputed")

    monkeypatch.setattr(results_module, "_encode", refuse)
    monkeypatch.setattr(Pipeline, "run", refuse)
    out = page["out"]  # the figure is reused only where its picture still is
    renders = len(light_plugins)
    assert main(page_args(inputs, out, page["cache"])) == 0
    # a rendered figure is cached; one that could not be rendered is tried again
    assert len(light_plugins) == renders + (0 if offscreen_rendering()[0] else 1)
    again = json.loads((out / "results.json").read_text())
    assert again["cache"]["computed"] == 0 and again["cache"]["reused"] >= page["results"]["cache"]["computed"]
    first, second = page["results"]["sections"]["4dmatch"], again["sections"]["4dmatch"]
    assert first["matcher"]["summary"] == second["matcher"]["summary"]
    assert first["pipeline"]["summary"] == second["pipeline"]["summary"]


def test_sections_option_keeps_the_other_sections(page, inputs, monkeypatch, tmp_path):
    out = tmp_path / "docs"
    shutil.copytree(page["out"], out)
    assert main(page_args(inputs, out, page["cache"], "--sections", "4dlomatch")) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["sections"]["4dmatch"] == page["results"]["sections"]["4dmatch"]
    assert again["sections"]["4dlomatch"]["status"] == "skipped"
    assert "--sections 4dlomatch" in again["sections"]["4dlomatch"]["command"]
    assert again["command"] == page["results"]["command"]


def test_the_steps_plot_is_a_picture_of_the_eta_0_rows(page):
    """matplotlib (Agg, no display) is a dependency: the plot is always made."""
    fig = page["results"]["figures"]["steps"]
    assert fig["status"] == "ok", fig
    assert_png_with_content(page["out"] / "img" / "results_steps.png")
    assert f"![metric vs steps]({fig['file']})" in page["text"] and fig["file"] == "img/results_steps.png"
    # Gaussian start with oneshot at 0, and the backbone start, η = 0 both
    assert sorted(r["steps"] for r in fig["rows"] if r["dataset"] == "4dmatch") == [0, 1, 2, REFERENCE_STEPS]
    assert sorted(r["steps"] for r in fig["rows"] if r["dataset"] == "4dmatch, backbone init") == [1, 2, 20]
    assert {r["dataset"] for r in fig["rows"]} == {"4dmatch", "4dmatch, backbone init"}


def test_the_sampling_figure_is_rendered_where_vtk_can_render_and_explained_where_not(page, light_plugins):
    assert light_plugins[:1] == ["shape0/cam1_0000_cam2_0001.npz"]  # the first 4dmatch pair
    fig = page["results"]["figures"]["sampling_steps"]
    image = page["out"] / "img" / "results_sampling_steps.png"
    available, why = offscreen_rendering()
    if available:  # five panels of 480 x 320 (show = 0, 5, 10, 15, 20)
        assert fig["status"] == "ok", fig
        assert fig["file"] == "img/results_sampling_steps.png" and fig["pair"] == light_plugins[0]
        assert_png_with_content(image, size=(5 * 480, 320))
        assert f"![sampling steps]({fig['file']})" in page["text"]
        assert fig["stats"]["steps"] == [0, 5, 10, 15, 20] and len(fig["stats"]["IR"]) == 5
    else:
        assert fig["status"] == "skipped" and why in fig["reason"], fig
        assert f"Sampling-steps figure skipped: {fig['reason']}." in page["text"]
        assert not image.exists()


def test_without_off_screen_rendering_the_page_says_why(page, inputs, monkeypatch, tmp_path, light_plugins):
    """Whatever this machine can do: a VTK that cannot render gives a page that names the reason, no picture."""
    import benchmarks.figures as figures

    def cannot_render(timeout: float = 120.0) -> str:
        raise RuntimeError("off-screen rendering is unavailable (test: no OpenGL context)")

    monkeypatch.setattr(figures, "check_offscreen_rendering", cannot_render)
    out = tmp_path / "docs"  # no picture there yet: the figure is attempted again
    renders = len(light_plugins)
    assert main(page_args(inputs, out, page["cache"])) == 0
    assert len(light_plugins) == renders + 1
    results = json.loads((out / "results.json").read_text())
    fig = results["figures"]["sampling_steps"]
    assert fig == {"status": "skipped",
                   "reason": "not rendered (off-screen rendering is unavailable (test: no OpenGL context))"}
    assert f"Sampling-steps figure skipped: {fig['reason']}." in (out / "RESULTS.md").read_text()
    assert not (out / "img" / "results_sampling_steps.png").exists()
    assert results["figures"]["steps"]["status"] == "ok"  # the matplotlib plot does not need VTK


def test_bad_usage_exits_2(inputs, tmp_path, capsys, monkeypatch):
    base = ["bench", "--results", "--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c"), "--quiet"]
    assert main(base + ["--weights", str(tmp_path / "none.pt")]) == 2
    assert "weights file not found" in capsys.readouterr().err
    assert main(base + ["--weights", str(inputs["weights"]), "--sections", "4dmatch,mars"]) == 2
    assert "unknown section" in capsys.readouterr().err
    assert main(base + ["--weights", str(inputs["weights"]), "--set", "matcher.steps=3"]) == 2
    assert main(base + ["--weights", str(inputs["weights"]), "--steps-list", "0,2"]) == 2
    # without the plugin entry point: one clear line, exit 2
    real = metadata.entry_points

    def without_reports(**kwargs):
        return [] if kwargs.get("group") == "nonrigid.reports" else real(**kwargs)

    monkeypatch.setattr(metadata, "entry_points", without_reports)
    capsys.readouterr()
    assert main(base + ["--weights", str(inputs["weights"])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nonrigid.reports" in err[0]


def test_cactus_pose_pairs_are_fixed_and_valid():
    assert cactus_pose_pairs(1) == [(0, 4)]  # the tuning pair 5 -> 13 is not reported (test_honesty.py)
    pairs = cactus_pose_pairs(len(CACTUS_POSE_PAIRS))
    assert len(set(pairs)) == len(pairs) and all(0 <= a < 19 and 0 <= b < 19 and a != b for a, b in pairs)
    with pytest.raises(InputError):
        cactus_pose_pairs(len(CACTUS_POSE_PAIRS) + 1)


def _results_with(matcher: dict, pipeline: dict) -> dict:
    settings = [{"key": k, "label": k, "steps": 0, "init": "gaussian", "eta": 0.0, "ablation": False} for k in matcher]
    section = {"status": "ok", "title": "t", "command": "c", "selection": {}, "pairs": ["p"],
               "matcher": {"settings": settings, "order": list(matcher), "rows": [],
                           "summary": {k: {"IR": v[0], "NFMR": v[1], "pairs": 1} for k, v in matcher.items()}},
               "pipeline": {"order": list(pipeline), "labels": {k: k for k in pipeline}, "rows": [],
                            "summary": {k: {"EPE": v[0], "AccR": v[1], "pairs": 1} for k, v in pipeline.items()}}}
    return {"sections": {"4dmatch": section}}


def test_claims_follow_the_numbers():
    s = REFERENCE_STEPS
    results = _results_with({"oneshot": (50.0, 60.0), f"diffpcr_s{s}": (55.0, 58.0), "diffpcr_s50": (53.5, 58.0)},
                            {"none+ndp": (0.10, 50.0), "oneshot+ndp": (0.08, 60.0), "diffpcr+ndp": (0.07, 59.0),
                             "cpd": (0.20, 30.0)})
    claims = check_claims(results)
    assert f"diffpcr(S={s}) IR > oneshot IR on 4dmatch: yes (55.00 vs 50.00)" in claims
    assert f"diffpcr(S={s}) NFMR > oneshot NFMR on 4dmatch: no (58.00 vs 60.00)" in claims
    assert not any("S=50" in c for c in claims)  # no per-pair rows: no paired difference, so no claim
    assert not any("grid offsets" in c for c in claims)  # no shifted-grids rows: no claim about them
    g = GRID_OFFSETS
    shifted = _results_with({f"oneshot_offsets{g}": (46.0, 55.0), f"diffpcr_s{s}_backbone_offsets{g}": (45.0, 58.0)},
                            {})
    assert check_claims(shifted) == [
        f"diffpcr(S={s}, backbone init, {g} grid offsets) IR > oneshot ({g} grid offsets) IR on 4dmatch: no "
        "(45.00 vs 46.00)",
        f"diffpcr(S={s}, backbone init, {g} grid offsets) NFMR > oneshot ({g} grid offsets) NFMR on 4dmatch: yes "
        "(58.00 vs 55.00)"]
    k, q = SUPPORTED
    agreed = _results_with({f"oneshot_offsets{k}_support{q:g}": (60.0, 61.0),
                            f"diffpcr_s{s}_backbone_offsets{k}_support{q:g}": (62.0, 60.0)}, {})
    what = f"{k} grid offsets, support {q:g}"
    assert check_claims(agreed) == [
        f"diffpcr(S={s}, backbone init, {what}) IR > oneshot ({what}) IR on 4dmatch: yes (62.00 vs 60.00)",
        f"diffpcr(S={s}, backbone init, {what}) NFMR > oneshot ({what}) NFMR on 4dmatch: no (60.00 vs 61.00)"]
    # S=50 against S=20 on the same three pairs: IR lower by 1, 2 and 2.5 points (paired), NFMR 1 point higher
    rows = [{"setting": k, "pair": f"p{i}", "status": "ok", "IR": ir, "NFMR": nfmr}
            for i, (a, b) in enumerate(((55.0, 54.0), (50.0, 48.0), (60.0, 57.5)))
            for k, ir, nfmr in ((f"diffpcr_s{s}", a, 40.0), ("diffpcr_s50", b, 41.0))]
    results["sections"]["4dmatch"]["matcher"]["rows"] = rows
    claims = check_claims(results)
    assert f"diffpcr(S=50) IR not below S={s} by more than one standard error on 4dmatch: no " \
           "(difference -1.83 ±0.44 over 3 pairs)" in claims
    assert f"diffpcr(S=50) NFMR not below S={s} by more than one standard error on 4dmatch: yes " \
           "(difference +1.00 ±0.00 over 3 pairs)" in claims
    assert any(c.startswith("diffpcr+NDP EPE < none+ndp, oneshot+ndp, cpd on 4dmatch: yes") for c in claims)
    assert any(c.startswith("diffpcr+NDP AccR > none+ndp, oneshot+ndp, cpd on 4dmatch: no") for c in claims)
    # a missing number leaves its claim out instead of guessing
    del results["sections"]["4dmatch"]["pipeline"]["summary"]["diffpcr+ndp"]
    assert not any("NDP EPE" in c for c in check_claims(results))


def test_paired_difference_against_its_slow_twin():
    rng = np.random.default_rng(3)
    values = {k: rng.uniform(0, 100, 6) for k in ("a", "b")}
    rows = [{"setting": k, "pair": f"p{i}", "status": "ok", "IR": float(v[i])} for k, v in values.items()
            for i in range(6)]
    rows[0]["status"] = "error"  # a's first pair failed: that pair is left out of both
    rows.append({"setting": "b", "pair": "only-b", "status": "ok", "IR": 1.0})  # unpaired: left out
    mean, se, n = paired_difference({"rows": rows}, "a", "b", "IR")
    d = values["a"][1:] - values["b"][1:]
    assert n == 5
    assert mean == pytest.approx(d.mean(), abs=1e-12)
    assert se == pytest.approx(d.std(ddof=1) / np.sqrt(5), abs=1e-12)
    assert paired_difference({"rows": rows[:7]}, "a", "b", "IR") is None  # one paired row


def test_render_page_is_pure_and_says_when_nothing_ran():
    results = {"machine": {"date": "d", "cpu": "c", "cpu_count": 2, "torch_threads": 2, "device": "cpu",
                           "torch": torch.__version__},
               "weights": {"path": "w.pt", "sha256": "abc"}, "ablation_weights": None, "seed": 0,
               "command": "nonrigid bench --results", "sections": {}, "figures": {}, "claims": []}
    text = render_page(results)
    assert text.count("Skipped: not run.") == len(SECTIONS) and "No claim could be checked" in text
    assert "the timestep-conditioning row is not measured" in text


def test_the_template_section_renders_the_benchs_tables_pictures_and_checks():
    """The template section from a real ``bench --only template`` result (docs/refine_bench.json)."""
    bench = json.loads((Path(__file__).resolve().parents[2] / "docs" / "refine_bench.json").read_text())["template"]
    bench["shape_transfer"]["figures"] = {"ndp": "a.png", "ndp+refine": "b.png"}
    section = {"status": "ok", "title": "Template", "command": "nonrigid bench --results --sections template",
               "template": bench, "measured": {"first": "d", "cpus": ["c"], "torch_threads": [2]}}
    results = {"machine": {"date": "d", "cpu": "c", "cpu_count": 2, "torch_threads": 2, "device": "cpu",
                           "torch": torch.__version__},
               "weights": {"path": "w.pt", "sha256": "abc"}, "ablation_weights": None, "seed": 0,
               "command": "nonrigid bench --results", "sections": {"template": section}, "figures": {}}
    results["claims"] = check_claims(results)
    text = render_page(results)
    best = bench["cases"]["full"]["rows"]["ndp+landmarks+refine"]
    assert f"{best['surface_mean_m'] * 1e3:.3f} / {best['surface_max_m'] * 1e3:.2f}" in text
    assert "trimesh `nricp_amberg` from NDP + landmarks" in text and "![AlienSoldier → Ortiz" in text
    assert "(img/a.png)" in text and "(img/b.png)" in text
    assert all(any(c["check"] in claim for claim in results["claims"]) for c in bench["checks"])
    assert text.count("Skipped: not run.") == len(SECTIONS) - 1


def test_sections_measured_with_other_weights_are_named_in_a_warning():
    from benchmarks.results import _warnings

    weights = {"path": "w.pt", "sha256": "aaaaaaaaaaaa", "card": {}}
    sections = {"4dmatch": {"status": "ok", "weights_sha256": "bbbbbbbbbbbb"},
                "cactus": {"status": "ok", "weights_sha256": "aaaaaaaaaaaa"},
                "moose": {"status": "skipped", "weights_sha256": "bbbbbbbbbbbb"},
                "template": {"status": "ok", "weights_sha256": "bbbbbbbbbbbb"}}  # matcher none: no weights used
    lines = _warnings(weights, None, sections)
    assert len(lines) == 1 and "section(s) 4dmatch were measured with other weights" in lines[0]
    sections["4dmatch"]["weights_sha256"] = "aaaaaaaaaaaa"
    assert _warnings(weights, None, sections) == []


def test_standard_errors_over_pairs_and_their_cells():
    """± on the page: sample standard deviation / √n over the pairs with a value, none below two pairs."""
    from benchmarks.results import _cell, _standard_errors, _summary_of

    rows = [{"EPE": 0.01, "IR": 40.0}, {"EPE": 0.03, "IR": None}, {"EPE": 0.05, "IR": 60.0}]
    se = _standard_errors(rows)
    assert se["EPE"] == pytest.approx(0.02 / math.sqrt(3))  # stdev of 0.01, 0.03, 0.05 is 0.02
    assert se["IR"] == pytest.approx(math.sqrt(200.0) / math.sqrt(2))
    assert "NFMR" not in se and _standard_errors(rows[:1]) == {}
    summary = _summary_of([{"status": "ok", "setting": "a", **r} for r in rows])
    assert summary["se"] == se
    assert _cell(summary, "EPE", "m") == f"0.0300 ±{0.02 / math.sqrt(3):.4f}"
    assert _cell({"IR": 50.0}, "IR") == "50.00"


class _Shift:
    """A deformation that moves every point by one vector (``warp_points`` calls ``warp``)."""

    def __init__(self, vector):
        self.vector = torch.tensor(vector, dtype=torch.float32)

    def warp(self, points):
        return points + self.vector.to(points)


def test_reference_residuals_match_their_closed_form():
    from benchmarks.results import REFERENCE_RADIUS, reference_residuals
    from nonrigid.types import Correspondences

    gen = torch.Generator().manual_seed(0)
    src = torch.rand(9, 3, generator=gen)
    offsets = torch.tensor([0.0, 0.01, 0.02, 0.03, 0.039, 0.041, 0.1, 0.5, 1.0])  # along x, from the shifted source
    tgt = src + torch.tensor([0.2, 0.0, 0.0]) + offsets[:, None] * torch.tensor([1.0, 0.0, 0.0])
    corr = Correspondences(torch.arange(9), torch.arange(9), src, tgt, torch.ones(9))
    out = reference_residuals(_Shift([0.2, 0.0, 0.0]), corr)
    assert out["reference_count"] == 9
    assert out["reference_median"] == pytest.approx(0.039, abs=1e-6)  # the 5th of the 9 sorted offsets
    assert out["reference_within"] == pytest.approx(100.0 * 5 / 9)  # 0 .. 0.039 are below REFERENCE_RADIUS
    assert REFERENCE_RADIUS == 0.04
    identity = reference_residuals(_Shift([0.0, 0.0, 0.0]), corr)
    expected = (tgt - src).norm(dim=1).median().item()  # torch's median of an odd count is the middle value
    assert identity["reference_median"] == pytest.approx(expected, abs=1e-6) and identity["reference_within"] == 0.0


def test_defaults_digest_follows_the_ndp_config_defaults(monkeypatch):
    """A cached results-page or contamination row is keyed by this digest: a changed NDPConfig default (not only a
    preset) must re-key it."""
    import ndp.config
    from nonrigid.evaluation import defaults_digest as _defaults_digest

    before = _defaults_digest()
    assert _defaults_digest() == before
    original = ndp.config.NDPConfig.to_dict
    monkeypatch.setattr(ndp.config.NDPConfig, "to_dict", lambda self: {**original(self), "select_chamfer_ratio": 0.75})
    assert _defaults_digest() != before


def test_defaults_digest_follows_the_matcher_options(monkeypatch):
    """A changed default of the matcher plugins' options (e.g. ``grid_offsets``) re-keys cached pipeline rows too."""
    import dataclasses

    import diffpcr.matcher
    from nonrigid.evaluation import defaults_digest as _defaults_digest

    before = _defaults_digest()

    def digest_with(**defaults):
        fields = [(name, type(value), value) for name, value in defaults.items()]
        monkeypatch.setattr(diffpcr.matcher, "MatcherOptions", dataclasses.make_dataclass(
            "MatcherOptions", fields, bases=(diffpcr.matcher.MatcherOptions,)))
        digest = _defaults_digest()
        monkeypatch.undo()
        return digest

    assert digest_with(grid_offsets=diffpcr.matcher.MatcherOptions().grid_offsets + 4) != before
    # the support test's radius decides nothing while the test is off; a support on re-keys
    assert digest_with(grid_support_radius=2.0) == before
    assert digest_with(grid_support=0.45) != before
    assert _defaults_digest() == before
