"""The denoising module g_θ (paper Algorithm 1; docs/DIFFPCR.md §R8, §R12 #1, #2, #13).

One call, with the backbone's coarse nodes P̂, Q̂ and raw features F_s, F_t fixed for the pair:
  1. E^t is masked on a COPY (padded entries excluded; the caller's tensor is never modified, §R12 #13);
  2. Ẽ = Sinkhorn(φ(E^t)), dustbin dropped, φ = identity in training and sampling alike (§R12 #2; the log-domain
     Sinkhorn accepts any real input). ``compat_official`` uses φ = sigmoid in training only, as shipped;
  3. (R, t) = soft Procrustes on the top-K entries of Ẽ with the condition-number gate;
  4. P̂' = R P̂ + t (rigid warp, also for deformable data; target unchanged);
  5. Θ(P̂'), Θ(Q̂);
  6. an interleaved self/cross transformer (``n_layers``, paper 6) on (F_s, F_t) with those encodings; with
     ``use_timestep`` a sinusoidal embedding of t (width d) → Linear–SiLU–Linear is added to both streams before
     each layer (paper g_θ(E^t, t, C); the official network ignores t, §R12 #1);
  7. logits S = ⟨Θ(P̂')W_P f, Θ(Q̂)W_Q g⟩/√d with the denoiser's own projections;
  8. Ê_0 = Sinkhorn(S), dustbin dropped, in [0, 1].
E^t reaches Ê_0 only through the rigid fit, which feeds a gradient-free positional encoding: steps 1–4 run
without gradient. The two Sinkhorn projections share one dustbin parameter (as the official code, which calls
its matching head's ``bin_score`` for both).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from .config import DenoiserConfig
from .lepard import check_coarse
from .matching import MatchingHead
from .rotary import check_rotary_dim, rotary_encoding
from .sinkhorn import log_sinkhorn
from .soft_procrustes import soft_procrustes, warp_points
from .transformer import InterleavedTransformer
from .types import CoarseFeatures

__all__ = ["DenoiserOutput", "Denoiser", "timestep_embedding", "denoiser_layer_types"]


class DenoiserOutput(NamedTuple):
    """e0_hat: (B, N, M) Ê_0 in [0, 1], 0 at padding; rot (B, 3, 3), trans (B, 3): the gated rigid fit of
    Sinkhorn(E^t) used to warp P̂; degenerate: (B,) bool, True where that fit was replaced by (I, 0)."""

    e0_hat: torch.Tensor
    rot: torch.Tensor
    trans: torch.Tensor
    degenerate: torch.Tensor


def timestep_embedding(t: torch.Tensor, dim: int, base: float = 10000.0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Sinusoidal embedding [sin(t ω_k) ‖ cos(t ω_k)], ω_k = base^(−k/(dim/2 − 1)), k = 0..dim/2−1.

    Args:
        t: (B,) integer or float timesteps; dim: even width (≥ 4).

    Returns:
        (B, dim) in ``dtype`` on t's device.
    """
    if t.ndim != 1:
        raise ValueError(f"timestep_embedding expects t (B,), got {tuple(t.shape)}")
    if dim % 2 != 0 or dim < 4:
        raise ValueError(f"timestep_embedding needs an even width >= 4, got {dim}")
    half = dim // 2
    k = torch.arange(half, device=t.device, dtype=torch.float64)
    freqs = torch.exp(-math.log(base) * k / (half - 1))  # (half,)
    angles = t.to(torch.float64)[:, None] * freqs[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).to(dtype)


def denoiser_layer_types(n_layers: int) -> list[str]:
    """["self", "cross", "self", …] of length n_layers."""
    if n_layers < 1:
        raise ValueError(f"the denoiser needs at least one layer, got n_layers = {n_layers}")
    return ["self" if i % 2 == 0 else "cross" for i in range(n_layers)]


class Denoiser(nn.Module):
    """g_θ(E^t, t, C). ``forward(e_t (B, N, M), t (B,) long, coarse: CoarseFeatures) -> DenoiserOutput``."""

    def __init__(self, cfg: DenoiserConfig):
        super().__init__()
        check_rotary_dim(cfg.feature_dim)
        self.cfg = cfg
        d = cfg.feature_dim
        self.transformer = InterleavedTransformer(d, cfg.n_heads, denoiser_layer_types(cfg.n_layers))
        self.matching = MatchingHead(d, cfg.sinkhorn_iters, cfg.dustbin_init, cfg.compat_official)
        if cfg.use_timestep:
            self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
            # Zero last layer: a fresh network starts as the unconditioned (official) one and learns to use t.
            nn.init.zeros_(self.time_mlp[2].weight)
            nn.init.zeros_(self.time_mlp[2].bias)
        else:
            self.time_mlp = None

    def project_input(self, e_t: torch.Tensor, src_mask: torch.Tensor, tgt_mask: torch.Tensor) -> torch.Tensor:
        """Ẽ = Sinkhorn(φ(E^t)) (Algorithm 1 line 1) on a masked copy of E^t: (B, N, M) → (B, N, M)."""
        valid = src_mask[:, :, None] & tgt_mask[:, None, :]
        x = torch.where(valid, e_t, torch.full_like(e_t, float("-inf")))  # a new tensor: E^t is never modified
        if self.cfg.compat_official and self.training:
            x = torch.sigmoid(x)  # official training-only input map (§R12 #2)
        return log_sinkhorn(x, self.matching.sinkhorn.dustbin.detach(), src_mask, tgt_mask, self.cfg.sinkhorn_iters)

    def forward(self, e_t: torch.Tensor, t: torch.Tensor, coarse: CoarseFeatures) -> DenoiserOutput:
        c = self.cfg
        d = c.feature_dim
        check_coarse(coarse, d, "Denoiser")
        b, n = coarse.src_mask.shape
        m = coarse.tgt_mask.shape[1]
        if e_t.shape != (b, n, m):
            raise ValueError(f"Denoiser expects e_t {(b, n, m)} for these coarse nodes, got {tuple(e_t.shape)}")
        if t.shape != (b,):
            raise ValueError(f"Denoiser expects t (B,) = {(b,)}, got {tuple(t.shape)}")

        with torch.no_grad():
            e_proj = self.project_input(e_t.to(coarse.src_feats.dtype), coarse.src_mask, coarse.tgt_mask)
            fit = soft_procrustes(e_proj, coarse.src_points, coarse.tgt_points, coarse.src_mask, coarse.tgt_mask,
                                  c.max_condition_num, c.topk_sample_rate, c.procrustes_weight_eps)
            warped = warp_points(coarse.src_points, fit.rot, fit.trans)  # P̂' = R P̂ + t
            src_pe = rotary_encoding(warped, d, c.rotary_voxel, c.rotary_base)
            tgt_pe = rotary_encoding(coarse.tgt_points, d, c.rotary_voxel, c.rotary_base)

        step_bias = None
        if self.time_mlp is not None:
            step_bias = self.time_mlp(timestep_embedding(t, d, c.timestep_base, coarse.src_feats.dtype))  # (B, d)
        src, tgt = self.transformer(coarse.src_feats, coarse.tgt_feats, src_pe, tgt_pe,
                                    coarse.src_mask, coarse.tgt_mask, step_bias)
        out = self.matching(src, tgt, src_pe, tgt_pe, coarse.src_mask, coarse.tgt_mask)
        return DenoiserOutput(out.matrix, fit.rot, fit.trans, fit.degenerate)
