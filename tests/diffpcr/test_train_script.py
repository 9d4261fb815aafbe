"""scripts/train_gpu.sh end to end at toy size on the CPU: data, training from the shipped weights with the
schedule resumed, the curve and the guarded export, with nothing in the repository touched."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "train_gpu.sh"
WEIGHTS = REPO / "diffpcr" / "weights"


def _digests() -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(WEIGHTS.iterdir()) if p.is_file()}


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_gpu_recipe_runs_at_toy_size_on_the_cpu(tmp_path):
    before = _digests()
    shipped = torch.load(WEIGHTS / "diffpcr_small.pt", map_location="cpu", weights_only=False)["provenance"]
    start = int(shipped["step"])  # the lineage's step and epoch the run continues from
    env = dict(os.environ, DEVICE="cpu", RUN=str(tmp_path / "run"), DATA=str(tmp_path / "data"), N_4DMATCH="16",
               N_4DLOMATCH="16", WORKERS="1", EPOCHS=str(int(shipped["epoch"]) + 1), MAX_STEPS=str(start + 2),
               VAL_LIMIT="2", SAVE_EVERY="1", EXPORT="1",
               CURVE=str(tmp_path / "curve.json"), WEIGHTS_OUT=str(tmp_path / "weights.pt"), OMP_NUM_THREADS="1")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # this venv's nonrigid, python
    proc = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = tmp_path / "run"
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file()
    rows = [json.loads(line) for line in (run / "val_log.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["step"] == start + 2  # continued from the shipped weights' step, not from 0
    state = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert state["data"]["init_weights"]["step"] == start
    curve = json.loads((tmp_path / "curve.json").read_text())
    assert len(curve["points"] if isinstance(curve, dict) and "points" in curve else curve) >= 2
    assert (tmp_path / "curve.png").is_file()
    assert "kept" in proc.stdout + proc.stderr or (tmp_path / "weights.pt").is_file()  # the guarded export decided
    assert _digests() == before  # the shipped weights, card and curve are untouched
    # the splits of the two datasets are all there (an --only-split run once deleted the others)
    for name in ("s4dm", "s4dlo"):
        assert all(any((tmp_path / "data" / name / split).rglob("*.npz")) for split in ("train", "val", "test"))
