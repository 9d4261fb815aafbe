"""End to end on real data nobody on the project wrote (skipped without ../shared/testdata)."""

import json

import numpy as np
import pytest
import trimesh

from nonrigid.cli import main
from nonrigid.metrics import chamfer_l1


@pytest.mark.slow
def test_cactus_exact_matches_reach_lndp_precision_with_the_default_backend(testdata, tmp_path):
    """Exact matches through the default pruner + back-end reach LNDP precision (median over seeds <= 1.5 mm)."""
    epes = []
    for seed in (0, 1, 2):
        out = tmp_path / f"gt{seed}"
        code = main(["run", "--source", str(testdata / "cactus/cactus5.ply"), "--target",
                     str(testdata / "cactus/cactus13.ply"), "--matcher", "gt", "--out", str(out), "--quiet",
                     "--no-preview", "--seed", str(seed)])
        assert code == 0
        report = json.loads((out / "report.json").read_text())
        prune = report["diagnostics"]["prune"]
        assert prune["in"] == 2000 and prune["kept"] >= 0.99 * 2000  # exact matches pass
        assert report["diagnostics"]["backend"]["fallback"] is None
        assert report["diagnostics"]["backend"]["preset"] == "robust"
        epes.append(report["metrics"]["EPE"])
    assert sorted(epes)[1] <= 0.0015, epes


@pytest.mark.slow
def test_cactus_oracle_landmarks_below_5mm(testdata, tmp_path):
    out = tmp_path / "cactus_gt"
    code = main(["run", "--source", str(testdata / "cactus/cactus5.ply"), "--target",
                 str(testdata / "cactus/cactus13.ply"), "--matcher", "gt", "--out", str(out), "--quiet",
                 "--no-preview", "--set", "backend.preset=lndp"])  # LNDP: exact landmarks, no robust/chamfer terms
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["EPE"] < 0.005
    assert metrics["IR"] == pytest.approx(100.0)
    warped = trimesh.load(out / "warped_source.ply", process=False)
    src = trimesh.load(testdata / "cactus/cactus5.ply", process=False)
    np.testing.assert_array_equal(warped.faces, src.faces)
    truth = trimesh.load(testdata / "cactus/cactus13.ply", process=False).vertices
    epe = np.linalg.norm(warped.vertices - truth, axis=1).mean()
    assert epe == pytest.approx(metrics["EPE"], abs=1e-4)  # the exported mesh is the evaluated one


@pytest.mark.slow
def test_shape_transfer_alien_to_ortiz(testdata, tmp_path):
    out = tmp_path / "transfer"
    src_path, tgt_path = testdata / "ndp_shape_transfer/AlienSoldier.ply", testdata / "ndp_shape_transfer/Ortiz.ply"
    # chamfer-only NDP: the shipped matcher's matches between two different characters are consistent but
    # wrong, and the default robust back-end follows them (docs/PRUNING.md; the run: docs/pruning_numbers.json)
    assert main(["run", "--source", str(src_path), "--target", str(tgt_path), "--out", str(out), "--quiet",
                 "--no-preview", "--matcher", "none"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert "metrics" in report and report["metrics"] is None  # different meshes: no ground truth
    src = trimesh.load(src_path, process=False)
    tgt = trimesh.load(tgt_path, process=False)
    warped = trimesh.load(out / "warped_source.ply", process=False)
    assert warped.vertices.shape == src.vertices.shape
    np.testing.assert_array_equal(warped.faces, src.faces)
    before = chamfer_l1(np.asarray(src.vertices), np.asarray(tgt.vertices))
    after = chamfer_l1(np.asarray(warped.vertices), np.asarray(tgt.vertices))
    assert after < 0.25 * before, (before, after)
    # above 20 000 points a cloud's chamfer diagnostics are estimated on a seeded subset (nonrigid/pipeline.py)
    assert report["diagnostics"]["chamfer_after"] == pytest.approx(after, rel=0.1)


@pytest.mark.slow
def test_moose_with_real_lepard_matches(testdata, tmp_path):
    pair = tmp_path / "moose.npz"
    moose = testdata / "moose_4dmatch_depth"
    assert main(["convert", "depth", "--src-depth", str(moose / "depth/cam1_0015.png"), "--tgt-depth",
                 str(moose / "depth/cam1_0009.png"), "--intrinsics", str(moose / "cam1intr.txt"), "--out",
                 str(pair), "--quiet"]) == 0
    out = tmp_path / "moose_run"
    assert main(["run", "--pair", str(pair), "--matcher", "lepard-file", "--set",
                 f"matcher.path={moose / 'landmark/moose_match_pred.npz'}", "--out", str(out), "--quiet",
                 "--no-preview"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["diagnostics"]["num_correspondences"] == 455
    assert report["diagnostics"]["chamfer_after"] < 0.5 * report["diagnostics"]["chamfer_before"]
    assert (out / "warped_source.ply").is_file()
