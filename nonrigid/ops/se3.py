"""SO(3)/SE(3) helpers. Rotations act on row-vector points as ``points @ R.T + t``.

Quaternions are (w, x, y, z), unit norm, with w ≥ 0 wherever this module returns one. Homogeneous
transforms are (..., 4, 4) with last row [0, 0, 0, 1], named by frame (``T_tgt_src`` maps source
coordinates into the target frame).

Random rotations, named by their distribution:

- :func:`uniform_rotation` (torch generator): Haar-uniform on SO(3).
- :func:`bounded_angle_rotation` (numpy generator): uniform axis, angle uniform in [0, max_angle]
  (the synthetic data generator's joint and rigid motions).
- :func:`uniform_euler_rotation` (numpy generator): Euler angles (z, y, x) each uniform in
  [−max_angle, max_angle] (the training augmentation; not Haar-uniform even at max_angle = π).

:func:`skew` and :func:`axis_angle_to_matrix` take a torch tensor or a numpy array and return the same kind.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch

__all__ = [
    "skew",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "rotation_angle",
    "make_transform",
    "invert_transform",
    "apply_transform",
    "uniform_rotation",
    "bounded_angle_rotation",
    "uniform_euler_rotation",
    "orthonormalize",
]


def _namespace(v):
    """torch for tensors, numpy for everything else (arrays, lists)."""
    return torch if isinstance(v, torch.Tensor) else np


def skew(v):
    """[v]× for v: (..., 3) -> (..., 3, 3); a tensor gives a tensor, a numpy array a numpy array."""
    xp = _namespace(v)
    v = v if xp is torch else np.asarray(v)
    zero = xp.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return xp.stack(
        [xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1), xp.stack([-y, x, zero], -1)], -2
    )


def axis_angle_to_matrix(v, eps: float = 1e-4):
    """Rodrigues: R = I + (sinθ/θ)[v]× + ((1 − cosθ)/θ²)[v]×², θ = ‖v‖.

    v: (..., 3) axis-angle -> (..., 3, 3): a tensor gives a tensor (same dtype and device), a numpy
    array or list gives a float64 numpy array. Below θ = ``eps`` the coefficients use their Taylor
    series (1 − θ²/6 and 1/2 − θ²/24), so θ = 0 gives I exactly, with finite gradients (the
    reference divides by θ and returns NaN there).
    """
    xp = _namespace(v)
    if xp is np:
        v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] != 3:
        raise ValueError(f"axis-angle must be (..., 3), got {tuple(v.shape)}")
    theta_sq = (v * v).sum(-1)
    small = theta_sq < eps * eps
    theta = xp.sqrt(xp.where(small, xp.ones_like(theta_sq), theta_sq))
    a = xp.where(small, 1 - theta_sq / 6, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta_sq / 24, (1 - xp.cos(theta)) / (theta * theta))
    k = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(k.shape) if xp is torch else np.eye(3)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _check_rot(rot: torch.Tensor, name: str) -> None:
    if rot.ndim < 2 or rot.shape[-2:] != (3, 3):
        raise ValueError(f"{name} expects rotations (..., 3, 3), got {tuple(rot.shape)}")


def matrix_to_quaternion(rot: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of rotation matrices (..., 3, 3) -> (..., 4).

    Shepperd's choice: each of the four candidate formulas divides by one of 4w², 4x², 4y², 4z²,
    and the largest is used, so no division by a small number happens anywhere (including 180°
    rotations, where w = 0). At w = 0 exactly, q and −q are the same rotation and the sign is
    arbitrary.
    """
    _check_rot(rot, "matrix_to_quaternion")
    m = rot
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4w², 4x², 4y², 4z² from the diagonal (clamped: rounding can make them slightly negative).
    four_sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    ).clamp_min(0)
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    # Row c holds 4·q_c·q, i.e. the candidate quaternion scaled by 4·q_c.
    cand = torch.stack(
        [
            torch.stack([four_sq[..., 0], d21, d02, d10], -1),
            torch.stack([d21, four_sq[..., 1], s10, s02], -1),
            torch.stack([d02, s10, four_sq[..., 2], s21], -1),
            torch.stack([d10, s02, s21, four_sq[..., 3]], -1),
        ],
        -2,
    )  # (..., 4, 4)
    best = four_sq.argmax(-1)  # (...)
    scale = 2 * torch.sqrt(four_sq.gather(-1, best[..., None]).clamp_min(1e-30))  # 4·|q_c|
    q = cand.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2) / scale
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (w, x, y, z) (..., 4); normalised first."""
    if quat.shape[-1] != 4:
        raise ValueError(f"quaternion_to_matrix expects (..., 4), got {tuple(quat.shape)}")
    w, x, y, z = (quat / quat.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_axis_angle(rot: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Axis-angle (..., 3) of rotations (..., 3, 3), angle in [0, π].

    Goes through the quaternion: θ = 2·atan2(‖q_xyz‖, w), v = θ·q_xyz/‖q_xyz‖. atan2 stays accurate
    at both ends (no arccos of a trace near ±1); below ‖q_xyz‖ = ``eps`` the factor θ/‖q_xyz‖ uses
    its series 2/w·(1 − s²/(3w²)), so the identity maps to 0 with finite gradients. At θ = π the
    sign of the axis is arbitrary (both give the same rotation).
    """
    q = matrix_to_quaternion(rot)
    w, xyz = q[..., 0], q[..., 1:]
    s_sq = (xyz * xyz).sum(-1)
    small = s_sq < eps * eps
    s = torch.sqrt(torch.where(small, torch.ones_like(s_sq), s_sq))
    factor = torch.where(small, 2 / w * (1 - s_sq / (3 * w * w)), 2 * torch.atan2(s, w) / s)
    return factor[..., None] * xyz


def rotation_angle(rot: torch.Tensor) -> torch.Tensor:
    """Rotation angle in radians, [0, π], of rotations (..., 3, 3) -> (...)."""
    q = matrix_to_quaternion(rot)
    return 2 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0])


def make_transform(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """Homogeneous (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3) or (..., 3, 1)."""
    _check_rot(rot, "make_transform")
    if trans.shape[-1] == 1 and trans.ndim >= 2 and trans.shape[-2] == 3:
        trans = trans[..., 0]
    if trans.shape[-1] != 3:
        raise ValueError(f"make_transform expects translations (..., 3), got {tuple(trans.shape)}")
    batch = torch.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    out = torch.zeros(*batch, 4, 4, dtype=rot.dtype, device=rot.device)
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1
    return out


def _check_transform(transform: torch.Tensor, name: str) -> None:
    if transform.ndim < 2 or transform.shape[-2:] != (4, 4):
        raise ValueError(f"{name} expects transforms (..., 4, 4), got {tuple(transform.shape)}")


def invert_transform(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4): [Rᵀ | −Rᵀt] (exact for rigid, no matrix inverse)."""
    _check_transform(transform, "invert_transform")
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    trans = -(rot_t @ transform[..., :3, 3:])[..., 0]
    return make_transform(rot_t, trans)


def apply_transform(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """points @ Rᵀ + t for transforms (4, 4) or (..., 4, 4) and points (N, 3) or (..., N, 3)."""
    _check_transform(transform, "apply_transform")
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"apply_transform expects points (..., N, 3), got {tuple(points.shape)}")
    rot, trans = transform[..., :3, :3], transform[..., :3, 3]
    return points @ rot.transpose(-1, -2) + trans[..., None, :]


def uniform_rotation(
    generator: Optional[torch.Generator] = None,
    dtype: torch.dtype = torch.float32,
    device: Optional[torch.device | str] = None,
    shape: Sequence[int] = (),
) -> torch.Tensor:
    """Rotations drawn uniformly (Haar measure) on SO(3): (*shape, 3, 3) tensors.

    A normalised 4-D standard Gaussian is uniform on the unit quaternion sphere, which covers SO(3)
    uniformly; the rotation angle θ then has density (1 − cos θ)/π on [0, π]. Drawn in float64 on the
    generator's device (or ``device``), then cast.
    """
    draw_device = generator.device if generator is not None else device
    quat = torch.randn(*shape, 4, generator=generator, dtype=torch.float64, device=draw_device)
    # A draw of exactly zero has probability 0; the clamp only protects the division.
    quat = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    return quaternion_to_matrix(quat).to(dtype=dtype, device=device if device is not None else draw_device)


def bounded_angle_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """(3, 3) float64 rotation about a uniformly random axis by an angle uniform in [0, ``max_angle``] radians.

    Draws, in this order, ``rng.standard_normal(3)`` (the axis) and ``rng.uniform(0, max_angle)`` (the angle);
    the synthetic pairs depend on that order. Rodrigues switches to its series below 1e-6 rad.
    """
    if not max_angle >= 0:
        raise ValueError(f"bounded_angle_rotation needs max_angle >= 0, got {max_angle}")
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return axis_angle_to_matrix(axis * rng.uniform(0.0, max_angle), eps=1e-6)


def uniform_euler_rotation(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    """(3, 3) float64 rotation R = Rz(a)·Ry(b)·Rx(c) (scipy's intrinsic "zyx"), with a, b, c drawn independently
    and uniformly in [−``max_angle``, ``max_angle``] radians by one ``rng.random(3)``.

    ``max_angle`` = π is Lepard's 4DMatch augmentation (Euler angles uniform in [0, 2π)³, the same distribution
    shifted by 2π). This is not the Haar measure (use :func:`uniform_rotation` for that).
    """
    from scipy.spatial.transform import Rotation

    if not 0.0 <= float(max_angle) <= math.pi:
        raise ValueError(f"uniform_euler_rotation needs 0 <= max_angle <= pi, got {max_angle}")
    return Rotation.from_euler("zyx", (rng.random(3) * 2.0 - 1.0) * float(max_angle)).as_matrix()


def orthonormalize(rot: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius) to each matrix (..., 3, 3): U·diag(1, 1, det(UVᵀ))·Vᵀ of its SVD.

    Computed in float64 and cast back. Use it on stored poses that are orthonormal only to ~1e-3.
    """
    _check_rot(rot, "orthonormalize")
    m = rot.to(torch.float64)
    u, _, vh = torch.linalg.svd(m)
    det = torch.det(u @ vh)
    diag = torch.ones(*m.shape[:-1], dtype=m.dtype, device=m.device)
    diag[..., 2] = det
    return ((u * diag[..., None, :]) @ vh).to(rot.dtype)
