"""SO(3)/SE(3) helpers: round trips, identities, the singular angles and gradients."""

from __future__ import annotations

import math

import pytest
import torch

from nonrigid.ops import (
    apply_transform,
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    orthonormalize,
    quaternion_to_matrix,
    random_rotation,
    rotation_angle,
    skew,
)


def rodrigues_reference(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Textbook R = cosθ I + sinθ [u]× + (1 − cosθ) u uᵀ for a unit axis (float64)."""
    u = axis.double() / axis.double().norm()
    eye = torch.eye(3, dtype=torch.float64)
    return math.cos(angle) * eye + math.sin(angle) * skew(u) + (1 - math.cos(angle)) * torch.outer(u, u)


def test_axis_angle_to_matrix_matches_textbook_and_is_proper():
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        axis = torch.randn(3, generator=gen, dtype=torch.float64)
        angle = float(torch.rand(1, generator=gen)) * math.pi
        rot = axis_angle_to_matrix(axis / axis.norm() * angle)
        assert torch.allclose(rot, rodrigues_reference(axis, angle), atol=1e-12)
        assert torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
        assert abs(float(torch.det(rot)) - 1) < 1e-12


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, math.pi / 2, math.pi - 1e-7, math.pi])
def test_axis_angle_round_trip_across_the_range(angle):
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    v = axis * angle
    back = matrix_to_axis_angle(axis_angle_to_matrix(v))
    if angle > math.pi - 1e-6:
        # ±v are the same rotation at π; compare rotations and the angle instead.
        assert abs(float(back.norm()) - angle) < 1e-6
        assert torch.allclose(axis_angle_to_matrix(back), axis_angle_to_matrix(v), atol=1e-10)
    else:
        assert torch.allclose(back, v, atol=1e-10), f"{back} vs {v}"


def test_two_pi_is_identity_and_angle_wraps():
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    rot = axis_angle_to_matrix(axis * 2 * math.pi)
    assert torch.allclose(rot, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert float(matrix_to_axis_angle(rot).norm()) < 1e-10
    # 1.5π about z is 0.5π about −z.
    back = matrix_to_axis_angle(axis_angle_to_matrix(axis * 1.5 * math.pi))
    assert torch.allclose(back, -axis * 0.5 * math.pi, atol=1e-10)


def test_quaternion_round_trip_sign_and_known_values():
    # 90° about x: q = (cos45°, sin45°, 0, 0).
    rot = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0.0, 0.0], dtype=torch.float64))
    s = math.sqrt(0.5)
    assert torch.allclose(matrix_to_quaternion(rot), torch.tensor([s, s, 0, 0], dtype=torch.float64), atol=1e-12)
    # 180° about y: w = 0, q = (0, 0, ±1, 0).
    rot = axis_angle_to_matrix(torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64))
    q = matrix_to_quaternion(rot)
    assert torch.allclose(q.abs(), torch.tensor([0, 0, 1.0, 0], dtype=torch.float64), atol=1e-12)
    rots = random_rotation(torch.Generator().manual_seed(1), dtype=torch.float64, shape=(500,))
    quats = matrix_to_quaternion(rots)
    assert (quats[:, 0] >= 0).all()
    assert torch.allclose(quats.norm(dim=-1), torch.ones(500, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(quaternion_to_matrix(quats), rots, atol=1e-12)
    # Negating a quaternion does not change the rotation.
    assert torch.allclose(quaternion_to_matrix(-quats), rots, atol=1e-12)


def test_rotation_angle():
    axis = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64) / 3
    for angle in (0.0, 0.1, 2.0, math.pi):
        assert abs(float(rotation_angle(axis_angle_to_matrix(axis * angle))) - angle) < 1e-7


def test_random_rotation_is_proper_seeded_and_uniform():
    gen = torch.Generator().manual_seed(2)
    rots = random_rotation(gen, dtype=torch.float32, shape=(4000,))
    assert rots.shape == (4000, 3, 3) and rots.dtype == torch.float32
    eye = torch.eye(3).expand(4000, 3, 3)
    assert torch.allclose(rots @ rots.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.det(rots), torch.ones(4000), atol=1e-5)
    # Haar measure: E[R] = 0, and the angle density is (1 − cos θ)/π, so E[θ] = π/2 + 2/π.
    assert rots.mean(0).abs().max() < 0.05
    mean_angle = float(rotation_angle(rots.double()).mean())
    assert abs(mean_angle - (math.pi / 2 + 2 / math.pi)) < 0.03
    again = random_rotation(torch.Generator().manual_seed(2), dtype=torch.float32, shape=(4000,))
    assert torch.equal(rots, again)
    assert random_rotation().shape == (3, 3)


def test_transforms_compose_invert_and_apply():
    gen = torch.Generator().manual_seed(3)
    rot = random_rotation(gen, dtype=torch.float64, shape=(5,))
    trans = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    T = make_transform(rot, trans)
    assert T.shape == (5, 4, 4)
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(5, 4))
    eye4 = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    assert torch.allclose(T @ invert_transform(T), eye4, atol=1e-12)
    assert torch.allclose(invert_transform(T) @ T, eye4, atol=1e-12)
    pts = torch.randn(7, 3, generator=gen, dtype=torch.float64)
    moved = apply_transform(T[0], pts)
    assert torch.allclose(moved, pts @ rot[0].T + trans[0], atol=1e-12)
    homog = torch.cat([pts, torch.ones(7, 1, dtype=torch.float64)], 1) @ T[0].T
    assert torch.allclose(moved, homog[:, :3], atol=1e-12)
    assert torch.allclose(apply_transform(invert_transform(T[0]), moved), pts, atol=1e-12)
    # Batched apply and a (3, 1) translation.
    assert apply_transform(T, pts.expand(5, 7, 3)).shape == (5, 7, 3)
    assert torch.equal(make_transform(rot[0], trans[0][:, None]), T[0])
    # Frame naming composes: T_c_a = T_c_b @ T_b_a.
    T_b_a, T_c_b = T[0], T[1]
    chained = apply_transform(T_c_b, apply_transform(T_b_a, pts))
    assert torch.allclose(apply_transform(T_c_b @ T_b_a, pts), chained, atol=1e-12)


def test_orthonormalize_projects_to_the_nearest_rotation():
    gen = torch.Generator().manual_seed(4)
    rot = random_rotation(gen, dtype=torch.float64)
    noisy = rot + 1e-3 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    fixed = orthonormalize(noisy)
    assert torch.allclose(fixed @ fixed.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert abs(float(torch.det(fixed)) - 1) < 1e-12
    assert (fixed - rot).norm() < 3e-3
    assert torch.allclose(orthonormalize(rot), rot, atol=1e-12)
    # A reflection becomes a proper rotation.
    reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
    assert abs(float(torch.det(orthonormalize(reflection))) - 1) < 1e-6


def test_gradcheck_axis_angle_to_matrix_including_zero():
    for v in (
        torch.zeros(3, dtype=torch.float64),
        torch.tensor([1e-6, -2e-6, 0.5e-6], dtype=torch.float64),
        torch.tensor([0.4, -1.1, 2.0], dtype=torch.float64),
    ):
        v = v.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(axis_angle_to_matrix, (v,), eps=1e-7, atol=1e-6)
    # At θ = 0 the Jacobian is exactly d([v]×)/dv (the first-order term).
    v0 = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(axis_angle_to_matrix, v0)
    expected = torch.autograd.functional.jacobian(skew, v0)
    assert torch.allclose(jac, expected, atol=1e-12)


def test_matrix_to_axis_angle_gradients_are_finite_at_identity():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    out = matrix_to_axis_angle(axis_angle_to_matrix(v))
    out.sum().backward()
    assert torch.isfinite(v.grad).all()
    assert torch.allclose(v.grad, torch.ones(3, dtype=torch.float64), atol=1e-10)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        axis_angle_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        matrix_to_quaternion(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        invert_transform(torch.eye(3))
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        apply_transform(torch.eye(4), torch.zeros(5, 2))
