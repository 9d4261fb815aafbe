"""diffpcr.average: the uniform mean of checkpoints of one network, against the closed form, and its refusals."""

from __future__ import annotations

import pytest
import torch

from diffpcr.average import average_checkpoints, average_states, main
from diffpcr.export import export_weights
from diffpcr.model import load_checkpoint, load_model, save_checkpoint
from nonrigid.errors import InputError
from tests.helpers import tiny_config, tiny_model


def _write(path, seed, step, cfg=None):
    save_checkpoint(path, tiny_model(cfg, seed=seed), epoch=step // 10, step=step,
                    train_state={"step": step, "cpu_hours": 0.1 * step})
    return path


def test_average_states_is_the_mean_and_keeps_dtypes():
    a = {"w": torch.tensor([1.0, 2.0]), "h": torch.tensor([1.0], dtype=torch.float16), "n": torch.tensor(3)}
    b = {"w": torch.tensor([3.0, 6.0]), "h": torch.tensor([2.0], dtype=torch.float16), "n": torch.tensor(3)}
    c = {"w": torch.tensor([2.0, 1.0]), "h": torch.tensor([3.0], dtype=torch.float16), "n": torch.tensor(3)}
    out = average_states([a, b, c])
    torch.testing.assert_close(out["w"], torch.tensor([2.0, 3.0]), rtol=0, atol=0)
    assert out["h"].dtype == torch.float16 and float(out["h"]) == 2.0
    assert int(out["n"]) == 3 and out["n"].dtype == torch.int64
    assert average_states([a])["w"].equal(a["w"])  # one input: itself
    with pytest.raises(ValueError, match="non-floating"):
        average_states([a, {**b, "n": torch.tensor(4)}])
    with pytest.raises(ValueError, match="other state keys"):
        average_states([a, {"w": b["w"], "h": b["h"]}])
    with pytest.raises(ValueError, match="input 1 is"):
        average_states([a, {**b, "w": torch.zeros(3)}])


def test_average_checkpoints_matches_the_parameter_mean_and_exports(tmp_path):
    paths = [_write(tmp_path / f"e{i}.pt", seed=i, step=10 * (i + 1)) for i in range(3)]
    out = tmp_path / "avg.pt"
    sources = average_checkpoints(paths, out)
    assert [s["step"] for s in sources] == [10, 20, 30]
    models = [load_model(p) for p in paths]
    averaged = load_model(out)  # loads as a checkpoint of the same network
    for name, param in averaged.named_parameters():
        twin = sum(dict(m.named_parameters())[name].detach().double() for m in models) / 3  # slow, obvious twin
        torch.testing.assert_close(param.detach().double(), twin, rtol=0, atol=1e-6)
    payload = load_checkpoint(out).payload
    assert payload["step"] == 30 and payload["train_state"]["step"] == 30 and "optimizer" not in payload
    provenance = export_weights(out, tmp_path / "shipped.pt")
    assert provenance["step"] == 30 and [s["sha256"] for s in provenance["averaged_from"]] == [s["sha256"] for s in
                                                                                              sources]


def test_average_refuses_other_networks_batch_norm_and_bad_files(tmp_path, capsys):
    a = _write(tmp_path / "a.pt", 0, 10)
    other = _write(tmp_path / "b.pt", 1, 20, cfg=tiny_config(transformer={"feature_dim": 24, "n_heads": 4}))
    with pytest.raises(InputError, match="another network"):
        average_checkpoints([a, other], tmp_path / "x.pt")
    bn = _write(tmp_path / "bn.pt", 0, 10, cfg=tiny_config(backbone={"norm": "batch"}))
    with pytest.raises(InputError, match="BatchNorm"):
        average_checkpoints([bn], tmp_path / "x.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert main([str(tmp_path / "x.pt"), str(a), str(tmp_path / "junk.pt")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "junk.pt" in err
    assert not (tmp_path / "x.pt").exists()  # nothing half-written
