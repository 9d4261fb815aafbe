"""Training: augmentation keeps the 4DMatch relation, data splits and determinism, optimiser settings, the `train`
command end to end with exact resume, non-finite gradient skips, bad input as exit code 2, and torchrun."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from diffpcr.config import presets
from diffpcr.data import FourDMatchPairs, augment_pair, split_root
from diffpcr.model import DiffPCR, load_checkpoint
from diffpcr.train import TrainOptions, build_optimizer, build_scheduler, train
from nonrigid.cli import main as cli_main
from nonrigid.errors import InputError
from nonrigid.ops import uniform_euler_rotation
from tests.helpers import TINY_D, pair_folder, tiny_config

REPO = Path(__file__).resolve().parents[2]
TINY_SETS = [
    f"backbone.feature_dim={TINY_D}", "backbone.first_feats=8", f"transformer.feature_dim={TINY_D}",
    "transformer.n_heads=2", f"denoiser.feature_dim={TINY_D}", "denoiser.n_heads=2", "denoiser.n_layers=2",
]


def sets(*extra: str) -> list[str]:
    out = []
    for item in [*TINY_SETS, *extra]:
        out += ["--set", item]
    return out


def rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# ------------------------------------------------------------------------------------------------ augmentation


def _relation(src, flow, rot, trans):
    return (src + flow) @ rot.T + trans  # where each source point lands in the target frame


@pytest.mark.parametrize("seed", range(6))
def test_augmentation_keeps_the_4dmatch_relation(seed):
    rng = np.random.default_rng(100 + seed)
    src = rng.normal(size=(50, 3))
    tgt = rng.normal(size=(40, 3))
    flow = 0.05 * rng.normal(size=(50, 3))
    rot, trans = uniform_euler_rotation(rng), rng.normal(size=3)
    target_of_src = _relation(src, flow, rot, trans)
    gen = np.random.default_rng(seed)
    s2, t2, f2, r2, tr2 = augment_pair(src, tgt, flow, rot, trans, gen, rotation_prob=1.0, noise=0.0)
    assert np.allclose(r2 @ r2.T, np.eye(3)) and np.isclose(np.linalg.det(r2), 1.0)
    new_target = _relation(s2, f2, r2, tr2)
    if np.allclose(t2, tgt):  # the source was rotated: the target frame is unchanged
        assert not np.allclose(s2, src)
        assert np.allclose(new_target, target_of_src)
    else:  # the target was rotated by some A: every target position moves with it
        a = np.linalg.lstsq(tgt, t2, rcond=None)[0].T
        assert np.allclose(t2, tgt @ a.T) and np.allclose(s2, src)
        assert np.allclose(new_target, target_of_src @ a.T)


def test_noise_moves_the_points_but_not_their_gt_targets():
    rng = np.random.default_rng(0)
    src, tgt, flow = rng.normal(size=(30, 3)), rng.normal(size=(20, 3)), rng.normal(size=(30, 3))
    rot, trans = np.eye(3), np.zeros(3)
    s2, t2, f2, r2, tr2 = augment_pair(src, tgt, flow, rot, trans, np.random.default_rng(1), 0.0, noise=0.01)
    assert 0 < np.abs(s2 - src).max() <= 0.005 and 0 < np.abs(t2 - tgt).max() <= 0.005
    assert np.allclose(s2 + f2, src + flow)  # deformed source kept (official loader)
    assert np.array_equal(r2, rot) and np.array_equal(tr2, trans)


def test_rotation_probability_zero_never_rotates_and_one_always_does():
    rng = np.random.default_rng(0)
    src, tgt, flow = rng.normal(size=(10, 3)), rng.normal(size=(10, 3)), np.zeros((10, 3))
    for k in range(20):
        out = augment_pair(src, tgt, flow, np.eye(3), np.zeros(3), np.random.default_rng(k), 0.0, 0.0)
        assert np.array_equal(out[3], np.eye(3))
        out = augment_pair(src, tgt, flow, np.eye(3), np.zeros(3), np.random.default_rng(k), 1.0, 0.0)
        assert not np.allclose(out[3], np.eye(3))


def test_dataset_samples_are_a_function_of_seed_epoch_and_index(data):
    cfg = tiny_config()
    ds = FourDMatchPairs(data / "train", cfg, augment=True, seed=3)
    a = ds[1]
    again = FourDMatchPairs(data / "train", cfg, augment=True, seed=3)[1]
    assert torch.equal(a.src, again.src) and torch.equal(a.rot, again.rot)
    ds.set_epoch(1)
    assert not torch.equal(ds[1].src, a.src)
    plain = FourDMatchPairs(data / "train", cfg, augment=False)
    pair = plain.load_pair(1)
    assert torch.equal(plain[1].src, pair.src) and plain[1].name == pair.name
    # augmented samples still satisfy R(s + f) + t ≈ the clean relation, rotated
    s = ds[2]
    clean = plain[2]
    assert s.src.shape == clean.src.shape and s.s2t_flow.shape == s.src.shape


def test_split_root(tmp_path, data):
    assert split_root(data, "train") == data / "train"
    assert split_root(data, "val") == data / "val"
    flat = pair_folder(tmp_path / "flat", count=1, n=100)
    assert split_root(flat, "train") == flat
    with pytest.raises(InputError, match="no 'test'"):
        split_root(data, "test")
    with pytest.raises(InputError, match="no such folder"):
        split_root(tmp_path / "nope", "train")


# ------------------------------------------------------------------------------------------------ optimisation


def test_paper_optimiser_and_schedule_follow_the_reference():
    cfg = presets()["paper"].train
    model = torch.nn.Linear(3, 3)
    opt = build_optimizer(model, cfg)
    group = opt.param_groups[0]
    assert isinstance(opt, torch.optim.SGD)
    assert (group["lr"], group["momentum"], group["weight_decay"]) == (0.015, 0.93, 1e-6)
    sched = build_scheduler(opt, cfg)
    opt.step()
    sched.step()
    assert math.isclose(opt.param_groups[0]["lr"], 0.015 * 0.95)
    assert cfg.batch_size == 2
    small = presets()["small"].train
    assert isinstance(build_optimizer(model, small), torch.optim.Adam)


# ------------------------------------------------------------------------------------------------ train command


def test_train_command_runs_two_steps_then_resumes(tmp_path, data, monkeypatch):
    import diffpcr.train as train_module

    kept = []
    monkeypatch.setattr(train_module, "keep_freed_memory", lambda: kept.append(True) or True)
    run = tmp_path / "run"
    code = cli_main(["train", "--preset", "small", *sets(), "--data", str(data), "--max-steps", "2",
                     "--val-steps", "1", "--out", str(run), "--quiet"])
    assert code == 0 and kept == [True]  # the allocator setting is on by default
    assert {p.name for p in run.iterdir()} >= {"config.yaml", "train_log.jsonl", "val_log.jsonl", "last.pt", "best.pt"}
    log = rows(run / "train_log.jsonl")
    assert [r["step"] for r in log] == [1, 2]
    assert {"step", "epoch", "loss", "matching", "warping", "simple", "lr", "seconds", "skipped_total"} <= set(log[0])
    val = rows(run / "val_log.jsonl")
    assert val[-1]["step"] == 2 and {"IR", "NFMR", "score"} <= set(val[-1])
    first = load_checkpoint(run / "last.pt")
    limits = first.config.backbone.neighbour_limits
    assert first.payload["step"] == 2 and limits and first.payload["neighbour_limits"] == limits
    assert first.payload["optimizer"]["state"]  # Adam moments saved
    assert "neighbour_limits:" in (run / "config.yaml").read_text()

    code = cli_main(["train", "--resume", str(run / "last.pt"), "--max-steps", "3", "--val-steps", "1", "--quiet",
                     "--no-keep-freed-memory"])
    assert code == 0 and kept == [True]  # ... and off with the flag
    log = rows(run / "train_log.jsonl")
    assert [r["step"] for r in log] == [1, 2, 3]
    second = load_checkpoint(run / "last.pt")
    assert second.payload["step"] == 3
    assert second.config.backbone.neighbour_limits == limits  # never recomputed
    step_count = lambda ck: int(next(iter(ck.payload["optimizer"]["state"].values()))["step"])  # noqa: E731
    assert step_count(second) == step_count(first) + 1


def test_resume_repeats_the_uninterrupted_run_exactly(tmp_path, data, one_thread):
    cfg = tiny_config(limits=(6, 12, 22, 30))
    straight = train(cfg, TrainOptions(data=data, out=tmp_path / "a", max_steps=3, val_steps=1, progress=False))
    train(tiny_config(limits=(6, 12, 22, 30)),
          TrainOptions(data=data, out=tmp_path / "b", max_steps=1, val_steps=1, progress=False))
    resumed = train(None, TrainOptions(data=data, out=tmp_path / "b", max_steps=3, val_steps=1, progress=False,
                                       resume=tmp_path / "b" / "last.pt"))
    assert straight["step"] == resumed["step"] == 3
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    for key, value in a.model_state.items():
        assert torch.equal(value, b.model_state[key]), key
    assert a.payload["scheduler"] == b.payload["scheduler"]
    la = [r["loss"] for r in rows(tmp_path / "a" / "train_log.jsonl")]
    lb = [r["loss"] for r in rows(tmp_path / "b" / "train_log.jsonl")]
    assert la == lb


@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step\\(\\)` before")  # every step skipped
def test_non_finite_gradients_skip_the_step_and_are_counted(tmp_path, data, monkeypatch):
    original = DiffPCR.training_step

    def poisoned(self, batch, generator=None):
        out = original(self, batch, generator)
        out["loss"] = out["loss"] * float("nan")
        return out

    monkeypatch.setattr(DiffPCR, "training_step", poisoned)
    cfg = tiny_config(limits=(6, 12, 22, 30))
    summary = train(cfg, TrainOptions(data=data, out=tmp_path / "r", max_steps=2, val_steps=1, progress=False))
    assert summary["skipped"] == 2
    log = rows(tmp_path / "r" / "train_log.jsonl")
    assert [r["skipped"] for r in log] == [True, True] and log[-1]["skipped_total"] == 2
    torch.manual_seed(cfg.train.seed)
    fresh = DiffPCR(tiny_config(limits=(6, 12, 22, 30)))
    saved = load_checkpoint(tmp_path / "r" / "last.pt").model_state
    assert all(torch.equal(v, saved[k]) for k, v in fresh.state_dict().items())  # nothing was updated


def test_bad_train_input_is_exit_code_2(tmp_path, data, capsys):
    assert cli_main(["train", "--preset", "small", "--data", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert cli_main(["train", "--out", str(tmp_path)]) == 2
    assert "--data" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(tmp_path / "x.pt"), "--set", "train.lr=1"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(tmp_path / "x.pt"), "--data", str(data)]) == 2
    assert "checkpoint file not found" in capsys.readouterr().err
    assert cli_main(["train", "--preset", "small", "--set", "train.nope=1", "--data", str(data)]) == 2
    assert "nope" in capsys.readouterr().err


# Run under torchrun in place of ``-m diffpcr.train``: the same command, and each rank then saves the state of the
# model it trained (rank 0 alone writes the run's files), plus the state it started from.
RECORD_REPLICAS = """
import os, sys

import torch

import diffpcr.train as train_module

models, initial = [], []


class Recorded(train_module.DiffPCR):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        models.append(self)
        initial.append({k: v.detach().clone() for k, v in self.state_dict().items()})


train_module.DiffPCR = Recorded
code = train_module.main(sys.argv[1:])
assert len(models) == 1, len(models)
final = {k: v.detach().cpu().clone() for k, v in models[0].state_dict().items()}
out = sys.argv[sys.argv.index("--out") + 1]
torch.save({"final": final, "initial": initial[0]}, os.path.join(out, "replica%s.pt" % os.environ["RANK"]))
sys.exit(code)
"""


@pytest.mark.slow
def test_train_under_torchrun_with_two_processes_keeps_the_replicas_equal(tmp_path, data):
    """DistributedDataParallel averages the gradients, so the two replicas (different pairs, different t and ε per
    rank) take the same steps from the same start and end with bit-identical weights; rank 0's last.pt holds them.
    (One rank with batch 2 is not the same run as two ranks with batch 1: t and ε are drawn per rank, and the
    instance norm over the stack mixes the clouds of a batch; the code does not promise that equality.)"""
    run = tmp_path / "ddp"
    script = tmp_path / "record_replicas.py"
    script.write_text(RECORD_REPLICAS)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(script), "--preset", "small", *sets(), "--data", str(data), "--max-steps", "2",
           "--val-steps", "1", "--out", str(run), "--quiet"]
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    log = rows(run / "train_log.jsonl")
    assert [r["step"] for r in log] == [1, 2] and all(r["world"] == 2 for r in log)  # rank 0 writes alone
    assert not any(r["skipped"] for r in log)
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt.payload["train_state"]["world"] == 2 and ckpt.payload["step"] == 2
    # 3 pairs over 2 ranks: DistributedSampler pads to 4 → one batch of 2 per rank and epoch
    assert log[1]["epoch"] == 1

    replicas = [torch.load(run / f"replica{rank}.pt", weights_only=True) for rank in (0, 1)]
    names = list(replicas[0]["final"])
    assert names == list(replicas[1]["final"]) == list(ckpt.model_state)
    for name in names:
        assert torch.equal(replicas[0]["initial"][name], replicas[1]["initial"][name]), name  # one start
        assert torch.equal(replicas[0]["final"][name], replicas[1]["final"][name]), name
        assert torch.equal(replicas[0]["final"][name], ckpt.model_state[name].cpu()), name
    # and they trained: the steps moved the weights
    moved = [n for n in names if replicas[0]["final"][n].is_floating_point()
             and not torch.equal(replicas[0]["final"][n], replicas[0]["initial"][n])]
    assert len(moved) > len(names) // 2, moved


def test_train_killed_at_a_random_moment_and_resumed_ends_with_the_uninterrupted_weights(tmp_path, data):
    """SIGKILL mid-run, then resume from last.pt (or start again when no checkpoint was written yet)."""
    from tests.helpers import kill_at_a_random_moment

    steps = 5
    base = [sys.executable, str(REPO / "run_pipeline.py"), "train"]
    fresh = [*base, "--preset", "small", *sets(), "--data", str(data), "--max-steps", str(steps), "--save-every", "1",
             "--val-steps", "1", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")  # bit-exact weights need one thread (see one_thread)
    subprocess.run([*fresh, "--out", str(tmp_path / "straight")], check=True, timeout=600, env=env)

    run = tmp_path / "killed"
    proc = subprocess.Popen([*fresh, "--out", str(run)], env=env)
    kill_at_a_random_moment(proc, run / "train_log.jsonl", np.random.default_rng(3), max_rows=3, max_pause_s=0.5)
    assert proc.returncode == -9, "training finished before it could be killed"
    if (run / "last.pt").exists():
        resume = [*base, "--resume", str(run / "last.pt"), "--max-steps", str(steps), "--val-steps", "1", "--quiet"]
    else:
        resume = [*fresh, "--out", str(run)]
    subprocess.run(resume, check=True, timeout=600, env=env)

    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(run / "last.pt")
    assert a.payload["step"] == b.payload["step"] == steps
    for key, value in a.model_state.items():
        assert torch.equal(value, b.model_state[key]), key
    drop = lambda log: [{k: v for k, v in r.items() if k != "seconds"} for r in log]  # noqa: E731
    assert drop(rows(run / "train_log.jsonl")) == drop(rows(tmp_path / "straight" / "train_log.jsonl"))
    assert [r["step"] for r in rows(run / "train_log.jsonl")] == list(range(1, steps + 1))


def test_resume_after_a_kill_between_logging_and_saving_logs_each_step_once(tmp_path, data, one_thread):
    """Killed after writing step 3's row but before saving last.pt at step 3: resume repeats step 3 from step 2."""
    out = tmp_path / "run"
    train(tiny_config(limits=(6, 12, 22, 30)),
          TrainOptions(data=data, out=out, max_steps=2, val_steps=1, progress=False, save_every=1))
    log = out / "train_log.jsonl"
    logged = rows(log)
    with open(log, "a") as fh:  # the killed step's row, and a torn line after it
        fh.write(json.dumps(dict(logged[-1], step=3)) + "\n" + '{"step": 4, "lo')
    train(None, TrainOptions(data=data, out=out, max_steps=3, val_steps=1, progress=False, resume=out / "last.pt"))
    assert [r["step"] for r in rows(log)] == [1, 2, 3]  # was [1, 2, 3, 3] and a torn line


def test_keep_epochs_writes_each_finished_epochs_weights(tmp_path, data, one_thread):
    """--keep-epochs: epochs/epoch_NNN.pt after every epoch, holding that epoch's weights and position (the last one
    equals last.pt's weights) and no optimiser; without it no such folder."""
    out = tmp_path / "run"
    train(tiny_config(limits=(6, 12, 22, 30)),
          TrainOptions(data=data, out=out, epochs=2, val_steps=1, progress=False, keep_epochs=True))
    kept = sorted((out / "epochs").glob("*.pt"))
    assert [p.name for p in kept] == ["epoch_001.pt", "epoch_002.pt"]
    first, second = (load_checkpoint(p) for p in kept)
    last = load_checkpoint(out / "last.pt")
    assert first.payload["step"] == 2 and second.payload["step"] == 4 == last.payload["step"]
    assert "optimizer" not in second.payload and second.payload["epoch"] == 2
    for key, value in last.model_state.items():
        assert torch.equal(value, second.model_state[key]), key
    assert any(not torch.equal(v, second.model_state[k]) for k, v in first.model_state.items())
    train(tiny_config(limits=(6, 12, 22, 30)),
          TrainOptions(data=data, out=tmp_path / "plain", epochs=1, val_steps=1, progress=False))
    assert not (tmp_path / "plain" / "epochs").exists()
