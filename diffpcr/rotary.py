"""Volumetric rotary positional encoding Θ(p) (Lepard; docs/DIFFPCR.md §R4, paper Eq. att_12).

Positions are measured in voxels, v = p / s_vox. The d channels are split into three blocks [x | y | z] of
D = d/3 channels; inside the block of axis a, the channel pair (2k, 2k+1) is rotated in its plane by the angle
θ_{a,k} = v_a · ω_k with ω_k = base^(−2k/D), k = 0..D/2−1. Because every pair is a 2-D rotation by an angle
linear in the position, ⟨Θ(p)a, Θ(q)b⟩ = ⟨a, Θ(q − p)b⟩ depends only on q − p. The volume origin of the official
code cancels in that inner product and is therefore left out.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["RotaryEncoding", "check_rotary_dim", "rotary_encoding", "rotate", "apply_rotary"]


class RotaryEncoding(NamedTuple):
    """cos, sin: (B, N, d) per channel (each value repeated over its channel pair); no gradient."""

    cos: torch.Tensor
    sin: torch.Tensor


def check_rotary_dim(d: int) -> None:
    """ValueError unless d is divisible by 3 with an even block width d/3 (i.e. d divisible by 6)."""
    if d <= 0 or d % 3 != 0 or (d // 3) % 2 != 0:
        raise ValueError(f"rotary encoding needs a feature width divisible by 3 with d/3 even, got d = {d}")


@torch.no_grad()
def rotary_encoding(pos: torch.Tensor, d: int, voxel: float, base: float = 10000.0) -> RotaryEncoding:
    """Θ(p) as per-channel cos and sin.

    Args:
        pos: (B, N, 3) positions in metres (any float dtype; the encoding takes this dtype and device).
        d: feature width (d % 6 == 0).
        voxel: voxel size s_vox in metres (positions are divided by it).
        base: frequency base (10000).

    Returns:
        RotaryEncoding(cos (B, N, d), sin (B, N, d)); computed without gradient (as official).
    """
    check_rotary_dim(d)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"rotary_encoding expects positions (B, N, 3), got {tuple(pos.shape)}")
    if not voxel > 0:
        raise ValueError(f"rotary_encoding needs a positive voxel size, got {voxel}")
    block = d // 3
    k = torch.arange(block // 2, device=pos.device, dtype=pos.dtype)
    omega = torch.pow(torch.as_tensor(float(base), device=pos.device, dtype=pos.dtype), -2.0 * k / block)  # (D/2,)
    theta = (pos / voxel)[..., :, None] * omega  # (B, N, 3, D/2): axis a, frequency k
    theta = theta.repeat_interleave(2, dim=-1).flatten(-2)  # (B, N, d): [x block | y block | z block], pairs
    return RotaryEncoding(theta.cos(), theta.sin())


def rotate(x: torch.Tensor, enc: RotaryEncoding) -> torch.Tensor:
    """Apply Θ: (x_{2k}, x_{2k+1}) → (x_{2k} cos θ − x_{2k+1} sin θ, x_{2k+1} cos θ + x_{2k} sin θ).

    Args:
        x: (B, N, d) features; enc: RotaryEncoding of the same (B, N, d) shape.

    Returns:
        (B, N, d), differentiable in x.
    """
    if x.shape != enc.cos.shape:
        raise ValueError(f"rotate expects features {tuple(enc.cos.shape)} matching the encoding, got {tuple(x.shape)}")
    pairs = x.unflatten(-1, (-1, 2))  # (B, N, d/2, 2)
    partner = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)  # (−x_{2k+1}, x_{2k})
    return x * enc.cos.to(x.dtype) + partner * enc.sin.to(x.dtype)


def apply_rotary(x: torch.Tensor, pos: torch.Tensor, voxel: float, base: float = 10000.0) -> torch.Tensor:
    """Θ(p)·x for features x (B, N, d) at positions pos (B, N, 3) in metres; returns (B, N, d)."""
    if x.ndim != 3 or pos.shape[:-1] != x.shape[:-1]:
        raise ValueError(f"apply_rotary expects x (B, N, d) and pos (B, N, 3), got {tuple(x.shape)} and {tuple(pos.shape)}")
    return rotate(x, rotary_encoding(pos, x.shape[-1], voxel, base))
