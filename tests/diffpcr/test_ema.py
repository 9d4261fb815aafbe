"""The weight average of training (``train.ema_decay``): the update against its closed form, what checkpoints hold,
exact resume with the average, and validation scoring the average."""

from __future__ import annotations

import json

import pytest
import torch

from diffpcr.model import load_checkpoint
from diffpcr.train import TrainOptions, WeightAverage, train
from tests.helpers import tiny_config, tiny_model


def test_the_average_follows_its_closed_form_and_copies_buffers():
    model = tiny_model(seed=0)
    start = {k: v.clone() for k, v in model.state_dict().items()}
    average = WeightAverage(model, decay=0.9)
    gen = torch.Generator().manual_seed(1)
    targets = []
    for n in range(30):  # the weights jump to new values before every update
        with torch.no_grad():
            for param in model.parameters():
                param.copy_(torch.randn(param.shape, generator=gen))
        targets.append({name: p.detach().clone() for name, p in model.named_parameters()})
        average.update(model)
    names = [name for name, _ in model.named_parameters()]
    for name, value in zip(names, average.model.parameters()):
        expected = start[name].double()  # the slow twin: the recursion in float64
        for target in targets:
            expected = 0.9 * expected + 0.1 * target[name].double()
        assert torch.allclose(value.double(), expected, rtol=1e-5, atol=1e-6), name
        assert not value.requires_grad
    for (name, buf), own in zip(model.named_buffers(), average.model.buffers()):
        assert torch.equal(buf, own), name


def test_checkpoints_hold_the_average_and_the_raw_weights_and_resume_exactly(tmp_path, data, one_thread):
    cfg = lambda: tiny_config(train={"ema_decay": 0.5})  # noqa: E731 - a short window, so the average moves
    straight = train(cfg(), TrainOptions(data=data, out=tmp_path / "a", max_steps=3, val_steps=1, progress=False,
                                         keep_epochs=True))
    train(cfg(), TrainOptions(data=data, out=tmp_path / "b", max_steps=1, val_steps=1, progress=False))
    resumed = train(None, TrainOptions(data=data, out=tmp_path / "b", max_steps=3, val_steps=1, progress=False,
                                       resume=tmp_path / "b" / "last.pt"))
    assert straight["step"] == resumed["step"] == 3
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a.payload["train_state"]["ema_updates"] == b.payload["train_state"]["ema_updates"] == 3
    for key in a.model_state:
        assert torch.equal(a.model_state[key], b.model_state[key]), key
        assert torch.equal(a.payload["train_model"][key], b.payload["train_model"][key]), key
    moved = [k for k in a.model_state if not torch.equal(a.model_state[k], a.payload["train_model"][k])]
    assert moved  # the average is not the raw weights
    # an epoch's file holds the average alone (weights only)
    epoch = load_checkpoint(sorted((tmp_path / "a" / "epochs").glob("epoch_*.pt"))[0])
    assert "train_model" not in epoch.payload and "optimizer" not in epoch.payload
    val = [json.loads(line) for line in (tmp_path / "a" / "val_log.jsonl").read_text().splitlines()]
    assert all(row["ema_decay"] == 0.5 for row in val)


def test_validation_scores_the_average(tmp_path, data, monkeypatch):
    import diffpcr.train as train_module

    seen = []
    original = train_module.validate

    def spy(model, *args, **kwargs):
        seen.append(model)
        return original(model, *args, **kwargs)

    monkeypatch.setattr(train_module, "validate", spy)
    train(tiny_config(train={"ema_decay": 0.9}), TrainOptions(data=data, out=tmp_path / "r", max_steps=1,
                                                              val_steps=1, progress=False))
    saved = load_checkpoint(tmp_path / "r" / "last.pt")
    assert seen and all(not p.requires_grad for p in seen[-1].parameters())  # the frozen average
    assert all(torch.equal(v, saved.model_state[k]) for k, v in seen[-1].state_dict().items())


def test_a_decay_outside_the_unit_interval_is_refused():
    with pytest.raises(Exception, match="ema_decay"):
        tiny_config(train={"ema_decay": 1.0})
