"""``--weights`` reaches the benchmarks that run ``nonrigid run`` (variants, large inputs), so a candidate can be
checked before it replaces the shipped file."""

import subprocess

import pytest

from benchmarks.options import weights_override
from benchmarks.variants import VARIANTS, bench_variants
from nonrigid.errors import InputError
from tests.helpers import write_mesh_pair


def test_weights_override_is_an_absolute_existing_file_or_none(tmp_path, monkeypatch):
    assert weights_override({}) is None and weights_override(None) is None and weights_override({"weights": ""}) is None
    (tmp_path / "cand.pt").write_bytes(b"x")
    monkeypatch.chdir(tmp_path)
    assert weights_override({"weights": "cand.pt"}) == str((tmp_path / "cand.pt").resolve())
    with pytest.raises(InputError, match="weights file not found"):
        weights_override({"weights": "missing.pt"})


@pytest.mark.parametrize("given", [True, False])
def test_variants_pass_the_candidate_to_every_run(tmp_path, monkeypatch, given):
    cactus = tmp_path / "testdata" / "cactus"
    cactus.mkdir(parents=True)
    a, b = write_mesh_pair(cactus, subdivisions=1)
    a.rename(cactus / "cactus5.ply")
    b.rename(cactus / "cactus13.ply")
    cand = tmp_path / "cand.pt"
    cand.write_bytes(b"x")
    commands = []

    def fake_run(cmd, **kwargs):  # every run "fails" at once: only the command line is under test
        commands.append(cmd)
        return subprocess.CompletedProcess(cmd, 2, "", "error: stand-in\n")

    monkeypatch.setattr(subprocess, "run", fake_run)
    options = {"cache": str(tmp_path / "cache"), **({"weights": str(cand)} if given else {})}
    result = bench_variants({"seed": 0}, 1, tmp_path / "testdata", True, options=options)
    assert len(commands) == len(VARIANTS)
    for cmd in commands:
        assert cmd[cmd.index("run") + 1] == "--source"
        assert (f"matcher.weights={cand.resolve()}" in cmd) is given
    assert result["weights"] == (str(cand.resolve()) if given else "shipped")
    assert result["rows"]["metres"]["error"] == "error: stand-in" and len(result["failed"]) == len(VARIANTS) - 1
