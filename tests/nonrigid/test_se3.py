"""SO(3)/SE(3) helpers: round trips, identities, the singular angles, gradients, the numpy Rodrigues path and
the distributions of the random rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from nonrigid.ops import (
    apply_transform,
    axis_angle_to_matrix,
    bounded_angle_rotation,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    orthonormalize,
    quaternion_to_matrix,
    rotation_angle,
    skew,
    uniform_euler_rotation,
    uniform_rotation,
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
    rots = uniform_rotation(torch.Generator().manual_seed(1), dtype=torch.float64, shape=(500,))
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


def test_uniform_rotation_is_proper_seeded_and_haar():
    gen = torch.Generator().manual_seed(2)
    rots = uniform_rotation(gen, dtype=torch.float32, shape=(4000,))
    assert rots.shape == (4000, 3, 3) and rots.dtype == torch.float32
    eye = torch.eye(3).expand(4000, 3, 3)
    assert torch.allclose(rots @ rots.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.det(rots), torch.ones(4000), atol=1e-5)
    # Haar measure: E[R] = 0 (so the mean trace 1 + 2 E[cos θ] is 0), and the angle θ has density
    # (1 − cos θ)/π on [0, π], i.e. CDF (θ − sin θ)/π.
    assert rots.mean(0).abs().max() < 0.05
    assert abs(float(rots.double().diagonal(dim1=-2, dim2=-1).sum(-1).mean())) < 0.05
    angles = rotation_angle(rots.double()).numpy()
    assert stats.kstest(angles, lambda t: (t - np.sin(t)) / np.pi).pvalue > 1e-3
    assert abs(angles.mean() - (math.pi / 2 + 2 / math.pi)) < 0.03
    again = uniform_rotation(torch.Generator().manual_seed(2), dtype=torch.float32, shape=(4000,))
    assert torch.equal(rots, again)
    assert uniform_rotation().shape == (3, 3)


def test_bounded_angle_rotation_axis_uniform_angle_uniform_up_to_the_bound():
    rng = np.random.default_rng(5)
    max_angle = 0.7
    rots = np.stack([bounded_angle_rotation(rng, max_angle) for _ in range(3000)])
    assert np.allclose(rots @ rots.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    rotvecs = Rotation.from_matrix(rots).as_rotvec()
    angles = np.linalg.norm(rotvecs, axis=1)
    assert angles.max() <= max_angle + 1e-12
    assert stats.kstest(angles, stats.uniform(0.0, max_angle).cdf).pvalue > 1e-3
    axes = rotvecs / angles[:, None]
    assert np.abs(axes.mean(0)).max() < 0.05  # uniform on the sphere: mean 0, each coordinate U(−1, 1)
    assert stats.kstest(axes[:, 2], stats.uniform(-1.0, 2.0).cdf).pvalue > 1e-3
    # The draw order the synthetic data depends on: the axis (3 normals), then the angle.
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    axis = rng_b.standard_normal(3)
    expected = axis_angle_to_matrix(axis / np.linalg.norm(axis) * rng_b.uniform(0.0, 0.3), 1e-6)
    assert np.array_equal(bounded_angle_rotation(rng_a, 0.3), expected)
    assert rng_a.random() == rng_b.random()
    assert np.array_equal(bounded_angle_rotation(rng, 0.0), np.eye(3))
    with pytest.raises(ValueError, match="max_angle"):
        bounded_angle_rotation(rng, -0.1)


def test_uniform_euler_rotation_angles_are_independent_uniforms():
    rng = np.random.default_rng(6)
    max_angle = math.radians(60)  # below 90°: the zyx angles of the result are unique
    rots = np.stack([uniform_euler_rotation(rng, max_angle) for _ in range(3000)])
    assert np.allclose(rots @ rots.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    angles = Rotation.from_matrix(rots).as_euler("zyx")  # (3000, 3)
    assert np.abs(angles).max() <= max_angle + 1e-9
    for k in range(3):
        assert stats.kstest(angles[:, k], stats.uniform(-max_angle, 2 * max_angle).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(angles[:, 0], angles[:, 2])[0, 1]) < 0.06
    # One rng.random(3) per rotation, the 4DMatch augmentation's draw (Lepard: [0, 2π)³ at max_angle = π).
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    expected = Rotation.from_euler("zyx", (rng_b.random(3) * 2.0 - 1.0) * math.pi).as_matrix()
    assert np.array_equal(uniform_euler_rotation(rng_a), expected)
    assert rng_a.random() == rng_b.random()
    with pytest.raises(ValueError, match="max_angle"):
        uniform_euler_rotation(rng, 4.0)


def test_transforms_compose_invert_and_apply():
    gen = torch.Generator().manual_seed(3)
    rot = uniform_rotation(gen, dtype=torch.float64, shape=(5,))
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
    rot = uniform_rotation(gen, dtype=torch.float64)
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


def test_numpy_rodrigues_matches_scipy_the_torch_path_and_is_exact_at_zero():
    rng = np.random.default_rng(0)
    vecs = np.concatenate([rng.normal(size=(20, 3)), np.zeros((1, 3)), 1e-9 * rng.normal(size=(2, 3)),
                           np.array([[np.pi, 0, 0], [0, 2 * np.pi, 0]])])
    rot = axis_angle_to_matrix(vecs)
    assert isinstance(rot, np.ndarray) and rot.dtype == np.float64 and rot.shape == (25, 3, 3)
    assert np.allclose(rot, Rotation.from_rotvec(vecs).as_matrix(), atol=1e-12)
    assert np.allclose(rot, axis_angle_to_matrix(torch.from_numpy(vecs)).numpy(), atol=1e-15)
    assert np.array_equal(axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    assert axis_angle_to_matrix([0.0, 0.3, 0.0]).shape == (3, 3)
    assert np.array_equal(skew(np.array([1.0, 2.0, 3.0])), skew(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).numpy())


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        axis_angle_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        matrix_to_quaternion(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        invert_transform(torch.eye(3))
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        apply_transform(torch.eye(4), torch.zeros(5, 2))
