"""Ground-truth matching matrix E⁰ at the coarse nodes (docs/DIFFPCR.md §R9, Lepard's 4DMatch supervision).

1. Coarse GT flow f(c): IDW of the dense ``s2t_flow`` over the k = 3 nearest dense source points (w = 1/d with
   d ≥ 1e-10, no radius: ``nonrigid.flow.idw_interpolate(radius=None)``).
2. Warp c' = R(c + f) + t (4DMatch convention R·(s + flow) + t ≈ target).
3. E⁰[i, j] = 1 where warped source node i and target node j are mutual nearest neighbours (among valid nodes)
   closer than ``radius`` (0.024 m for the 0.04 m coarse grid), else 0; padded rows and columns are 0.
"""

from __future__ import annotations

from typing import Sequence, Union

import torch

from nonrigid.flow import idw_interpolate

__all__ = ["coarse_gt_flow", "gt_warp", "mutual_nn_matrix", "coarse_gt_matrix"]

Dense = Union[torch.Tensor, Sequence[torch.Tensor]]


def _split(dense: Dense, lengths, b: int, name: str) -> list[torch.Tensor]:
    if isinstance(dense, torch.Tensor):
        if dense.ndim != 3 or dense.shape[0] != b or dense.shape[-1] != 3:
            raise ValueError(f"{name} should be (B={b}, P, 3) or a list of (P_b, 3), got {tuple(dense.shape)}")
        if lengths is None:
            return list(dense)
        return [dense[i, : int(lengths[i])] for i in range(b)]
    items = list(dense)
    if len(items) != b:
        raise ValueError(f"{name}: expected {b} clouds, got {len(items)}")
    for x in items:
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"{name}: each cloud should be (P_b, 3), got {tuple(x.shape)}")
    return items


def coarse_gt_flow(
    src_nodes: torch.Tensor,
    src_mask: torch.Tensor,
    dense_src: Dense,
    s2t_flow: Dense,
    dense_lengths=None,
    k: int = 3,
    min_dist: float = 1e-10,
) -> torch.Tensor:
    """GT flow at the coarse source nodes.

    Args:
        src_nodes: (B, N, 3) coarse source nodes; src_mask: (B, N) bool (True = valid).
        dense_src: dense source points, a list of (P_b, 3) or a padded (B, P, 3) with ``dense_lengths`` (B,).
        s2t_flow: the dense flow, same layout as ``dense_src``.
        k: IDW neighbours; min_dist: IDW distance floor.

    Returns:
        (B, N, 3) flow, zeros at padded nodes.
    """
    if src_nodes.ndim != 3 or src_nodes.shape[-1] != 3 or src_mask.shape != src_nodes.shape[:2]:
        raise ValueError(f"coarse_gt_flow expects src_nodes (B, N, 3) and src_mask (B, N), got "
                         f"{tuple(src_nodes.shape)} and {tuple(src_mask.shape)}")
    b = src_nodes.shape[0]
    pts = _split(dense_src, dense_lengths, b, "dense_src")
    flows = _split(s2t_flow, dense_lengths, b, "s2t_flow")
    out = torch.zeros_like(src_nodes)
    for i in range(b):
        if pts[i].shape != flows[i].shape:
            raise ValueError(f"dense_src and s2t_flow of element {i} differ: {tuple(pts[i].shape)} vs {tuple(flows[i].shape)}")
        f = idw_interpolate(src_nodes[i], pts[i].to(src_nodes), flows[i].to(src_nodes), k=k, radius=None,
                            min_dist=min_dist)
        out[i] = torch.where(src_mask[i][:, None], f, torch.zeros_like(f))
    return out


def gt_warp(src_nodes: torch.Tensor, flow: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """c' = R(c + f) + t: nodes (B, N, 3), flow (B, N, 3), rot (B, 3, 3), trans (B, 3) → (B, N, 3)."""
    b = src_nodes.shape[0]
    if flow.shape != src_nodes.shape or rot.shape != (b, 3, 3) or trans.shape != (b, 3):
        raise ValueError(f"gt_warp expects nodes/flow (B, N, 3), rot (B, 3, 3), trans (B, 3), got "
                         f"{tuple(src_nodes.shape)}, {tuple(flow.shape)}, {tuple(rot.shape)}, {tuple(trans.shape)}")
    return (src_nodes + flow) @ rot.transpose(1, 2).to(src_nodes) + trans[:, None, :].to(src_nodes)


def mutual_nn_matrix(
    src: torch.Tensor, tgt: torch.Tensor, src_mask: torch.Tensor, tgt_mask: torch.Tensor, radius: float
) -> torch.Tensor:
    """(B, N, M) {0, 1} matrix of mutual nearest neighbours (among valid points) closer than ``radius``.

    Args:
        src: (B, N, 3); tgt: (B, M, 3); src_mask (B, N), tgt_mask (B, M) bool; radius in metres.

    Returns:
        (B, N, M) in src's dtype. Exact distance ties are broken towards the lower index.
    """
    if src.ndim != 3 or tgt.ndim != 3 or src.shape[0] != tgt.shape[0] or src.shape[-1] != 3 or tgt.shape[-1] != 3:
        raise ValueError(f"mutual_nn_matrix expects (B, N, 3) and (B, M, 3), got {tuple(src.shape)} and {tuple(tgt.shape)}")
    b, n, _ = src.shape
    m = tgt.shape[1]
    if src_mask.shape != (b, n) or tgt_mask.shape != (b, m):
        raise ValueError(f"mutual_nn_matrix expects masks {(b, n)} and {(b, m)}, got {tuple(src_mask.shape)} and "
                         f"{tuple(tgt_mask.shape)}")
    out = torch.zeros(b, n, m, dtype=src.dtype, device=src.device)
    if n == 0 or m == 0:
        return out
    valid = src_mask[:, :, None] & tgt_mask[:, None, :]
    diff = src[:, :, None, :] - tgt[:, None, :, :]
    sq = (diff * diff).sum(-1)  # (B, N, M), exact differences
    sq = torch.where(valid, sq, torch.full_like(sq, float("inf")))
    row_nn = sq.argmin(2)  # (B, N)
    col_nn = sq.argmin(1)  # (B, M)
    rows = torch.arange(n, device=src.device)[None, :, None]
    cols = torch.arange(m, device=src.device)[None, None, :]
    mutual = (row_nn[:, :, None] == cols) & (col_nn[:, None, :] == rows)
    keep = mutual & valid & (sq < float(radius) ** 2)
    return torch.where(keep, torch.ones_like(out), out)


def coarse_gt_matrix(
    src_nodes: torch.Tensor,
    tgt_nodes: torch.Tensor,
    src_mask: torch.Tensor,
    tgt_mask: torch.Tensor,
    dense_src: Dense,
    s2t_flow: Dense,
    rot: torch.Tensor,
    trans: torch.Tensor,
    radius: float = 0.024,
    dense_lengths=None,
    k: int = 3,
    min_dist: float = 1e-10,
) -> torch.Tensor:
    """E⁰ (B, N, M) in {0, 1}: mutual NN of R(c + f) + t and the target nodes within ``radius`` (see module doc).

    Args:
        src_nodes (B, N, 3), tgt_nodes (B, M, 3), src_mask (B, N), tgt_mask (B, M): the coarse nodes;
        dense_src, s2t_flow: dense source points and their GT flow (lists of (P_b, 3) or padded with
        ``dense_lengths``); rot (B, 3, 3), trans (B, 3): the GT rigid part; radius in metres.
    For rigid data pass a zero flow.
    """
    flow = coarse_gt_flow(src_nodes, src_mask, dense_src, s2t_flow, dense_lengths, k, min_dist)
    warped = gt_warp(src_nodes, flow, rot, trans)
    return mutual_nn_matrix(warped, tgt_nodes, src_mask, tgt_mask, radius)
