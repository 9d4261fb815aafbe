"""The whole-machine throughput measurement (benchmarks.train.measure_machine): its pairs per step are the ones
`nonrigid train` takes with one process or with one rank per pair, and it runs end to end."""

from __future__ import annotations

import pytest
from torch.utils.data.distributed import DistributedSampler

from benchmarks.train import epoch_plan, measure_machine
from tests.helpers import pair_folder


def _rank_items(count: int, world: int, rank: int, seed: int, epoch: int) -> list:
    sampler = DistributedSampler(range(count), num_replicas=world, rank=rank, shuffle=True, seed=seed)
    sampler.set_epoch(epoch)
    return [int(i) for i in sampler]


@pytest.mark.parametrize("count,batch,world", [(10, 2, 1), (10, 2, 2), (12, 4, 2), (12, 4, 4), (9, 2, 2)])
def test_epoch_plan_takes_the_pairs_of_every_full_step_of_any_number_of_ranks(count, batch, world):
    plan = epoch_plan(count, batch, seed=3, epoch=1)
    per_rank = [_rank_items(count, world, rank, 3, 1) for rank in range(world)]
    local = batch // world
    assert sorted(i for step in plan for _, i in step) == list(range(count))  # one epoch, every pair once
    assert all(e == 1 for step in plan for e, _ in step)
    for k, step in enumerate(plan[:count // batch]):  # full steps: the same pairs, rank r the items r, r + R, ...
        ranks = [per_rank[r][k * local:(k + 1) * local] for r in range(world)]
        assert [i for _, i in step] == [ranks[j % world][j // world] for j in range(batch)]
    assert epoch_plan(count, batch, seed=3, epoch=2) != plan  # a new order every epoch


@pytest.mark.slow
def test_measure_machine_times_the_three_paths_on_one_epoch(tmp_path):
    pair_folder(tmp_path / "train", count=4, n=300)
    out = measure_machine(tmp_path / "train", processes=2, rounds=1)
    assert out["processes"] == 2 and out["pairs"] == 4 and out["steps"] == 1 and out["batch_size"] == 2
    per = out["per_path"]
    assert set(per) == {"before", "after+cache", "after+cache, torchrun"}
    for entry in per.values():
        assert len(entry["rounds_s"]) == 1 and entry["mean_s"] > 0
        assert entry["steps_per_hour"] == pytest.approx(3600.0 / entry["mean_s"])
    assert per["after+cache, torchrun"]["batch_size_per_process"] == 1
    fastest = min(per["after+cache"]["mean_s"], per["after+cache, torchrun"]["mean_s"])
    assert out["ratio"] == pytest.approx(per["before"]["mean_s"] / fastest)
    assert per[out["fastest"]]["mean_s"] == fastest
    with pytest.raises(ValueError, match="divide"):
        measure_machine(tmp_path / "train", processes=3, rounds=1)
