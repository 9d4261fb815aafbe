"""scripts/check_candidate.sh at toy size: the gate keeps a candidate that is no better, passes one that is, goes on
to the next stage, resumes without redoing a finished stage, and never writes into the repository."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.helpers import pair_folder

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "check_candidate.sh"
WEIGHTS = REPO / "diffpcr" / "weights"


def _digests() -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(WEIGHTS.iterdir()) if p.is_file()}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_check_candidate_gates_then_stops_at_the_first_stage_it_cannot_pass(tmp_path):
    before = _digests()
    pair_folder(tmp_path / "val" / "val", count=2, n=500)
    # a "shipped" file the real weights beat: the shipped network with its weights scrambled
    saved = torch.load(WEIGHTS / "diffpcr_small.pt", map_location="cpu", weights_only=False)
    gen = torch.Generator().manual_seed(0)
    key = "model" if "model" in saved else "state_dict"
    saved[key] = {k: (torch.randn(v.shape, generator=gen, dtype=v.dtype) if v.is_floating_point() else v)
                  for k, v in saved[key].items()}
    worse = tmp_path / "worse.pt"
    torch.save(saved, worse)
    env = dict(os.environ, VAL_DATA=str(tmp_path / "val"), VAL_LIMIT="2", PIPELINE_PAIRS="0",
               TESTDATA=str(tmp_path / "no_testdata"), STAGES="gate variants", OMP_NUM_THREADS="1")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # this venv's nonrigid, python

    # 1. the shipped file against itself: not better, so the gate keeps it and nothing else runs
    kept = tmp_path / "kept"
    proc = _run({**env, "CAND": str(WEIGHTS / "diffpcr_small.pt"), "STAGE": str(kept)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (kept / "verdict").read_text().startswith("kept:")
    assert _sha(kept / "diffpcr_small.pt") == _sha(WEIGHTS / "diffpcr_small.pt")
    assert not (kept / "variants").exists()

    # 2. the real weights against the scrambled ones: the gate writes the candidate, variants run (in the first of
    #    two lanes) and are skipped (no cactus meshes), which is not a pass
    stage = tmp_path / "stage"
    proc = _run({**env, "CAND": str(WEIGHTS / "diffpcr_small.pt"), "SHIPPED": str(worse), "STAGE": str(stage),
                 "JOBS": "2"})
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "two lanes" in proc.stdout and (stage / "lane_a.log").is_file() and (stage / "variants.done").is_file()
    assert "better: candidate IR + NFMR" in (stage / "gate.log").read_text()
    assert _sha(stage / "diffpcr_small.pt") != _sha(worse) and (stage / "gate.done").is_file()
    assert (stage / "verdict").read_text().startswith("incomplete: variants were skipped")
    # resumed: the finished gate is not run again
    proc = _run({**env, "CAND": str(WEIGHTS / "diffpcr_small.pt"), "SHIPPED": str(worse), "STAGE": str(stage)})
    assert "gate already done" in proc.stdout and proc.returncode == 1
    # a stage that fails in a lane is not marked done, and the check stops with the lane named
    proc = _run({**env, "CAND": str(WEIGHTS / "diffpcr_small.pt"), "SHIPPED": str(worse), "STAGE": str(stage),
                 "JOBS": "2", "STAGES": "gate variants tables", "DATA": str(tmp_path / "no_data")})
    assert proc.returncode == 1 and "a lane failed: lane_b" in proc.stderr, proc.stderr[-3000:]
    assert not (stage / "tables.done").exists()

    # bad input: one line, exit 2
    proc = _run({**env, "CAND": str(tmp_path / "missing.pt"), "STAGE": str(tmp_path / "s3")})
    assert proc.returncode == 2 and "candidate checkpoint not found" in proc.stderr
    proc = _run({**env, "CAND": str(worse), "STAGE": str(REPO / "inside")})
    assert proc.returncode == 2 and "inside the repository" in proc.stderr and not (REPO / "inside").exists()
    proc = _run({**env, "CAND": str(worse), "STAGE": str(tmp_path / "s4"), "PIPELINE_CACHE": str(REPO / "inside")})
    assert proc.returncode == 2 and "PIPELINE_CACHE=" in proc.stderr and not (REPO / "inside").exists()
    assert _digests() == before  # the shipped weights, card and curve are untouched
