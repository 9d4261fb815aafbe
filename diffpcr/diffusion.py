"""Gaussian diffusion over matching matrices and the DDIM sampler (paper Eqs. matrix_reparam, eps_est_new,
ddim_sampling_new, sigma_t_new and Algorithm 3; docs/DIFFPCR.md §R9, §R12 #3, #4).

Index convention: t = 0..T−1 in code (1..T in the paper). Cosine schedule (Nichol & Dhariwal):
g(τ) = cos²(((τ/T) + s)/(1 + s) · π/2), β_t = min(1 − g(t+1)/g(t), max_beta), ᾱ_t = Π_{k≤t}(1 − β_k).

DDIM step t → n with Ê_0 = g_θ(E^t):
    ε̂ = (E^t − √ᾱ_t Ê_0)/√(1 − ᾱ_t)
    σ = η √((1 − ᾱ_n)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_n)
    E^n = √ᾱ_n Ê_0 + √(1 − ᾱ_n − σ²) ε̂ + σ z,   z ~ N(0, I), z = 0 at the last step (paper; the official code
    draws z at every step, §R12 #4: ``noise_at_last=True``).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import torch

__all__ = ["CosineSchedule", "q_sample", "sample_timesteps", "timestep_pairs", "ddim_step", "DDIMResult",
           "ddim_sample"]


class CosineSchedule:
    """Cosine noise schedule; ``betas`` and ``alphas_cumprod`` are (T,) float64 CPU tensors.

    Args:
        num_steps: T (1000); s: offset (0.008); max_beta: clip of β_t (0.999).
    """

    def __init__(self, num_steps: int = 1000, s: float = 0.008, max_beta: float = 0.999):
        if int(num_steps) < 2:
            raise ValueError(f"CosineSchedule needs at least 2 steps, got {num_steps}")
        self.num_steps = int(num_steps)
        self.s = float(s)
        self.max_beta = float(max_beta)
        tau = torch.arange(self.num_steps + 1, dtype=torch.float64)
        g = torch.cos(((tau / self.num_steps) + self.s) / (1 + self.s) * math.pi / 2) ** 2
        self.betas = (1 - g[1:] / g[:-1]).clamp(0.0, self.max_beta)  # (T,)
        self.alphas_cumprod = torch.cumprod(1 - self.betas, dim=0)  # (T,) ᾱ_t

    @classmethod
    def from_config(cls, cfg) -> "CosineSchedule":
        """From a ``DiffusionConfig``."""
        return cls(cfg.num_steps, cfg.cosine_s, cfg.max_beta)

    def alpha_bar(self, t: torch.Tensor | int, like: Optional[torch.Tensor] = None) -> torch.Tensor:
        """ᾱ_t for integer t (a tensor of any shape, or an int), on like's device and dtype when given."""
        if isinstance(t, torch.Tensor):
            if t.dtype.is_floating_point or t.dtype == torch.bool:
                raise ValueError(f"alpha_bar expects integer timesteps, got dtype {t.dtype}")
            # Range check on CPU only (on an accelerator it would be a host sync on every training step).
            if t.device.type == "cpu" and (bool((t < 0).any()) or bool((t >= self.num_steps).any())):
                raise ValueError(f"timesteps must lie in [0, {self.num_steps - 1}]")
            out = self.alphas_cumprod.to(t.device)[t]
        else:
            if not 0 <= int(t) < self.num_steps:
                raise ValueError(f"timestep must lie in [0, {self.num_steps - 1}], got {t}")
            out = self.alphas_cumprod[int(t)]
        if like is not None:
            out = out.to(device=like.device, dtype=like.dtype)
        return out


def q_sample(e0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, schedule: CosineSchedule) -> torch.Tensor:
    """Forward process E^t = √ᾱ_t E⁰ + √(1 − ᾱ_t) ε (paper Eq. matrix_reparam), one t per batch element.

    Args:
        e0: (B, N, M) clean matrices (GT in {0, 1}); t: (B,) int64 timesteps in [0, T−1] (or a 0-dim tensor for
            one t shared by the batch); noise: ε, same shape as e0; schedule: the CosineSchedule.

    Returns:
        (B, N, M) in e0's dtype.
    """
    if noise.shape != e0.shape:
        raise ValueError(f"q_sample expects noise of shape {tuple(e0.shape)}, got {tuple(noise.shape)}")
    if t.ndim == 0:
        t = t.expand(e0.shape[0])
    if t.ndim != 1 or t.shape[0] != e0.shape[0]:
        raise ValueError(f"q_sample expects t of shape ({e0.shape[0]},), got {tuple(t.shape)}")
    a = schedule.alpha_bar(t).to(device=e0.device, dtype=torch.float64)  # (B,)
    shape = (-1,) + (1,) * (e0.ndim - 1)
    return (a.sqrt().view(shape).to(e0.dtype) * e0 + (1 - a).sqrt().view(shape).to(e0.dtype) * noise)


def sample_timesteps(batch: int, schedule: CosineSchedule, per_sample: bool = True,
                     generator: Optional[torch.Generator] = None, device=None) -> torch.Tensor:
    """Training timesteps t ~ U{0..T−1}: (B,) int64, one per element (paper, §R12 #12) or one repeated."""
    num = batch if per_sample else 1
    t = torch.randint(0, schedule.num_steps, (num,), generator=generator,
                      device=generator.device if generator is not None else device)
    return (t if per_sample else t.expand(batch)).to(device if device is not None else t.device)


def timestep_pairs(steps: int, num_steps: int = 1000, start: Optional[int] = None) -> list[tuple[int, int]]:
    """DDIM subsequence: τ = int(linspace(0, start, S+1)) reversed, as consecutive (t, t_next) pairs.

    Args:
        steps: S ≥ 1 denoiser calls; num_steps: T; start: τ_0, the first timestep (default T−1).

    Returns:
        S pairs, e.g. S = 20, T = 1000: (999, 949), (949, 899), …, (49, 0); S = 1: [(999, 0)]. The floor is
        taken in exact integer arithmetic (k·start // S), which equals the official float linspace + int().
    """
    start = num_steps - 1 if start is None else int(start)
    if not 0 < start < num_steps:
        raise ValueError(f"timestep_pairs needs 0 < start <= {num_steps - 1}, got {start}")
    if not 1 <= int(steps) <= start:
        raise ValueError(f"timestep_pairs needs 1 <= steps <= {start}, got {steps}")
    taus = [(k * start) // steps for k in range(steps + 1)][::-1]
    return list(zip(taus[:-1], taus[1:]))


def ddim_step(
    e_t: torch.Tensor,
    e0_hat: torch.Tensor,
    t: int,
    t_next: int,
    eta: float,
    schedule: CosineSchedule,
    generator: Optional[torch.Generator] = None,
    last: bool = False,
) -> torch.Tensor:
    """One DDIM update E^t → E^{t_next} (paper Eqs. eps_est_new, ddim_sampling_new, sigma_t_new).

    Args:
        e_t: (B, N, M) current state; e0_hat: (B, N, M) the denoiser's Ê_0; t > t_next ≥ 0 integer timesteps;
        eta: η ∈ [0, 1]; generator: for z (only drawn when σ > 0 and not ``last``); last: z = 0.

    Returns:
        (B, N, M) E^{t_next} in e_t's dtype.
    """
    if e_t.shape != e0_hat.shape:
        raise ValueError(f"ddim_step expects e_t and e0_hat of one shape, got {tuple(e_t.shape)} and {tuple(e0_hat.shape)}")
    if not 0 <= int(t_next) < int(t):
        raise ValueError(f"ddim_step needs 0 <= t_next < t, got t = {t}, t_next = {t_next}")
    a_t = float(schedule.alpha_bar(int(t)))
    a_n = float(schedule.alpha_bar(int(t_next)))
    eps_hat = (e_t - math.sqrt(a_t) * e0_hat) / math.sqrt(1 - a_t)
    sigma = float(eta) * math.sqrt((1 - a_n) / (1 - a_t)) * math.sqrt(max(0.0, 1 - a_t / a_n))
    out = math.sqrt(a_n) * e0_hat + math.sqrt(max(0.0, 1 - a_n - sigma ** 2)) * eps_hat
    if sigma > 0 and not last:
        z = torch.randn(e_t.shape, generator=generator, dtype=e_t.dtype, device=e_t.device)
        out = out + sigma * z
    return out


class DDIMResult(NamedTuple):
    """e0_hat: the last Ê_0 (paper Algorithm 3's output), (B, N, M); state: the final E^0 of the chain
    (≈ √ᾱ_0 Ê_0); trajectory: the Ê_0 of every step, in order, when requested (else None)."""

    e0_hat: torch.Tensor
    state: torch.Tensor
    trajectory: Optional[tuple]


def ddim_sample(
    denoise_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    e_init: torch.Tensor,
    steps: int,
    eta: float,
    schedule: CosineSchedule,
    generator: Optional[torch.Generator] = None,
    start_step: Optional[int] = None,
    return_trajectory: bool = False,
    noise_at_last: bool = False,
) -> DDIMResult:
    """Reverse sampling (paper Algorithm 3) with S = ``steps`` denoiser calls.

    Args:
        denoise_fn: (e_t (B, N, M), t (B,) int64) → Ê_0 (B, N, M); e.g. ``lambda e, t: denoiser(e, t, coarse).e0_hat``.
        e_init: (B, N, M) E^T: Gaussian noise (``init = "gaussian"``) or the backbone's matrix (``"backbone"``,
            §R12 #3); the caller draws or computes it.
        steps: S; eta: η (0 = deterministic DDIM); schedule: CosineSchedule;
        generator: for the σz terms; start_step: τ_0 (None = T−1); return_trajectory: keep every Ê_0;
        noise_at_last: also add σz at the last step (official code, §R12 #4); off = paper (z_1 = 0).

    Returns:
        DDIMResult(e0_hat = last Ê_0, state = final E^0, trajectory).
    """
    if e_init.ndim != 3:
        raise ValueError(f"ddim_sample expects e_init (B, N, M), got {tuple(e_init.shape)}")
    pairs = timestep_pairs(steps, schedule.num_steps, start_step)
    x = e_init
    e0_hat = None
    traj = []
    from nonrigid.progress import bar  # a bar only where the caller enabled them (run, demo)

    for i, (t, t_next) in enumerate(bar(pairs, desc="match (diffusion steps)", unit="step")):
        t_vec = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        e0_hat = denoise_fn(x, t_vec)
        if e0_hat.shape != x.shape:
            raise ValueError(f"denoise_fn returned {tuple(e0_hat.shape)} for a state {tuple(x.shape)}")
        if return_trajectory:
            traj.append(e0_hat)
        last = i == len(pairs) - 1
        x = ddim_step(x, e0_hat, t, t_next, eta, schedule, generator, last=last and not noise_at_last)
    return DDIMResult(e0_hat, x, tuple(traj) if return_trajectory else None)
