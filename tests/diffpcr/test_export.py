"""Weights-only export of training checkpoints (the shipped form)."""

from __future__ import annotations

import torch
import pytest

from diffpcr.export import export_weights, main, sha256
from diffpcr.model import load_checkpoint, load_model, save_checkpoint
from nonrigid.errors import InputError
from tests.helpers import tiny_model


@pytest.fixture()
def training_checkpoint(tmp_path):
    model = tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), 1e-3)
    for p in model.parameters():  # one optimiser step, so that there is optimiser state worth dropping
        p.grad = torch.ones_like(p)
    optimizer.step()
    return save_checkpoint(tmp_path / "last.pt", model, optimizer=optimizer.state_dict(), epoch=2, step=40,
                           train_state={"last_val": {"step": 40, "score": 12.5}, "best_score": 12.5, "skipped": 0},
                           data={"data": "DIR"}), model


def test_export_keeps_the_weights_drops_the_optimiser(training_checkpoint, tmp_path):
    path, model = training_checkpoint
    out = tmp_path / "w.pt"
    provenance = export_weights(path, out)
    assert out.stat().st_size < path.stat().st_size
    payload = load_checkpoint(out).payload
    assert "optimizer" not in payload and payload["provenance"]["step"] == 40
    assert provenance["source_sha256"] == sha256(path) and provenance["last_val"]["score"] == 12.5
    loaded = load_model(out)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert loaded.cfg.backbone.neighbour_limits == model.cfg.backbone.neighbour_limits


def test_export_overrides_only_inference_sections(training_checkpoint, tmp_path):
    path, model = training_checkpoint
    out = tmp_path / "w.pt"
    export_weights(path, out, ["correspondence.threshold=0.1", "sampler.steps=10"])
    cfg = load_model(out).cfg
    assert cfg.correspondence.threshold == 0.1 and cfg.sampler.steps == 10
    assert load_checkpoint(out).payload["provenance"]["overrides"] == ["correspondence.threshold=0.1",
                                                                        "sampler.steps=10"]
    with pytest.raises(InputError, match="may only change"):
        export_weights(path, tmp_path / "x.pt", ["backbone.feature_dim=12"])
    assert not (tmp_path / "x.pt").exists()


def test_cli_bad_input_is_exit_code_2(tmp_path, capsys):
    assert main([str(tmp_path / "missing.pt"), str(tmp_path / "w.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.pt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "w.pt").exists()


def test_results_page_reads_the_exported_provenance_and_warns_on_trained_on_test(training_checkpoint, tmp_path):
    """The shipped (exported) weights keep step / epoch / data under provenance: the page must read them there."""
    from benchmarks.results import _warnings, _weights_info

    path, _ = training_checkpoint
    out = tmp_path / "w.pt"
    export_weights(path, out)
    info = _weights_info(out, sha256(out))
    assert (info["step"], info["epoch"], info["training_data"]) == (40, 2, "DIR")
    assert _weights_info(path, sha256(path))["step"] == 40  # the training checkpoint as before
    sections = {"4dmatch": {"selection": {"root": "DIR"}}, "cactus": {"selection": {"root": "elsewhere"}}}
    lines = _warnings(info, None, sections)
    assert len(lines) == 1 and "trained on `DIR`" in lines[0] and "4dmatch" in lines[0]
