"""Shared fixtures: the real test data in ../shared/testdata (skipped cleanly when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
TESTDATA = Path(os.environ.get("NONRIGID_TESTDATA", REPO.parent / "shared" / "testdata"))


@pytest.fixture(scope="session")
def testdata() -> Path:
    """Path to ../shared/testdata; the test is skipped when it is not there (a user's fresh clone)."""
    if not TESTDATA.is_dir():
        pytest.skip(f"real test data not found at {TESTDATA} (it ships beside the repository, not in it)")
    return TESTDATA


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def offscreen():
    """Skip (with VTK's reason) where this machine cannot render off screen at all."""
    from nonrigid import viz

    try:
        return viz.check_offscreen_rendering()
    except RuntimeError as exc:
        pytest.skip(str(exc))
