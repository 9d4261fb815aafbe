"""Attention layers with rotary positional encoding (Lepard's geometry attention; docs/DIFFPCR.md §R5, paper
Eq. att_12).

One layer L(f, g) updates features f (B, N, d) from a source g (B, M, d):
    q = Θ(p) W_q f,   k = Θ(p') W_k g,   v = W_v g          (rotation on the full d-vector, then the head split)
    α = softmax_j(q_i · k_j / √(d/H)) per head, padded keys excluded
    m = LN(W_merge concat_h(Σ_j α_ij v_j));  m = LN(MLP([f ‖ m]));  f ← f + m
with MLP = Linear(2d→2d) – ReLU – Linear(2d→d), no biases, Xavier-uniform init: 10d² + 4d parameters. The
per-head scale √(d/H) and the two-layer MLP are the official ones (the paper writes √d and "three-layer MLP";
§R12 #10): kept so that the official weights load.

Self layer: f ← L(f, f) for each cloud; cross layer: src ← L(src, tgt), then tgt ← L(tgt, updated src). Source
and target share a layer's weights.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .rotary import RotaryEncoding, rotate

__all__ = ["AttentionLayer", "InterleavedTransformer"]


class AttentionLayer(nn.Module):
    """One geometry-attention layer; see the module docstring for the equations."""

    def __init__(self, d: int, n_heads: int):
        super().__init__()
        if d % n_heads != 0:
            raise ValueError(f"AttentionLayer needs d divisible by n_heads, got d = {d}, n_heads = {n_heads}")
        self.d, self.n_heads = int(d), int(n_heads)
        self.q_proj = nn.Linear(d, d, bias=False)
        self.k_proj = nn.Linear(d, d, bias=False)
        self.v_proj = nn.Linear(d, d, bias=False)
        self.merge = nn.Linear(d, d, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d, 2 * d, bias=False), nn.ReLU(), nn.Linear(2 * d, d, bias=False))
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(
        self,
        x: torch.Tensor,
        source: torch.Tensor,
        x_pe: Optional[RotaryEncoding] = None,
        source_pe: Optional[RotaryEncoding] = None,
        source_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Update x from source.

        Args:
            x: (B, N, d) features being updated; source: (B, M, d) features attended to.
            x_pe, source_pe: rotary encodings of their positions ((B, N, d) and (B, M, d) cos/sin), or None
                for no positional encoding (then both must be None).
            source_mask: (B, M) bool, True = valid key; None = all valid. A query whose keys are all padded
                receives a zero message (no NaN, in the forward or the backward).

        Returns:
            (B, N, d) updated features x + m.
        """
        if x.ndim != 3 or source.ndim != 3 or x.shape[0] != source.shape[0] or x.shape[-1] != self.d \
                or source.shape[-1] != self.d:
            raise ValueError(f"AttentionLayer(d={self.d}) expects x (B, N, {self.d}) and source (B, M, {self.d}), got "
                             f"{tuple(x.shape)} and {tuple(source.shape)}")
        b, n, _ = x.shape
        m_len = source.shape[1]
        h, dh = self.n_heads, self.d // self.n_heads
        q = self.q_proj(x)
        k = self.k_proj(source)
        v = self.v_proj(source)
        if (x_pe is None) != (source_pe is None):
            raise ValueError("AttentionLayer needs both positional encodings or neither")
        if x_pe is not None:
            q = rotate(q, x_pe)  # rotation of the full d-vector before the head split (§R5)
            k = rotate(k, source_pe)
        q = q.view(b, n, h, dh).transpose(1, 2)  # (B, H, N, dh)
        k = k.view(b, m_len, h, dh).transpose(1, 2)  # (B, H, M, dh)
        v = v.view(b, m_len, h, dh).transpose(1, 2)
        bias = None
        if source_mask is not None:
            if source_mask.shape != (b, m_len):
                raise ValueError(f"AttentionLayer expects source_mask {(b, m_len)}, got {tuple(source_mask.shape)}")
            any_ok = source_mask.any(1)  # (B,)
            # An element with no valid key attends uniformly (finite, no NaN) and its message is zeroed below.
            keep = source_mask | ~any_ok[:, None]
            bias = torch.zeros(b, 1, 1, m_len, dtype=q.dtype, device=q.device)
            bias = bias.masked_fill(~keep[:, None, None, :], float("-inf"))  # padded keys → −inf
        # softmax(q·k/√(d/H) + bias)·v per head (the fused kernel's default scale is 1/√dh)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, H, N, dh)
        if source_mask is not None:
            out = out * any_ok[:, None, None, None].to(out.dtype)
        out = out.transpose(1, 2).reshape(b, n, self.d)
        message = self.norm1(self.merge(out))
        message = self.norm2(self.mlp(torch.cat([x, message], dim=-1)))
        return x + message


class InterleavedTransformer(nn.Module):
    """A stack of self and cross attention layers, each with its own weights, shared by source and target.

    Args:
        d: feature width; n_heads: attention heads.
        layer_types: sequence of "self" and "cross" (e.g. ["self", "cross"] * 3 for the denoiser).
    """

    def __init__(self, d: int, n_heads: int, layer_types: Sequence[str]):
        super().__init__()
        bad = [t for t in layer_types if t not in ("self", "cross")]
        if bad:
            raise ValueError(f"InterleavedTransformer layer types must be 'self' or 'cross', got {list(layer_types)}")
        self.layer_types = list(layer_types)
        self.layers = nn.ModuleList(AttentionLayer(d, n_heads) for _ in self.layer_types)

    def forward(
        self,
        src: torch.Tensor,
        tgt: torch.Tensor,
        src_pe: Optional[RotaryEncoding] = None,
        tgt_pe: Optional[RotaryEncoding] = None,
        src_mask: Optional[torch.Tensor] = None,
        tgt_mask: Optional[torch.Tensor] = None,
        step_bias: Optional[torch.Tensor] = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the layers.

        Args:
            src: (B, N, d), tgt: (B, M, d) features; src_pe, tgt_pe: their rotary encodings (or None);
            src_mask: (B, N), tgt_mask: (B, M) bool, True = valid (None = all valid).
            step_bias: optional (B, d) vector added to both streams before every layer (the timestep embedding
                of the denoiser, §R12 #1).

        Returns:
            (src, tgt) updated features, (B, N, d) and (B, M, d).
        """
        for kind, layer in zip(self.layer_types, self.layers):
            if step_bias is not None:
                src = src + step_bias[:, None, :]
                tgt = tgt + step_bias[:, None, :]
            if kind == "self":
                src = layer(src, src, src_pe, src_pe, src_mask)
                tgt = layer(tgt, tgt, tgt_pe, tgt_pe, tgt_mask)
            else:
                src = layer(src, tgt, src_pe, tgt_pe, tgt_mask)
                tgt = layer(tgt, src, tgt_pe, src_pe, src_mask)
        return src, tgt
