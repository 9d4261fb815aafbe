"""Rigid KPConv and the KPFCN blocks, in pure PyTorch (docs/DIFFPCR.md §R1).

Convolution (Thomas et al. 2019, eq. 1–3, rigid, "center" disposition, linear influence, sum aggregation):

    g(x_i) = Σ_{j ∈ N(i)} Σ_k max(0, 1 − ‖(y_j − x_i) − x̃_k‖ / σ) · f_j W_k,

with N(i) the radius neighbours of query x_i (shadow slots included), kernel points x̃_k, extent σ = kp_extent·dl_l.
Shadow slots index one extra support row: a point at ``shadow_distance`` on every axis (influence exactly 0) and a
zero feature row, so they contribute exactly nothing. The reference code then divides g(x_i) by the number of
neighbours whose feature row sums to > 0 (at least 1) — ``neighbour_normalisation = "positive_count"``; the
paper's plain sum is "none".

Kernel points (``kernel_disposition``): the reference loads a disposition optimised once by repulsion — one point
fixed at the centre, the others moved to minimise Σ_{i<j} 1/‖x_i − x_j‖ + 5 Σ ‖x_i‖² — rescaled so that the
non-centre points lie at a mean distance of 0.66 from the centre, multiplied by the conv radius r_l = 2.5·dl_l
(so at ≈ 1.65·dl_l, inside the influence extent σ_l = 2·dl_l), and gives each layer a random rotation about z and a
N(0, (0.01·r_l)²) jitter. Here the same energy is minimised deterministically (seeded starts, scipy L-BFGS in
float64, the lower-energy of two restarts; both reach the same minimum in practice), the same 0.66 mean-radius
rescaling is applied, and every layer of a level uses that one disposition without rotation or jitter. It is
stored in ``kernel_points``, a persistent buffer, so a loaded checkpoint brings its own dispositions. Positions
are inputs: no gradient reaches them.

Blocks (reference KPFCN): unary = Linear(no bias) → norm → leaky ReLU(0.1); simple = KPConv → norm → leaky ReLU;
resnetb = [unary in→out/4 unless in = out/4] → KPConv(out/4→out/4) → norm → leaky → unary(out/4→out, no ReLU),
plus a shortcut (max-pool over the pool neighbourhood when strided, with the zero shadow row; unary in→out without
ReLU when in ≠ out), then leaky ReLU of the sum; nearest upsample = the feature of the first (nearest) upsample
neighbour, zero for a shadow. The reference "batch norm" is InstanceNorm1d without affine over the whole stacked
batch (``norm = "instance_stack"``), so a cloud's features depend on the other clouds in its batch; see ``Norm``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import BackboneConfig

__all__ = [
    "RowGroups",
    "Segments",
    "kernel_disposition",
    "kernel_influence",
    "kpconv",
    "max_pool",
    "row_groups",
    "nearest_upsample",
    "KPConv",
    "Norm",
    "UnaryBlock",
    "SimpleBlock",
    "ResnetBottleneckBlock",
]

_NORMALISATIONS = ("positive_count", "valid_count", "none")
# Constant unit input features skip the gather (``kpconv``); off only to time the code before it (benchmarks.train).
UNIT_FEATURE_SHORTCUT = True
_NORMS = ("instance_stack", "instance_cloud", "batch", "group", "none")

# Repulsion energy of the kernel disposition: Σ_{i<j} 1/d_ij + (ATTRACTION / 2) Σ |x_i|², the potential whose
# gradient the reference optimiser follows (circle gradient 10·x).
_ATTRACTION = 10.0
_RESTARTS = 2


class Segments(NamedTuple):
    """Cloud membership of the rows of one level: the rows are stacked cloud after cloud, ``lengths[c]`` rows each."""

    lengths: tuple[int, ...]


class RowGroups(NamedTuple):
    """The query rows of one neighbour matrix in groups of similar width, each group's columns cut after its last
    non-shadow slot (:func:`row_groups`). The cut columns hold shadows only, which contribute exact zeros, so a
    convolution over the groups is the convolution over the whole matrix with less work.

    Fields:
        rows: one (n_g,) int64 tensor of query rows per group.
        neighbours: one (n_g, w_g) int64 tensor per group: ``neighbours[rows, :w_g]``.
        inverse: (n,) int64, the position of each query row in the concatenation of the groups.
    """

    rows: tuple[torch.Tensor, ...]
    neighbours: tuple[torch.Tensor, ...]
    inverse: torch.Tensor


# ---------------------------------------------------------------------------------------------------------------
# kernel points


def _repulsion_energy(flat: np.ndarray, dim: int) -> tuple[float, np.ndarray]:
    """Energy and gradient of the free points (the centre point is fixed at 0 and repels them too)."""
    free = flat.reshape(-1, dim)
    pts = np.concatenate([np.zeros((1, dim)), free])
    diff = pts[:, None, :] - pts[None, :, :]  # (K, K, dim)
    dist = np.sqrt((diff * diff).sum(-1))
    np.fill_diagonal(dist, np.inf)
    energy = 0.5 * (1.0 / dist).sum() + 0.5 * _ATTRACTION * (free * free).sum()
    grad = -(diff / dist[..., None] ** 3).sum(axis=1)[1:] + _ATTRACTION * free
    return float(energy), grad.reshape(-1)


@functools.lru_cache(maxsize=16)
def _unit_disposition(num_points: int, dim: int, seed: int, ratio: float) -> tuple:
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    best, best_energy = None, math.inf
    for _ in range(_RESTARTS):
        start = rng.uniform(-1.0, 1.0, size=(num_points - 1) * dim)
        res = minimize(_repulsion_energy, start, args=(dim,), jac=True, method="L-BFGS-B",
                       options={"maxiter": 2000, "gtol": 1e-12, "ftol": 1e-15})
        if res.fun < best_energy:
            best, best_energy = res.x.reshape(-1, dim), float(res.fun)
    pts = np.concatenate([np.zeros((1, dim)), best])
    pts *= ratio / np.linalg.norm(pts[1:], axis=1).mean()
    return tuple(map(tuple, pts))


def kernel_disposition(num_points: int, radius: float, *, ratio: float = 0.66, seed: int = 0,
                       dim: int = 3) -> torch.Tensor:
    """Deterministic "center" kernel disposition: point 0 at the origin, the others spread by repulsion.

    Args:
        num_points: kernel points K ≥ 2 (15 in the reference).
        radius: the conv radius r_l (metres); the non-centre points end at mean distance ``ratio · radius``.
        ratio: reference 0.66.
        seed: seed of the optimisation's random starts (same seed → same points).

    Returns:
        (K, dim) float64 kernel points.
    """
    if num_points < 2:
        raise ValueError(f"kernel_disposition needs at least 2 points, got {num_points}")
    unit = torch.tensor(_unit_disposition(int(num_points), int(dim), int(seed), float(ratio)), dtype=torch.float64,
                        device="cpu")
    return unit * float(radius)


# ---------------------------------------------------------------------------------------------------------------
# functional core


def _check_neighbours(neighbours: torch.Tensor, num_supports: int, name: str) -> None:
    if neighbours.ndim != 2 or neighbours.dtype != torch.long:
        raise ValueError(f"{name} must be (n, K) int64, got {tuple(neighbours.shape)} {neighbours.dtype}")


def _check_geometry(query_points: torch.Tensor, support_points: torch.Tensor, neighbours: torch.Tensor) -> None:
    if query_points.ndim != 2 or support_points.ndim != 2 or query_points.shape[1] != support_points.shape[1]:
        raise ValueError(f"kpconv expects (n, 3) queries and (m, 3) supports, got {tuple(query_points.shape)} "
                         f"and {tuple(support_points.shape)}")
    _check_neighbours(neighbours, support_points.shape[0], "neighbours")
    if neighbours.shape[0] != query_points.shape[0]:
        raise ValueError(f"neighbours {tuple(neighbours.shape)} must have one row per query "
                         f"{tuple(query_points.shape)}")


def _chunk_rows(width: int, per_slot: int, extra: int, max_elements: int) -> int:
    return max(1, int(max_elements) // max(1, width * per_slot + extra))


def row_groups(neighbours: torch.Tensor, num_supports: int, *, max_groups: int = 6, min_rows: int = 512,
               min_saving: float = 0.1) -> RowGroups | None:
    """Group the rows of ``neighbours`` by their last non-shadow slot, widest first, in at most ``max_groups`` groups
    of equal size (at least ``min_rows`` rows each), each cut to its widest row.

    Radius neighbours are sorted by distance, so a row's shadows (index ``num_supports``) come last, and rows are
    80 % full on average at the first level of the ``small`` preset: cutting the shadow columns removes a fifth of
    the gather, product and scatter of every convolution and of the kernel influences. Any matrix is grouped
    exactly: a row keeps every column up to its last non-shadow slot.

    Returns None when grouping would not pay: one group, or fewer than ``min_saving`` of the slots cut.
    """
    _check_neighbours(neighbours, num_supports, "neighbours")
    num_q, width = neighbours.shape
    groups = min(int(max_groups), num_q // max(1, int(min_rows)))
    if groups < 2 or width == 0:
        return None
    with torch.no_grad():
        slots = torch.arange(1, width + 1, device=neighbours.device).expand(num_q, width)
        last = torch.where(neighbours < num_supports, slots, 0).amax(dim=1)  # (n,) columns each row needs
        order = torch.argsort(last, descending=True, stable=True)
        bounds = [num_q * g // groups for g in range(groups + 1)]
        widths = last[order[bounds[:-1]]].tolist()
        kept = sum(w * (hi - lo) for w, lo, hi in zip(widths, bounds[:-1], bounds[1:]))
        if kept > (1.0 - float(min_saving)) * num_q * width:
            return None
        rows = tuple(order[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:]))
        cut = tuple(neighbours.index_select(0, r)[:, :w] for r, w in zip(rows, widths))
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(num_q, device=order.device)
    return RowGroups(rows, cut, inverse)


def kernel_influence(
    query_points: torch.Tensor,
    support_points: torch.Tensor,
    neighbours: torch.Tensor,
    kernel_points: torch.Tensor,
    extent: float,
    *,
    shadow_distance: float = 1e6,
    max_gather_elements: int = 2**25,
    groups: RowGroups | None = None,
) -> torch.Tensor | tuple[torch.Tensor, ...]:
    """Linear kernel-point influences max(0, 1 − ‖(y_j − x_i) − x̃_k‖/σ) of every neighbour slot (no gradient).

    Args:
        query_points: (n, 3); support_points: (m, 3); neighbours: (n, K) int64 with shadow index m.
        kernel_points: (P, 3) offsets; extent: σ (metres).
        shadow_distance: coordinate of the appended shadow point (its influence is exactly 0).
        max_gather_elements: chunk bound on the (c·K, P) intermediates.
        groups: :func:`row_groups` of ``neighbours``, or None.

    Returns:
        (n, K, P) influences in the supports' dtype; with ``groups``, one (n_g, w_g, P) tensor per group, the
        influences of its rows and kept columns.
    """
    _check_geometry(query_points, support_points, neighbours)
    with torch.no_grad():
        dtype = support_points.dtype
        kp = kernel_points.detach().to(dtype=dtype, device=support_points.device)
        shadow_pt = support_points.new_full((1, support_points.shape[1]), float(shadow_distance))
        s_pad = torch.cat([support_points.detach(), shadow_pt])
        q_all = query_points.detach().to(dtype)
        if groups is None:
            return _influence_rows(q_all, s_pad, neighbours, kp, extent, max_gather_elements)
        return tuple(_influence_rows(q_all.index_select(0, rows), s_pad, nbr, kp, extent, max_gather_elements)
                     for rows, nbr in zip(groups.rows, groups.neighbours))


def _influence_rows(queries: torch.Tensor, s_pad: torch.Tensor, neighbours: torch.Tensor, kp: torch.Tensor,
                    extent: float, max_gather_elements: int) -> torch.Tensor:
    """(n, K, P) influences of the rows of ``neighbours`` (indices into the shadow-padded supports ``s_pad``)."""
    num_q, width = neighbours.shape
    num_kp = kp.shape[0]
    if num_q == 0 or width == 0:
        return s_pad.new_zeros(num_q, width, num_kp)
    # ‖(y_j − x_i) − x̃_k‖ by direct differences (torch.cdist without the ‖a‖² − 2a·b + ‖b‖² expansion), in the
    # points' dtype: no cancellation, so d = 0 (the self-neighbour on the centre kernel point) is exactly 0 and
    # every influence is within float rounding of the float64 value; y_j − x_i of two nearby float32 coordinates is
    # exact (Sterbenz). Fused, it is several times cheaper than float64 intermediates.
    chunk = _chunk_rows(width, 2 * num_kp + 8, 0, max_gather_elements)
    out = []
    for start in range(0, num_q, chunk):
        nbr = neighbours[start:start + chunk]
        rel = (s_pad.index_select(0, nbr.reshape(-1)).view(-1, width, 3)
               - queries[start:start + chunk, None, :]).reshape(-1, 3)  # (c·K, 3)
        dist = torch.cdist(rel, kp, compute_mode="donot_use_mm_for_euclid_dist")  # (c·K, P)
        infl = dist.mul_(-1.0 / extent).add_(1.0).clamp_min_(0.0)
        out.append(infl.view(nbr.shape[0], width, num_kp))
    return out[0] if len(out) == 1 else torch.cat(out)


def kpconv(
    query_points: torch.Tensor,
    support_points: torch.Tensor,
    neighbours: torch.Tensor,
    features: torch.Tensor,
    kernel_points: torch.Tensor,
    weights: torch.Tensor,
    extent: float,
    *,
    normalisation: str = "positive_count",
    shadow_distance: float = 1e6,
    max_gather_elements: int = 2**25,
    influence: torch.Tensor | tuple[torch.Tensor, ...] | None = None,
    groups: RowGroups | None = None,
) -> torch.Tensor:
    """Rigid kernel point convolution with linear influence and sum aggregation.

    Args:
        query_points: (n, 3) float.
        support_points: (m, 3) float.
        neighbours: (n, K) int64 indices into the supports; the value m is a shadow slot (contributes 0).
        features: (m, C) support features.
        kernel_points: (P, 3) kernel point offsets (metres).
        weights: (P, C, O) kernel weights.
        extent: influence extent σ (metres): influence max(0, 1 − d/σ).
        normalisation: "positive_count" (reference: divide by the number of neighbours whose feature row sums to
            > 0, at least 1), "valid_count" (by the non-shadow count, at least 1) or "none".
        shadow_distance: coordinate of the appended shadow point.
        max_gather_elements: queries are processed in chunks whose gathered tensors stay below this size.
        influence: precomputed ``kernel_influence`` of the same geometry and ``groups`` (shared by the convolutions
            of one level that use the same neighbours and kernel), or None to compute it here.
        groups: :func:`row_groups` of ``neighbours``: the same result (to float rounding) from the shadow-free
            columns only, or None for the whole matrix.

    Returns:
        (n, O) output features (gradients flow to ``features`` and ``weights``, not to the positions).
    """
    _check_geometry(query_points, support_points, neighbours)
    if features.ndim != 2 or features.shape[0] != support_points.shape[0]:
        raise ValueError(f"features must be (m, C) with m = {support_points.shape[0]}, got {tuple(features.shape)}")
    num_kp, in_ch, out_ch = weights.shape
    if kernel_points.shape != (num_kp, query_points.shape[1]) or in_ch != features.shape[1]:
        raise ValueError(f"kernel_points {tuple(kernel_points.shape)} / weights {tuple(weights.shape)} do not fit "
                         f"features {tuple(features.shape)}")
    if normalisation not in _NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {_NORMALISATIONS}, got {normalisation!r}")
    num_q, width = neighbours.shape
    parts = groups.neighbours if groups is not None else (neighbours,)
    if influence is None:
        influence = kernel_influence(query_points, support_points, neighbours, kernel_points, extent,
                                     shadow_distance=shadow_distance, max_gather_elements=max_gather_elements,
                                     groups=groups)
    influences = influence if groups is not None else (influence,)
    if not isinstance(influences, tuple) or len(influences) != len(parts) or any(
            not isinstance(i, torch.Tensor) or i.shape != (*nbr.shape, num_kp) for i, nbr in zip(influences, parts)):
        shapes = [tuple(nbr.shape) + (num_kp,) for nbr in parts]
        raise ValueError(f"influence must be {shapes[0] if groups is None else shapes}, got "
                         f"{tuple(influence.shape) if isinstance(influence, torch.Tensor) else type(influence)}")
    if num_q == 0:
        return features.new_zeros(0, out_ch)

    m = support_points.shape[0]
    x_pad = torch.cat([features, features.new_zeros(1, in_ch)])  # zero row for the shadow slots
    w_flat = weights.reshape(num_kp * in_ch, out_ch)
    # Constant unit features (the backbone's input, §R1) need no gather: Σ_j h_ijk · 1 over the non-shadow slots is
    # the influence summed over the slots, since a shadow's influence is exactly 0.
    ones = UNIT_FEATURE_SHORTCUT and in_ch == 1 and not features.requires_grad and bool((features == 1).all())
    chunk = _chunk_rows(width, in_ch, num_kp * in_ch, max_gather_elements)
    outputs = []
    for nbr_all, infl_all in zip(parts, influences):
        for start in range(0, nbr_all.shape[0], chunk):
            infl = infl_all[start:start + chunk].to(features.dtype)
            if ones:
                weighted = infl.sum(dim=1)  # (c, P)
            else:
                nbr = nbr_all[start:start + chunk]
                neighbour_x = x_pad.index_select(0, nbr.reshape(-1)).view(nbr.shape[0], nbr.shape[1], in_ch)
                weighted = torch.bmm(infl.transpose(1, 2), neighbour_x)  # (c, P, C)
            outputs.append(weighted.reshape(-1, num_kp * in_ch) @ w_flat)  # (c, O)
    out = outputs[0] if len(outputs) == 1 else torch.cat(outputs)
    if groups is not None:
        out = out.index_select(0, groups.inverse)
    count = None
    if normalisation == "positive_count":
        # Row sums of the gathered features are the row sums of x: count the rows with a positive sum.
        positive = x_pad.detach().sum(dim=1) > 0
        count = positive[neighbours].sum(dim=1)
    elif normalisation == "valid_count":
        count = (neighbours < m).sum(dim=1)
    if count is not None:
        out = out / count.clamp_min(1).unsqueeze(1).to(out.dtype)
    return out


def max_pool(features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """Channel-wise maximum over each row of ``neighbours`` (shadow slots read a zero row, as the reference).

    features: (m, C); neighbours: (n, K) int64 with shadow index m. Returns (n, C).
    """
    _check_neighbours(neighbours, features.shape[0], "neighbours")
    x_pad = torch.cat([features, features.new_zeros(1, features.shape[1])])
    if neighbours.shape[1] == 0:
        return x_pad.new_zeros(neighbours.shape[0], features.shape[1])
    with torch.no_grad():  # the support row holding each channel's maximum (the first slot on ties), slot by slot
        values = x_pad.detach()
        best = values.index_select(0, neighbours[:, 0])  # (n, C)
        rows = neighbours[:, :1].expand(-1, features.shape[1]).clone()
        for k in range(1, neighbours.shape[1]):
            cand = values.index_select(0, neighbours[:, k])
            better = cand > best
            best = torch.where(better, cand, best)
            rows = torch.where(better, neighbours[:, k:k + 1], rows)
    # ... then one gather: the values of the (n, K, C) amax, with a backward that scatters (n, C) entries instead
    # of masking the whole gathered tensor (the gradient goes to the first maximum where the amax splits it
    # among exactly equal ones).
    return x_pad.gather(0, rows)


def nearest_upsample(features: torch.Tensor, upsamples: torch.Tensor) -> torch.Tensor:
    """Feature of the nearest coarser point (first column of ``upsamples``; a shadow reads zeros).

    features: (m, C) coarser-level features; upsamples: (n, K) int64 with shadow index m. Returns (n, C).
    """
    _check_neighbours(upsamples, features.shape[0], "upsamples")
    x_pad = torch.cat([features, features.new_zeros(1, features.shape[1])])
    return x_pad[upsamples[:, 0]]


# ---------------------------------------------------------------------------------------------------------------
# modules


class KPConv(nn.Module):
    """Rigid KPConv layer: weights (P, C, O) and a fixed kernel disposition at radius ``radius``.

    Args:
        in_channels, out_channels: C, O.
        radius: conv radius r_l (metres): scales the kernel disposition.
        extent: influence extent σ_l (metres).
        cfg: backbone config (number of kernel points, kernel ratio and seed, normalisation, shadow, chunking).
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, extent: float, cfg: BackboneConfig):
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.radius, self.extent = float(radius), float(extent)
        self.normalisation = cfg.neighbour_normalisation
        self.shadow_distance = float(cfg.shadow_distance)
        self.max_gather_elements = int(cfg.max_gather_elements)
        if self.normalisation not in _NORMALISATIONS:
            raise ValueError(f"neighbour_normalisation must be one of {_NORMALISATIONS}, got {self.normalisation!r}")
        kp = kernel_disposition(cfg.num_kernel_points, radius, ratio=cfg.kernel_radius_ratio, seed=cfg.kernel_seed)
        self.register_buffer("kernel_points", kp.to(torch.get_default_dtype()))
        self.weights = nn.Parameter(torch.empty(cfg.num_kernel_points, self.in_channels, self.out_channels))
        # The reference initialisation (kaiming_uniform_ with a = √5 on the (P, C, O) tensor).
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))

    def _kernel_key(self) -> tuple:
        """The kernel point values as a hashable key (recomputed only when the buffer changes)."""
        stamp = (self.kernel_points.data_ptr(), self.kernel_points._version)
        if getattr(self, "_key_stamp", None) != stamp:
            self._key = tuple(self.kernel_points.detach().cpu().flatten().tolist())
            self._key_stamp = stamp
        return self._key

    def forward(self, query_points: torch.Tensor, support_points: torch.Tensor, neighbours: torch.Tensor,
                features: torch.Tensor, cache: dict | None = None) -> torch.Tensor:
        """(n, 3), (m, 3), (n, K) int64, (m, C) -> (n, O).

        ``cache``: a dict kept for one forward pass; convolutions with the same geometry (neighbour matrix, query
        and support tensors, extent, kernel point values) reuse one :func:`row_groups` and one ``kernel_influence``.
        Without it the convolution runs on the whole neighbour matrix.
        """
        influence = groups = None
        if cache is not None:
            group_key = ("row_groups", id(neighbours), support_points.shape[0])
            if group_key not in cache:
                cache[group_key] = row_groups(neighbours, support_points.shape[0])
            groups = cache[group_key]
            key = (id(neighbours), id(query_points), id(support_points), self.extent, self._kernel_key())
            influence = cache.get(key)
            if influence is None:
                influence = kernel_influence(query_points, support_points, neighbours, self.kernel_points,
                                             self.extent, shadow_distance=self.shadow_distance,
                                             max_gather_elements=self.max_gather_elements, groups=groups)
                cache[key] = influence
        return kpconv(query_points, support_points, neighbours, features, self.kernel_points, self.weights,
                      self.extent, normalisation=self.normalisation, shadow_distance=self.shadow_distance,
                      max_gather_elements=self.max_gather_elements, influence=influence, groups=groups)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}->{self.out_channels}, radius={self.radius:.4g}, extent={self.extent:.4g}, "
                f"kernel_points={self.weights.shape[0]}")


def _groups(channels: int, wanted: int) -> int:
    return math.gcd(channels, max(1, int(wanted)))


class Norm(nn.Module):
    """Feature normalisation over rows (N, C) of one level, chosen by ``cfg.norm``.

    - "instance_stack": (x − mean)/√(var + eps) per channel over all N rows of the stacked batch, no affine —
      the reference's InstanceNorm1d over the stack; it mixes the clouds of a batch, so a cloud's features change
      with the batch it is in (and with B).
    - "instance_cloud": the same statistics per cloud (needs ``segments``): independent of batch composition.
    - "batch": BatchNorm1d (affine, running statistics; eval mode is batch-independent).
    - "group": GroupNorm over channel groups of each row (affine; batch-independent).
    - "none": a learnable bias only (the reference's ``use_batch_norm = False``).
    """

    def __init__(self, channels: int, cfg: BackboneConfig):
        super().__init__()
        if cfg.norm not in _NORMS:
            raise ValueError(f"norm must be one of {_NORMS}, got {cfg.norm!r}")
        self.kind, self.eps, self.channels = cfg.norm, float(cfg.norm_eps), int(channels)
        if self.kind == "batch":
            self.inner = nn.BatchNorm1d(channels, eps=self.eps, momentum=cfg.norm_momentum)
        elif self.kind == "group":
            self.inner = nn.GroupNorm(_groups(channels, cfg.norm_groups), channels, eps=self.eps)
        elif self.kind == "none":
            self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor, segments: Segments | None = None) -> torch.Tensor:
        """x: (N, C); segments: cloud ids of the rows (used by "instance_cloud" only). Returns (N, C)."""
        if self.kind == "instance_stack":
            centred = x - x.mean(dim=0, keepdim=True)
            var = (centred * centred).mean(dim=0, keepdim=True)  # biased, as InstanceNorm1d
            return centred * torch.rsqrt(var + self.eps)
        if self.kind == "instance_cloud":
            if segments is None or sum(segments.lengths) != x.shape[0]:
                raise ValueError(f"norm 'instance_cloud' needs the cloud segments of the {x.shape[0]} rows, got "
                                 f"{None if segments is None else segments.lengths}")
            parts = []
            for part in x.split(list(segments.lengths)):  # one vectorised normalisation per cloud
                centred = part - part.mean(dim=0, keepdim=True)
                var = (centred * centred).mean(dim=0, keepdim=True)
                parts.append(centred * torch.rsqrt(var + self.eps))
            return torch.cat(parts)
        if self.kind == "none":
            return x + self.bias
        return self.inner(x)

    def extra_repr(self) -> str:
        return f"{self.kind}, channels={self.channels}"


class UnaryBlock(nn.Module):
    """Linear(in → out, no bias) → norm → leaky ReLU (no ReLU when ``relu`` is False). (N, in) -> (N, out)."""

    def __init__(self, in_channels: int, out_channels: int, cfg: BackboneConfig, relu: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = Norm(out_channels, cfg)
        self.relu = relu
        self.slope = float(cfg.leaky_slope)

    def forward(self, x: torch.Tensor, segments: Segments | None = None) -> torch.Tensor:
        x = self.norm(self.linear(x), segments)
        return F.leaky_relu(x, self.slope) if self.relu else x


class SimpleBlock(nn.Module):
    """KPConv(in → out) at level ``level`` → norm → leaky ReLU. Reference ``simple`` (there out = first_feats_dim/2)."""

    def __init__(self, in_channels: int, out_channels: int, level: int, cfg: BackboneConfig):
        super().__init__()
        dl = cfg.first_subsampling_dl * 2.0**level
        self.level = level
        self.conv = KPConv(in_channels, out_channels, cfg.conv_radius * dl, cfg.kp_extent * dl, cfg)
        self.norm = Norm(out_channels, cfg)
        self.slope = float(cfg.leaky_slope)

    def forward(self, x: torch.Tensor, points: torch.Tensor, neighbours: torch.Tensor,
                segments: Segments | None = None, cache: dict | None = None) -> torch.Tensor:
        """x: (N, in) features of ``points`` (N, 3); neighbours: (N, K). Returns (N, out)."""
        return F.leaky_relu(self.norm(self.conv(points, points, neighbours, x, cache), segments), self.slope)


class ResnetBottleneckBlock(nn.Module):
    """Reference ``resnetb`` / ``resnetb_strided`` at level ``level`` (conv radius and extent of that level).

    Non-strided: queries = supports = level-l points, neighbours = conv neighbours of level l.
    Strided: queries = level-(l+1) points, supports = level-l points, neighbours = pools[l]; the shortcut is the
    max-pool of the input over the same neighbourhoods.
    """

    def __init__(self, in_channels: int, out_channels: int, level: int, cfg: BackboneConfig, strided: bool = False):
        super().__init__()
        if out_channels % 4:
            raise ValueError(f"resnetb needs out_channels divisible by 4, got {out_channels}")
        dl = cfg.first_subsampling_dl * 2.0**level
        mid = out_channels // 4
        self.level, self.strided = level, strided
        self.unary1 = UnaryBlock(in_channels, mid, cfg) if in_channels != mid else None
        self.conv = KPConv(mid, mid, cfg.conv_radius * dl, cfg.kp_extent * dl, cfg)
        self.norm_conv = Norm(mid, cfg)
        self.unary2 = UnaryBlock(mid, out_channels, cfg, relu=False)
        self.shortcut = UnaryBlock(in_channels, out_channels, cfg, relu=False) if in_channels != out_channels else None
        self.slope = float(cfg.leaky_slope)

    def forward(self, x: torch.Tensor, query_points: torch.Tensor, support_points: torch.Tensor,
                neighbours: torch.Tensor, query_segments: Segments | None = None,
                support_segments: Segments | None = None, cache: dict | None = None) -> torch.Tensor:
        """x: (m, in) features of the supports (m, 3); neighbours: (n, K). Returns (n, out) at the queries."""
        h = self.unary1(x, support_segments) if self.unary1 is not None else x
        h = self.conv(query_points, support_points, neighbours, h, cache)
        h = F.leaky_relu(self.norm_conv(h, query_segments), self.slope)
        h = self.unary2(h, query_segments)
        skip = max_pool(x, neighbours) if self.strided else x
        if self.shortcut is not None:
            skip = self.shortcut(skip, query_segments)
        return F.leaky_relu(h + skip, self.slope)
