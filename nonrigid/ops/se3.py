"""SO(3)/SE(3) helpers. Rotations act on row-vector points as ``points @ R.T + t``."""

from __future__ import annotations

import torch

__all__ = ["skew", "axis_angle_to_matrix"]


def skew(v: torch.Tensor) -> torch.Tensor:
    """[v]× for v: (..., 3) -> (..., 3, 3)."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )


def axis_angle_to_matrix(v: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """Rodrigues: R = I + (sinθ/θ)[v]× + ((1 − cosθ)/θ²)[v]×², θ = ‖v‖.

    v: (..., 3) axis-angle -> (..., 3, 3). Below θ = ``eps`` the coefficients use their Taylor
    series (1 − θ²/6 and 1/2 − θ²/24), so θ = 0 gives I with finite gradients (the reference
    divides by θ and returns NaN there).
    """
    if v.shape[-1] != 3:
        raise ValueError(f"axis-angle must be (..., 3), got {tuple(v.shape)}")
    theta_sq = (v * v).sum(-1)
    small = theta_sq < eps * eps
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1 - theta_sq / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24, (1 - torch.cos(theta)) / (theta * theta))
    k = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)
