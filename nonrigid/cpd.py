"""Coherent Point Drift (non-rigid CPD, Myronenko & Song 2010) as the classical peer back-end ``cpd``.

The EM fit itself is the ``pycpd`` package's ``DeformableRegistration`` (an optional dependency, in the
``[dev]`` extra); this module subsamples and normalises the clouds, calls it, and keeps the result as a
:class:`CPDDeformation` that warps any points, saves, and reloads with
:func:`nonrigid.types.load_deformation` without pycpd.

The fitted motion (paper eq. 20) is ``v(x) = G(x, Y) W`` with the Gaussian kernel
``G_ij = exp(-|x_i - Y_j|² / (2 β²))`` over the fitted source points ``Y`` (the *basis*), so a point
``x`` lands at ``x + G(x, Y) W``, all in normalised units.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np
import torch

from .config import build_dataclass
from .errors import InputError
from .types import Correspondences, Deformation, PointCloudPair

__all__ = [
    "CPDConfig",
    "CPDBackend",
    "CPDDeformation",
    "CPDFit",
    "cpd_normalisation",
    "gaussian_kernel",
    "register_cpd",
]


@dataclass
class CPDConfig:
    beta: float = 2.0
    """Width β of the Gaussian motion kernel, in normalised units (see ``normalise``); larger is smoother."""
    lam: float = 2.0
    """Motion coherence weight λ (pycpd's ``alpha``): trade-off between data fit and smoothness."""
    w: float = 0.1
    """Weight of the uniform outlier component, in [0, 1); partial overlap needs it above 0."""
    max_iterations: int = 100
    """EM iterations at most."""
    tolerance: float = 1e-5
    """Stop when the absolute change of σ² between two EM iterations falls to this (normalised units²).
    This is pycpd's convergence test for the deformable model; it does not evaluate the objective."""
    samples: int = 2000
    """Random subsample of each cloud used for fitting (all points when fewer). The E-step holds
    samples² probabilities and G is samples²: memory and time grow with its square."""
    seed: Optional[int] = None
    """Seed of the subsampling; None: the pipeline seed."""
    normalise: bool = True
    """Map both clouds with ONE common centre and scale, the source's centroid and RMS radius, before
    fitting (and back after), so that ``beta`` means the same on any scene size and the target keeps its
    position relative to the source (centring each cloud on its own centroid would hide a translation
    from the deformation). False: fit in metres (then ``beta`` and ``tolerance`` are in metres)."""
    prealign: str = "rigid"
    """"rigid": first fit pycpd's rigid CPD (rotation, translation and pycpd's scale factor) and run the
    non-rigid fit from the aligned source, as the CPD paper does for large motions. The non-rigid model
    has no rigid part, so without it a view change of a few tens of centimetres (every 4DMatch pair)
    leaves CPD in a poor local optimum. "none": the non-rigid fit alone."""
    rigid_iterations: int = 50
    """EM iterations of the rigid pre-alignment at most."""


def _check_points(points: torch.Tensor, label: str = "points") -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{label} must be (P, 3), got {tuple(points.shape)}")


def _compute_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64  # MPS has no float64


def gaussian_kernel(points: torch.Tensor, basis: torch.Tensor, beta: float | torch.Tensor) -> torch.Tensor:
    """G_ij = exp(-|points_i - basis_j|² / (2 β²)).

    Args:
        points: (P, 3) float. basis: (M, 3) float, same device and dtype. beta: kernel width (> 0).
    Returns:
        (P, M) kernel matrix, in the inputs' dtype.
    """
    _check_points(points)
    _check_points(basis, "basis")
    sq_dists = (points[:, None, :] - basis[None, :, :]).square().sum(-1)  # (P, M); exact, no |a|²-2ab+|b|²
    return torch.exp(-sq_dists / (2.0 * beta * beta))


def cpd_normalisation(src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The common frame both clouds are fitted in: the source's centroid and RMS radius.

    Args:
        src: (N, 3) float source points, N >= 1.
    Returns:
        (centre (3,), scale ()) with ``normalised = (p - centre) / scale``; scale is 1 (with a warning)
        when the source has no extent.
    """
    _check_points(src, "src")
    if src.shape[0] == 0:
        raise ValueError("src must have at least one point, got (0, 3)")
    centre = src.mean(0)
    scale = (src - centre).square().sum(-1).mean().sqrt()
    if not bool(torch.isfinite(scale)) or float(scale) <= 1e-12:
        warnings.warn("cpd: the source cloud has no extent; normalising with scale 1")
        scale = torch.ones((), dtype=src.dtype, device=src.device)
    return centre, scale


class CPDDeformation(Deformation):
    """x' = denormalise(r + G(r, Y) W), r = n A + b, n = (x - centre) / scale: a fitted CPD motion field.

    Buffers (float64): ``basis`` Y (M, 3) the fitted, normalised source points; ``weights`` W (M, 3);
    ``beta`` () the kernel width; ``centre`` (3,) and ``scale`` () the normalisation; ``pre_rot`` A (3, 3)
    = s·R and ``pre_trans`` b (3,) the rigid pre-alignment in normalised units (pycpd's row-vector
    convention; identity and zero without pre-alignment). Rebuilt empty from
    ``init_kwargs`` (``num_basis``) and filled from the ``state_dict``, so loading needs no refit.
    """

    chunk_elements: int = 1 << 22
    """Kernel entries evaluated at once by :meth:`warp` (P×M is never allocated in one piece)."""

    def __init__(self, num_basis: int = 0) -> None:
        super().__init__()
        num_basis = int(num_basis)
        self.register_buffer("basis", torch.zeros(num_basis, 3, dtype=torch.float64))
        self.register_buffer("weights", torch.zeros(num_basis, 3, dtype=torch.float64))
        self.register_buffer("beta", torch.ones((), dtype=torch.float64))
        self.register_buffer("centre", torch.zeros(3, dtype=torch.float64))
        self.register_buffer("scale", torch.ones((), dtype=torch.float64))
        self.register_buffer("pre_rot", torch.eye(3, dtype=torch.float64))
        self.register_buffer("pre_trans", torch.zeros(3, dtype=torch.float64))

    @classmethod
    def from_fit(cls, basis: torch.Tensor, weights: torch.Tensor, beta: float, centre: torch.Tensor,
                 scale: torch.Tensor, pre_rot: Optional[torch.Tensor] = None,
                 pre_trans: Optional[torch.Tensor] = None) -> "CPDDeformation":
        """basis: (M, 3) (pre-aligned), weights: (M, 3) in normalised units; centre: (3,), scale: () the
        normalisation; pre_rot: (3, 3) A = s·R, pre_trans: (3,) b of the pre-alignment (None: identity)."""
        if basis.shape != weights.shape or basis.ndim != 2 or basis.shape[1] != 3:
            raise ValueError(f"basis and weights must both be (M, 3), got {tuple(basis.shape)}, {tuple(weights.shape)}")
        if tuple(centre.reshape(-1).shape) != (3,) or scale.numel() != 1:
            raise ValueError(f"centre must be (3,) and scale a scalar, got {tuple(centre.shape)}, {tuple(scale.shape)}")
        out = cls(basis.shape[0])
        dev = basis.device
        out.basis = basis.detach().to(torch.float64).clone()
        out.weights = weights.detach().to(dev, torch.float64).clone()
        out.beta = torch.tensor(float(beta), dtype=torch.float64, device=dev)
        out.centre = centre.detach().reshape(3).to(dev, torch.float64).clone()
        out.scale = scale.detach().reshape(()).to(dev, torch.float64).clone()
        if pre_rot is not None:
            out.pre_rot = pre_rot.detach().reshape(3, 3).to(dev, torch.float64).clone()
        if pre_trans is not None:
            out.pre_trans = pre_trans.detach().reshape(3).to(dev, torch.float64).clone()
        return out

    def init_kwargs(self) -> dict:
        return {"num_basis": int(self.basis.shape[0])}

    def displacement_normalised(self, normalised: torch.Tensor) -> torch.Tensor:
        """G(x̂, Y) W for (P, 3) normalised points, chunked over P; (P, 3) in the input's dtype."""
        _check_points(normalised)
        basis = self.basis.to(normalised)
        weights = self.weights.to(normalised)
        beta = self.beta.to(normalised)
        out = torch.zeros_like(normalised)
        rows = max(1, self.chunk_elements // max(1, basis.shape[0]))
        for start in range(0, normalised.shape[0], rows):
            chunk = normalised[start:start + rows]
            out[start:start + rows] = gaussian_kernel(chunk, basis, beta) @ weights  # (rows, M) @ (M, 3)
        return out

    def warp(self, points: torch.Tensor) -> torch.Tensor:
        """points: (P, 3) float in the source frame -> (P, 3) in the target frame, same device/dtype."""
        _check_points(points)
        cdt = _compute_dtype(points.device)
        centre, scale = self.centre.to(points.device, cdt), self.scale.to(points.device, cdt)
        normalised = (points.to(cdt) - centre) / scale
        aligned = normalised @ self.pre_rot.to(points.device, cdt) + self.pre_trans.to(points.device, cdt)
        moved = aligned + self.displacement_normalised(aligned)
        return (moved * scale + centre).to(points.dtype)


class CPDFit(NamedTuple):
    """What :func:`register_cpd` returns.

    Fields:
        deformation: the fitted field (diagnostics filled).
        transformed_basis: (M, 3) pycpd's own transformed source ``TY``, normalised units, float64 CPU.
        iterations: EM iterations run.
        sigma2: final σ² (normalised units²).
        converged: the σ² change fell to ``tolerance`` before ``max_iterations``.
    """

    deformation: CPDDeformation
    transformed_basis: torch.Tensor
    iterations: int
    sigma2: float
    converged: bool


def _import_pycpd(rigid: bool = False):
    try:
        from pycpd import DeformableRegistration, RigidRegistration
    except ImportError:
        raise InputError("backend.cpd", "needs the pycpd package: pip install pycpd") from None
    return RigidRegistration if rigid else DeformableRegistration


def register_cpd(src: torch.Tensor, tgt: torch.Tensor, cfg: CPDConfig,
                 norm_src: Optional[torch.Tensor] = None) -> CPDFit:
    """Run pycpd's non-rigid CPD moving ``src`` onto ``tgt`` (no subsampling here).

    Args:
        src: (M, 3) float source points to fit (the basis). tgt: (N, 3) float target points.
        cfg: the options (``samples`` and ``seed`` are not used here).
        norm_src: (K, 3) points the normalisation is computed from (default ``src``); the back-end
            passes the whole source cloud so that the frame does not depend on the subsample.
    Returns:
        :class:`CPDFit`; the deformation's buffers live on ``src``'s device.
    """
    _check_points(src, "src")
    _check_points(tgt, "tgt")
    if src.shape[0] == 0 or tgt.shape[0] == 0:
        raise InputError("backend.cpd", f"needs non-empty clouds, got src {tuple(src.shape)}, tgt {tuple(tgt.shape)}")
    DeformableRegistration = _import_pycpd()
    device = src.device
    src64 = src.detach().to("cpu", torch.float64)
    tgt64 = tgt.detach().to("cpu", torch.float64)
    if cfg.normalise:
        centre, scale = cpd_normalisation(src64 if norm_src is None else norm_src.detach().to("cpu", torch.float64))
    else:
        centre, scale = torch.zeros(3, dtype=torch.float64), torch.ones((), dtype=torch.float64)
    basis = (src64 - centre) / scale
    target = (tgt64 - centre) / scale
    pre_rot, pre_trans, rigid_iterations = None, None, 0
    if cfg.prealign == "rigid":
        rigid = _import_pycpd(rigid=True)(X=target.numpy(), Y=basis.numpy(), w=float(cfg.w),
                                           max_iterations=int(cfg.rigid_iterations), tolerance=float(cfg.tolerance))
        aligned, (scale_factor, rot, trans) = rigid.register()
        pre_rot = float(scale_factor) * torch.from_numpy(np.asarray(rot, dtype=np.float64))
        pre_trans = torch.from_numpy(np.asarray(trans, dtype=np.float64).reshape(3))
        basis = torch.from_numpy(np.ascontiguousarray(aligned, dtype=np.float64))
        rigid_iterations = int(rigid.iteration)
    reg = DeformableRegistration(X=target.numpy(), Y=basis.numpy(), alpha=float(cfg.lam), beta=float(cfg.beta),
                                 w=float(cfg.w), max_iterations=int(cfg.max_iterations),
                                 tolerance=float(cfg.tolerance))
    transformed, (_, weights) = reg.register()
    deformation = CPDDeformation.from_fit(basis.to(device), torch.from_numpy(weights), cfg.beta, centre, scale,
                                          pre_rot, pre_trans)
    sigma2 = float(reg.sigma2)
    converged = bool(reg.diff <= cfg.tolerance)
    deformation.diagnostics = {"iterations": int(reg.iteration), "sigma2": sigma2, "converged": converged,
                               "prealign": cfg.prealign, "rigid_iterations": rigid_iterations}
    return CPDFit(deformation, torch.from_numpy(transformed).clone(), int(reg.iteration), sigma2, converged)


def _validate(cfg: CPDConfig) -> None:
    checks = (
        ("beta", cfg.beta > 0 and math.isfinite(cfg.beta), "must be > 0"),
        ("lam", cfg.lam > 0 and math.isfinite(cfg.lam), "must be > 0"),
        ("w", 0.0 <= cfg.w < 1.0, "must be in [0, 1)"),
        ("max_iterations", cfg.max_iterations >= 1, "must be >= 1"),
        ("tolerance", cfg.tolerance >= 0 and math.isfinite(cfg.tolerance), "must be >= 0"),
        ("samples", cfg.samples >= 1, "must be >= 1"),
        ("prealign", cfg.prealign in ("rigid", "none"), "must be 'rigid' or 'none'"),
        ("rigid_iterations", cfg.rigid_iterations >= 1, "must be >= 1"),
    )
    for name, ok, why in checks:
        if not ok:
            raise InputError(f"backend.{name}", f"{why}, got {getattr(cfg, name)!r}")


def _subsample(num: int, samples: int, generator: torch.Generator) -> torch.Tensor:
    """(min(num, samples),) int64 indices: all of them in order when num <= samples, else a random subset."""
    if num <= samples:
        return torch.arange(num)
    return torch.randperm(num, generator=generator)[:samples].sort().values


class CPDBackend:
    """Correspondence-free non-rigid CPD (pycpd) on seeded subsamples of both clouds."""

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        self.cfg = build_dataclass(CPDConfig, options, "backend")
        _validate(self.cfg)
        self.device = torch.device(device)
        self.seed = int(seed if self.cfg.seed is None else self.cfg.seed)

    def fit(self, pair: PointCloudPair, correspondences: Optional[Correspondences] = None) -> CPDDeformation:
        """Fit CPD moving ``pair.src`` onto ``pair.tgt``; ``correspondences`` are ignored (recorded)."""
        _import_pycpd()  # fail before any work when it is missing
        cfg = self.cfg
        generator = torch.Generator().manual_seed(self.seed)
        src_idx = _subsample(pair.src.shape[0], cfg.samples, generator)
        tgt_idx = _subsample(pair.tgt.shape[0], cfg.samples, generator)
        src_cpu = pair.src.detach().to("cpu")
        t0 = time.perf_counter()
        fit = register_cpd(src_cpu[src_idx], pair.tgt.detach().to("cpu")[tgt_idx], cfg, norm_src=src_cpu)
        seconds = time.perf_counter() - t0
        deformation = fit.deformation.to(pair.src.device)
        diagnostics = {
            **fit.deformation.diagnostics,
            "seconds": seconds,
            "num_src_fitted": int(src_idx.shape[0]),
            "num_tgt_fitted": int(tgt_idx.shape[0]),
            "seed": self.seed,
        }
        if correspondences is not None:
            diagnostics["ignored_correspondences"] = len(correspondences)
        deformation.diagnostics = diagnostics
        return deformation
