"""The rotation-hypothesis experiment's pure parts: the 24 cube rotations, the selection rules, the summary."""

import math

import pytest
import torch

from benchmarks.rotation import _axis_angle, _rotation_angle_deg
from benchmarks.rotation_search import SCORES, cube_rotations, markdown, pick, summarise


def test_cube_rotations_are_the_24_element_group_identity_first():
    rots = cube_rotations()
    eye = torch.eye(3, dtype=torch.float64)
    assert rots.shape == (24, 3, 3) and torch.equal(rots[0], eye)
    assert torch.allclose(rots @ rots.transpose(1, 2), eye.expand(24, 3, 3))
    assert torch.allclose(torch.det(rots), torch.ones(24, dtype=torch.float64))
    keys = {tuple(r.flatten().tolist()) for r in rots}
    assert len(keys) == 24
    assert {tuple(r.flatten().tolist()) for r in (rots[:, None] @ rots[None]).reshape(-1, 3, 3)} == keys


def test_every_rotation_is_within_about_63_degrees_of_a_cube_rotation():
    """Slow twin of the covering claim: random proper rotations (QR of Gaussian matrices), each to its nearest."""
    gen = torch.Generator().manual_seed(0)
    q, r = torch.linalg.qr(torch.randn(3000, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(r.diagonal(dim1=-2, dim2=-1))[:, None, :]
    q = q * torch.det(q)[:, None, None]
    nearest = _rotation_angle_deg((q[:, None].transpose(-1, -2) @ cube_rotations()[None]).numpy()).min(axis=1)
    assert 50.0 < float(nearest.max()) <= 63.0


@pytest.mark.parametrize("degrees", [0.0, 30.0, 90.0, 179.0])
def test_rotation_angle_is_the_axis_angle(degrees):
    angle = _rotation_angle_deg(_axis_angle([0.3, -0.5, 0.8], degrees))
    assert isinstance(angle, float) and math.isclose(angle, degrees, abs_tol=1e-6)


def _row(index, ir, residual, **scores):
    base = {k: 0.0 for k in SCORES}
    base.update(scores)
    return {"hypothesis": index, "IR": ir, "NFMR": ir / 2, "residual_deg": residual, **base}


def test_rules_pick_their_hypothesis_and_the_summary_averages_them():
    case_a = [_row(0, 10.0, 90.0, sum_confidence=5.0), _row(1, 40.0, 10.0, sum_confidence=2.0),
              _row(2, 50.0, 60.0, sum_confidence=5.0)]
    assert pick(case_a, "identity")["hypothesis"] == 0
    assert pick(case_a, "nearest")["hypothesis"] == 1
    assert pick(case_a, "best")["hypothesis"] == 2
    assert pick(case_a, "sum_confidence")["hypothesis"] == 0  # a tie keeps the earlier hypothesis
    with pytest.raises(ValueError, match="unknown"):
        pick(case_a, "luck")
    case_b = [_row(0, 30.0, 0.0, sum_confidence=1.0), _row(1, 20.0, 90.0, sum_confidence=3.0)]
    cases = [{"angle_deg": 90.0, "hypotheses": case_a}, {"angle_deg": 90.0, "hypotheses": case_b},
             {"angle_deg": 0.0, "hypotheses": case_b}]
    summary = summarise(cases)
    assert list(summary) == ["0", "90"] and summary["90"]["cases"] == 2
    assert summary["90"]["identity"]["IR"] == 20.0 and summary["90"]["sum_confidence"]["IR"] == 15.0
    assert summary["90"]["nearest"]["IR"] == 35.0 and summary["90"]["best"]["IR"] == 40.0
    assert summary["90"]["nearest"]["residual_deg"] == 5.0
    table = markdown(summary)
    assert table.splitlines()[0] == "| rotation between the views | 0° | 90° |"
    assert "| IR, sum confidence | 20.0 % | 15.0 % |" in table
