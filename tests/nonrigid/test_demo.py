"""The README's main job: ``nonrigid demo`` with the defaults (diffpcr with the shipped weights + ndp)."""

import json
import re
from importlib.util import find_spec

import pytest

from nonrigid.fsutil import file_sha256
from tests.helpers import run_cli


def _card_sha256(card_text: str) -> str:
    found = re.search(r"sha256 `([0-9a-f]{64})`", card_text)
    assert found, "the model card names no sha256 of the shipped file"
    return found.group(1)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    if find_spec("diffpcr") is None:
        pytest.skip("the diffpcr plugin is not installed")
    from diffpcr.matcher import SHIPPED_WEIGHTS

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip("no shipped weights in this checkout")
    out = tmp_path_factory.mktemp("demo") / "demo"
    code, stdout, stderr = run_cli("demo", "--out", out, "--no-preview")
    assert code == 0, stderr
    return {"out": out, "stdout": stdout, "weights": SHIPPED_WEIGHTS}


def test_demo_loads_the_shipped_weights_named_by_the_model_card(demo_run):
    """Re-initialised or swapped weights fail here: the file used must be the one the model card describes."""
    report = json.loads((demo_run["out"] / "report.json").read_text())
    assert report["config"]["matcher"]["name"] == "diffpcr"
    matcher = report["diagnostics"]["matcher"]
    card = (demo_run["weights"].parent / "diffpcr_small.md").read_text()
    assert matcher["weights_sha256"] == file_sha256(demo_run["weights"]) == _card_sha256(card)


def test_demo_trusts_its_correspondences_and_chooses_between_the_fits(demo_run):
    """The back-end fitted with the matches (an untrained matcher's matches fall back before any choice) and
    then chose between that fit and chamfer-only by the rule of ndp/select.py, recording both fits' signals; where
    the rule's agreement test decided, the held-out test (``selection.holdout``) had the last word."""
    from ndp.config import preset
    from ndp.select import holdout_is_void, prefer_chamfer

    backend = json.loads((demo_run["out"] / "report.json").read_text())["diagnostics"]["backend"]
    selection = backend["selection"]
    config = preset("robust")
    assert selection["matched_fit"]["landmarks_trusted"] >= config.min_trusted_landmarks
    signals = selection["signals"]
    chose_chamfer = prefer_chamfer(signals["matched"], signals["chamfer"], selection["chamfer_ratio"],
                                   selection["distortion_ratio"], selection["agreement_ratio"])
    holdout = selection.get("holdout")
    if holdout is not None:  # asked only where the rule kept the matched fit on the agreement test
        assert not chose_chamfer
        chose_chamfer = holdout["prefers_chamfer"]
        if not chose_chamfer and holdout_is_void(holdout, config.min_trusted_landmarks):
            # the held-out test showed nothing: chamfer-only is kept when it is not clearly more distorted
            chose_chamfer = signals["chamfer"]["distortion"] <= (
                config.select_void_distortion_ratio * signals["matched"]["distortion"])
            assert holdout.get("void", False) == chose_chamfer
    assert selection["chosen"] == ("chamfer" if chose_chamfer else "matched")
    if chose_chamfer:
        assert backend["fallback"].startswith("chamfer: the chamfer-only fit explains the surfaces better")
        assert backend["preset"] == "reference_consecutive" and backend["config"]["loss"] == "chamfer"
    else:
        assert backend["fallback"] is None


def test_demo_improves_the_pair_and_prints_how_it_compares_with_matcher_none(demo_run):
    stdout = demo_run["stdout"]
    line = [ln for ln in stdout.splitlines() if ln.startswith("demo:")][-1]
    assert "(diffpcr + ndp" in line, line
    before, after = (float(x) for x in re.search(r"EPE ([0-9.]+) mm before -> ([0-9.]+) mm after", line).groups())
    metrics = json.loads((demo_run["out"] / "metrics.json").read_text())
    assert abs(metrics["EPE"] * 1000 - after) < 0.1
    assert after < 0.5 * before, line
    compare = [ln for ln in stdout.splitlines() if ln.startswith("compare:")]
    assert len(compare) == 1, stdout
    fallback = json.loads((demo_run["out"] / "report.json").read_text())["diagnostics"]["backend"]["fallback"]
    if fallback:  # the chamfer-only fit was kept: it is exactly what --matcher none gives, and the line says why
        found = re.search(r"--matcher none on the same pair gives EPE ([0-9.]+) mm; diffpcr: ([0-9.]+) mm \(the "
                          r"matches changed nothing; the back-end kept its chamfer-only fit, (.+)\)$", compare[0])
        assert found and fallback.endswith(found.group(3)), compare[0]
        assert float(found.group(1)) == float(found.group(2)) == pytest.approx(after, abs=0.05)
        return
    found = re.search(r"--matcher none on the same pair gives EPE ([0-9.]+) mm; diffpcr: ([0-9.]+) mm \(the matches "
                      r"made it ([0-9.]+)x (worse|better)\)", compare[0])
    assert found, compare[0]
    baseline, epe, ratio, word = float(found.group(1)), float(found.group(2)), float(found.group(3)), found.group(4)
    assert epe == pytest.approx(after, abs=0.05)
    assert ratio == pytest.approx(max(epe, baseline) / min(epe, baseline), rel=0.01)
    assert (word == "worse") == (epe > baseline)
