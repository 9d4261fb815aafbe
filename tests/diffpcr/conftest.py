"""Fixtures shared by the training tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.helpers import pair_folder


@pytest.fixture(scope="session")
def data(tmp_path_factory) -> Path:
    """DIR/train with 3 pairs (two batches per epoch) and DIR/val with 1, as `nonrigid synth` lays them out
    (read only; a test module may define its own ``data``)."""
    root = tmp_path_factory.mktemp("data")
    pair_folder(root / "train", count=3, n=400)
    pair_folder(root / "val", count=1, n=400, seed=10)
    return root


@pytest.fixture
def one_thread():
    """Bit-exact comparisons need one intra-op thread: two runs with 2 threads already differ in the last bit
    (about 3e-8 in the KPConv weights after 3 steps, measured on this project's 2-core CI machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
