"""NDP losses: pure functions of point tensors.

- :func:`chamfer_l1`: the reference's L1 chamfer, (1/|X|)Σ min‖x − y‖ + (1/|Y|)Σ min‖y − x‖, with the
  nearest neighbours found on squared distances and an optional truncation on the squared distance.
- :func:`landmark_loss`: (weighted) mean of ρ(‖p_k − q_k‖) with ρ = r² (the reference) or a robust
  penalty (Geman-McClure, truncated quadratic) whose outlier influence is bounded.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

__all__ = ["chamfer_l1", "nearest_sq_dists", "NearestNeighbours", "ChamferTarget", "landmark_loss",
           "landmark_penalty", "residual_norms"]


class NearestNeighbours(NamedTuple):
    """x_to_y: (N,) int64 index into y of each x's NN; y_to_x: (M,) int64 index into x of each y's NN."""

    x_to_y: torch.Tensor
    y_to_x: torch.Tensor


def _augment_query(x: torch.Tensor) -> torch.Tensor:
    """[x, 1, ‖x‖²]: (N, 3) -> (N, 5)."""
    return torch.cat([x, torch.ones_like(x[:, :1]), (x * x).sum(1, keepdim=True)], dim=1)


def _augment_points(y: torch.Tensor) -> torch.Tensor:
    """[−2y, ‖y‖², 1]: (M, 3) -> (M, 5), so that _augment_query(x) @ _augment_points(y).T = ‖x − y‖²."""
    return torch.cat([-2 * y, (y * y).sum(1, keepdim=True), torch.ones_like(y[:, :1])], dim=1)


def _pad_rows(aug: torch.Tensor, multiple: int) -> torch.Tensor:
    """Append rows [0, 0, 0, big, 0] to augmented points (M, 5) up to a multiple of ``multiple``.

    A padding row is at distance ``big`` (the dtype's largest finite value) from every query, so
    it is never a nearest neighbour, and the padded width lets the blocked argmin view the
    distance matrix without copying it.
    """
    pad = -aug.shape[0] % multiple
    if not pad:
        return aug
    filler = aug.new_zeros(pad, 5)
    filler[:, 3] = torch.finfo(aug.dtype).max
    return torch.cat([aug, filler])


def _row_argmin(sq: torch.Tensor, block: int) -> torch.Tensor:
    """argmin over dim 1 of sq: (N, M) -> (N,), M a multiple of ``block``, in two stages.

    torch's CPU argmin (and min with indices) is slower than ``amin`` on wide rows (docs/ndp_cactus.json, row
    ``micro``: 2000 x 2048, blocked against direct);
    block minima (one ``amin`` pass), the best block, then the argmin inside that block give the
    same index as a direct argmin (up to ties).
    """
    n, m = sq.shape
    if m <= 2 * block or m % block:
        return sq.argmin(dim=1)
    num_blocks = m // block
    best_block = sq.view(n, num_blocks, block).amin(dim=2).argmin(dim=1)  # (N,)
    flat = torch.arange(n, device=sq.device) * num_blocks + best_block
    inside = sq.view(n * num_blocks, block).index_select(0, flat).argmin(dim=1)  # (N,)
    return best_block * block + inside


class ChamferTarget:
    """A fixed target sample y: (M, 3) prepared once for many :func:`chamfer_l1` evaluations.

    The optimiser evaluates the chamfer distance of a moving x against the same y hundreds of
    times; the augmented, padded form of y is built once here. NN search uses
    ‖x − y‖² = [x, 1, ‖x‖²]·[−2y, ‖y‖², 1] (one matrix product, as ``torch.cdist`` does for
    large inputs) on coordinates centred by y's mean; the returned distances are then recomputed
    exactly on the NN pairs. The (N, M') distance matrices are written into buffers kept between
    calls: a fresh 16 MB tensor per call costs more in page faults than the product itself.
    """

    def __init__(self, y: torch.Tensor, block: int = 64) -> None:
        if y.ndim != 2 or y.shape[1] != 3 or y.shape[0] == 0:
            raise ValueError(f"y must be (M, 3) with M >= 1, got {tuple(y.shape)}")
        self.y = y
        self.block = int(block)
        yd = y.detach()
        self._shift = yd.mean(0)
        yc = yd - self._shift
        self._ya_t = _pad_rows(_augment_points(yc), self.block).T.contiguous()  # (5, M')
        self._yq = _augment_query(yc)  # (M, 5)
        self._buffers: dict[str, torch.Tensor] = {}

    def _buffer(self, name: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
        buf = self._buffers.get(name)
        if buf is None or buf.shape != (rows, cols) or buf.dtype != like.dtype or buf.device != like.device:
            buf = self._buffers[name] = torch.empty(rows, cols, dtype=like.dtype, device=like.device)
        return buf

    def nearest(self, x: torch.Tensor) -> NearestNeighbours:
        """Exact NN indices both ways between x: (N, 3) and y (no gradient is built)."""
        with torch.no_grad():
            xc = x.detach() - self._shift
            xq = _augment_query(xc)  # (N, 5)
            sq_xy = torch.mm(xq, self._ya_t, out=self._buffer("xy", xq.shape[0], self._ya_t.shape[1], xq))
            x_to_y = _row_argmin(sq_xy, self.block)  # (N,) over (N, M') squared distances
            xa_t = _pad_rows(_augment_points(xc), self.block).T.contiguous()  # (5, N')
            sq_yx = torch.mm(self._yq, xa_t, out=self._buffer("yx", self._yq.shape[0], xa_t.shape[1], xq))
            y_to_x = _row_argmin(sq_yx, self.block)  # (M,) over (M, N') squared distances
        return NearestNeighbours(x_to_y, y_to_x)

    def __call__(self, x: torch.Tensor, trunc_sq: Optional[float] = None, eps: float = 1e-12) -> torch.Tensor:
        """Same value and gradient as ``chamfer_l1(x, self.y, trunc_sq, eps)``: x (N, 3) -> ()."""
        return _chamfer_from_nn(x, self.y, self.nearest(x), trunc_sq, eps)


def _chamfer_from_nn(x: torch.Tensor, y: torch.Tensor, nn_idx: NearestNeighbours,
                     trunc_sq: Optional[float], eps: float) -> torch.Tensor:
    # distances recomputed exactly on the NN pairs: the gradient of min_j ‖x − y_j‖ is that of the
    # argmin pair, so nothing needs to flow back through the (N, M) matrix.
    sq_x = (x - y[nn_idx.x_to_y]).square().sum(1)  # (N,)
    sq_y = (y - x[nn_idx.y_to_x]).square().sum(1)  # (M,)
    dist_x = torch.sqrt(sq_x + eps)
    dist_y = torch.sqrt(sq_y + eps)
    if trunc_sq is not None:
        # reference: pairs with d² >= trunc count as 0 but stay in the mean's denominator
        dist_x = torch.where(sq_x >= trunc_sq, torch.zeros_like(dist_x), dist_x)
        dist_y = torch.where(sq_y >= trunc_sq, torch.zeros_like(dist_y), dist_y)
    return dist_x.mean() + dist_y.mean()


def nearest_sq_dists(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared NN distance of each x to y: x (N, 3), y (M, 3) -> (N,), exact (no gradient shortcuts)."""
    return torch.cdist(x, y).square().amin(dim=1)


def chamfer_l1(x: torch.Tensor, y: torch.Tensor, trunc_sq: Optional[float] = None,
               eps: float = 1e-12) -> torch.Tensor:
    """L1 chamfer distance of the reference: mean_x √(d²(x, Y) + eps) + mean_y √(d²(y, X) + eps).

    Args:
        x: (N, 3) float, N >= 1 (typically the warped source sample; gradients flow into it).
        y: (M, 3) float, M >= 1.
        trunc_sq: if given, an NN pair with squared distance >= trunc_sq contributes 0 (still
            counted in the mean), as the reference's ``trunc`` (compared with the SQUARED distance).
        eps: added under the square root, so an exact-zero distance has a zero, not infinite, gradient.

    Returns:
        () scalar tensor.
    """
    for label, pts in (("x", x), ("y", y)):
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise ValueError(f"chamfer_l1: {label} must be (K, 3) with K >= 1, got {tuple(pts.shape)}")
    return ChamferTarget(y)(x, trunc_sq, eps)


def residual_norms(pred: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """‖pred_k − tgt_k‖ for pred, tgt: (K, 3) -> (K,)."""
    return (pred - tgt).square().sum(1).sqrt()


def landmark_penalty(sq_res: torch.Tensor, kind: str = "l2", scale: float = 0.05,
                     normalize: bool = False) -> torch.Tensor:
    """ρ of squared residuals sq_res: (K,) -> (K,).

    - "l2": r² (the reference);
    - "geman_mcclure": s² r² / (s² + r²): ≈ r² for r ≪ s, → s² for r ≫ s; its gradient peaks at
      r = s/√3 and decays as 1/r³, so a far outlier barely pulls;
    - "truncated": min(r², s²): no gradient at all beyond s.

    ``normalize`` divides the robust penalties by s² (ρ/s² ∈ [0, 1]: r²/(s² + r²), min(r²/s², 1)), the
    form of graduated non-convexity, whose inlier stiffness grows as the scale anneals down; "l2" is
    never rescaled.
    """
    if kind == "l2":
        return sq_res
    s2 = float(scale) ** 2
    if kind == "geman_mcclure":
        return sq_res / (s2 + sq_res) if normalize else s2 * sq_res / (s2 + sq_res)
    if kind == "truncated":
        return (sq_res / s2).clamp_max(1.0) if normalize else sq_res.clamp_max(s2)
    raise ValueError(f"unknown landmark loss {kind!r}; expected l2, geman_mcclure or truncated")


def landmark_loss(pred: torch.Tensor, tgt: torch.Tensor, weights: Optional[torch.Tensor] = None,
                  kind: str = "l2", scale: float = 0.05, normalize: bool = False) -> torch.Tensor:
    """(Weighted) mean landmark penalty Σ w_k ρ(‖pred_k − tgt_k‖) / Σ w_k.

    Args:
        pred: (K, 3) warped source landmarks; tgt: (K, 3) target landmarks.
        weights: (K,) non-negative, or None (plain mean: the reference's mean squared distance).
        kind, scale, normalize: see :func:`landmark_penalty`.

    Returns:
        () scalar; 0 (finite, with zero gradient) when K = 0 or every weight is 0 — callers that
        need landmarks should check the count first (the optimiser falls back to chamfer).
    """
    if pred.ndim != 2 or pred.shape[1] != 3 or pred.shape != tgt.shape:
        raise ValueError(f"landmark_loss: pred and tgt must both be (K, 3), got {tuple(pred.shape)} "
                         f"and {tuple(tgt.shape)}")
    rho = landmark_penalty((pred - tgt).square().sum(1), kind, scale, normalize)  # (K,)
    if weights is None:
        return rho.sum() / max(rho.shape[0], 1)
    if weights.shape != rho.shape:
        raise ValueError(f"landmark_loss: weights must be ({rho.shape[0]},), got {tuple(weights.shape)}")
    total = weights.sum()
    return (weights * rho).sum() / torch.where(total > 0, total, torch.ones_like(total))
