"""The Neural Deformation Pyramid: m sequential per-level motion fields (Li & Harada, NeurIPS 2022).

Level i (0-based) encodes a point with ONE frequency f_i = 2^(i + 1 + k0),
γ_i(x) = [sin f x, cos f x, sin f y, cos f y, sin f z, cos f z] (no raw xyz, no π), feeds it to a
small ReLU MLP and predicts an axis-angle v and a translation τ (both × ``output_scale``); the level
moves the point by x' = R(v)·x + τ. Levels are composed coarse to fine on source points centred by
the source mean; the result is shifted by the target mean.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn

from nonrigid.types import Deformation

from .config import NDPConfig

__all__ = ["NDPLevel", "NeuralDeformationPyramid", "level_frequency", "encode", "rotate_axis_angle"]


def level_frequency(level: int, k0: int) -> float:
    """f_i = 2^(i + 1 + k0) of level ``level`` (0-based); k0 = -8 gives 1/128 ... 2 over 9 levels."""
    return 2.0 ** (level + 1 + k0)


def encode(points: torch.Tensor, frequency: float) -> torch.Tensor:
    """γ(x) for points: (P, 3) -> (P, 6) = [sin f x, cos f x, sin f y, cos f y, sin f z, cos f z]."""
    scaled = points * frequency  # (P, 3)
    # interleave per axis, as in the reference: (P, 3, 2) -> (P, 6)
    return torch.stack([torch.sin(scaled), torch.cos(scaled)], dim=-1).reshape(points.shape[0], 6)


def rotate_axis_angle(v: torch.Tensor, x: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """R(v)·x for axis-angle v: (P, 3) and points x: (P, 3) -> (P, 3), without building matrices.

    R(v)·x = x + a (v × x) + b (v (v·x) − θ² x), a = sinθ/θ, b = (1 − cosθ)/θ², θ = ‖v‖: the same
    Rodrigues formula as :func:`nonrigid.ops.se3.axis_angle_to_matrix` (Taylor series
    1 − θ²/6 and 1/2 − θ²/24 below θ = ``eps``, so θ = 0 has finite gradients) applied to the
    vector; the tests compare the two.
    """
    theta_sq = (v * v).sum(-1, keepdim=True)  # (P, 1)
    small = theta_sq < eps * eps
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1 - theta_sq / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24, (1 - torch.cos(theta)) / theta_sq.clamp_min(eps * eps))
    v_dot_x = (v * x).sum(-1, keepdim=True)  # (P, 1)
    return x + a * torch.linalg.cross(v, x, dim=-1) + b * (v * v_dot_x - theta_sq * x)


class NDPLevel(nn.Module):
    """One pyramid level: γ_f -> MLP -> (axis-angle, translation[, scale]) -> moved points.

    Parameters (depth 3, width 128, SE(3)): ``input`` Linear(6→128), ``hidden`` 2 × Linear(128→128),
    ``rot_head`` Linear(128→3), ``trans_head`` Linear(128→3): 34 694 in all.
    """

    def __init__(self, frequency: float, depth: int = 3, width: int = 128, motion: str = "se3",
                 output_scale: float = 0.001, rotation_eps: float = 1e-4) -> None:
        super().__init__()
        self.frequency = float(frequency)
        self.motion = motion
        self.output_scale = float(output_scale)
        self.rotation_eps = float(rotation_eps)
        self.input = nn.Linear(6, width)
        self.hidden = nn.ModuleList(nn.Linear(width, width) for _ in range(depth - 1))
        self.rot_head = nn.Linear(width, 3) if motion in ("se3", "sim3") else None
        self.trans_head = nn.Linear(width, 3)
        self.scale_head = nn.Linear(width, 1) if motion == "sim3" else None

    def reset_parameters(self, generator: Optional[torch.Generator] = None) -> None:
        """Xavier-uniform weight matrices and nn.Linear's default bias init U(±1/√fan_in), seeded."""
        for layer in self.modules():
            if isinstance(layer, nn.Linear):
                nn.init.xavier_uniform_(layer.weight, generator=generator)
                bound = 1.0 / math.sqrt(layer.in_features)
                nn.init.uniform_(layer.bias, -bound, bound, generator=generator)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """γ_i(points): (P, 3) -> (P, 6). Constant while a level's inputs are fixed, so callers may cache it."""
        return encode(points, self.frequency)

    def move(self, points: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """The level's motion of points: (P, 3) given their encoding code: (P, 6) -> (P, 3)."""
        if not torch.is_grad_enabled():
            return self._move_no_grad(points, code)
        h = torch.relu(self.input(code))
        for layer in self.hidden:
            h = torch.relu(layer(h))  # (P, width)
        trans = self.output_scale * self.trans_head(h)  # (P, 3)
        if self.motion == "flow":
            return points + trans
        rot = self.output_scale * self.rot_head(h)  # (P, 3) axis-angle
        moved = rotate_axis_angle(rot, points, self.rotation_eps)
        if self.motion == "sim3":
            moved = (1.0 + self.output_scale * self.scale_head(h)) * moved
        return moved + trans

    def _move_no_grad(self, points: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """:meth:`move` without autograd (warping a dense mesh): the same products with the ReLUs in place and the
        heads as one (width → 3, 6 or 7) product (with larger chunks, ``bench --only ndp_warp`` times both)."""
        h = torch.addmm(self.input.bias, code, self.input.weight.t()).relu_()
        for layer in self.hidden:
            h = torch.addmm(layer.bias, h, layer.weight.t()).relu_()
        heads = [self.trans_head] + [head for head in (self.rot_head, self.scale_head) if head is not None]
        out = torch.addmm(torch.cat([head.bias for head in heads]), h,
                          torch.cat([head.weight for head in heads]).t()).mul_(self.output_scale)
        if self.motion == "flow":
            return points + out
        moved = rotate_axis_angle(out[:, 3:6], points, self.rotation_eps)
        if self.motion == "sim3":
            moved = (1.0 + out[:, 6:7]) * moved
        return moved + out[:, :3]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (P, 3) -> (P, 3), x' = R(v)·x + τ (SE(3)); see :meth:`move`."""
        return self.move(points, self.encode(points))


class NeuralDeformationPyramid(Deformation):
    """m NDP levels composed coarse → fine; warps any (P, 3) points from the source to the target frame.

    ``src_mean`` and ``tgt_mean`` are buffers, so ``save``/``load`` restore the centring.
    ``init_kwargs()`` is the plain config dict: ``NeuralDeformationPyramid(**init_kwargs())``
    rebuilds an identically shaped (untrained) pyramid.
    """

    def __init__(self, config: NDPConfig | dict | None = None, **fields) -> None:
        super().__init__()
        if config is None:
            config = NDPConfig(**fields)
        elif isinstance(config, dict):
            config = NDPConfig(**{**config, **fields})
        elif fields:
            config = config.replace(**fields)
        self.config = config
        self.levels = nn.ModuleList(
            NDPLevel(level_frequency(i, config.k0), config.depth, config.width, config.motion,
                     config.output_scale, config.rotation_eps)
            for i in range(config.levels)
        )
        self.register_buffer("src_mean", torch.zeros(3))
        self.register_buffer("tgt_mean", torch.zeros(3))
        self.reset_parameters(None)

    def reset_parameters(self, generator: Optional[torch.Generator] = None) -> None:
        """Re-initialise every level (Xavier-uniform weights, default bias init) from ``generator``."""
        for level in self.levels:
            level.reset_parameters(generator)

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    def init_kwargs(self) -> dict:
        return self.config.to_dict()

    def set_trainable(self, level: Optional[int]) -> None:
        """requires_grad only on level ``level``'s parameters (None freezes every level)."""
        for i, lvl in enumerate(self.levels):
            lvl.requires_grad_(i == level)

    def warp_levels(self, x: torch.Tensor, upto: Optional[int] = None, start: int = 0) -> torch.Tensor:
        """Apply levels ``start .. upto-1`` to centred points x: (P, 3) -> (P, 3) (centred space).

        ``upto=None`` means every level. No centring and no chunking: the optimiser's path.
        """
        upto = self.num_levels if upto is None else upto
        if not 0 <= start <= upto <= self.num_levels:
            raise ValueError(f"levels {start}..{upto} outside 0..{self.num_levels}")
        for level in self.levels[start:upto]:
            x = level(x)
        return x

    def _param_like(self) -> torch.Tensor:
        return self.src_mean

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        """Warp any points: (P, 3) -> (P, 3) in the target frame, x⁽ᵐ⁾ + tgt_mean.

        Computed on the pyramid's device and dtype in chunks of ``config.warp_chunk`` points (a
        million points never build a million × width activation at once); returned on the
        input's device and dtype. Gradients flow when grad mode is on.
        """
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (P, 3), got {tuple(points.shape)}")
        like = self._param_like()
        out_dtype = points.dtype if points.is_floating_point() else like.dtype
        x = points.to(device=like.device, dtype=like.dtype)
        chunk = self.config.warp_chunk
        pieces = [self.warp_levels(x[s:s + chunk] - self.src_mean) + self.tgt_mean
                  for s in range(0, x.shape[0], chunk)]
        warped = torch.cat(pieces) if pieces else x.new_zeros(0, 3)
        return warped.to(device=points.device, dtype=out_dtype)
