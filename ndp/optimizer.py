"""Per-pair NDP optimisation: level by level, coarse to fine (reference ``optimize_deformation_pyramid``).

One solve: draw ``samples`` random source and target points once (centred by their cloud's
mean); for each level i only level i is trainable, with a fresh Adam; after the level the
samples and landmarks are replaced by their warped, detached positions, so each level works in
the previous levels' output space and earlier levels are never re-evaluated.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import torch

from nonrigid.progress import bar

from .config import NDPConfig
from .losses import ChamferTarget, landmark_loss, residual_norms
from .pyramid import NeuralDeformationPyramid

__all__ = ["EarlyStopper", "DeformationResult", "NDPOptimizer", "resolve_loss_mode", "Callback"]

Callback = Callable[[int, int, float], object]
"""Called as callback(level, iteration, loss) after every loss evaluation."""

STOP_LOSS = "stop_loss"
STOP_PATIENCE = "patience"
STOP_NON_FINITE = "non_finite"
STOP_MAX_ITERS = "max_iters"


class EarlyStopper:
    """The reference's per-level stopping rule, as a small pure state machine.

    For each loss L (evaluated before the step): stop if L < ``stop_loss``; if
    |L_prev − L| < ``rel_tol``·L_prev the stall count grows by one and is NEVER reset; stop when
    it reaches ``patience``; otherwise L_prev = L and the caller steps. L_prev starts at
    ``initial`` (1e6). A non-finite L stops at once (the reference would step on it).
    ``reset=True`` (an option, not the reference) zeroes the count after a non-stalled loss, so
    only ``patience`` consecutive stalls stop.
    """

    def __init__(self, stop_loss: float = 1e-4, rel_tol: float = 1e-3, patience: int = 15,
                 initial: float = 1e6, reset: bool = False) -> None:
        self.stop_loss = float(stop_loss)
        self.rel_tol = float(rel_tol)
        self.patience = int(patience)
        self.prev = float(initial)
        self.reset = bool(reset)
        self.count = 0

    @classmethod
    def from_config(cls, cfg: NDPConfig) -> "EarlyStopper":
        return cls(cfg.stop_loss, cfg.rel_tol, cfg.patience, cfg.initial_prev_loss, cfg.patience_reset)

    def update(self, loss: float) -> Optional[str]:
        """The reason to stop before stepping on ``loss`` ("stop_loss", "patience", "non_finite"), or None."""
        if not math.isfinite(loss):
            return STOP_NON_FINITE
        if loss < self.stop_loss:
            return STOP_LOSS
        if abs(self.prev - loss) < self.rel_tol * self.prev:
            self.count += 1
        elif self.reset:
            self.count = 0
        if self.count >= self.patience:
            return STOP_PATIENCE
        self.prev = loss
        return None


@dataclass(frozen=True)
class DeformationResult:
    """Outcome of :meth:`NDPOptimizer.fit`.

    Fields:
        deformation: the fitted pyramid (warps any (P, 3) source-frame points).
        loss_history: one list per level of the loss at every evaluation (before its step).
        iterations: loss evaluations per level (the last one is not followed by a step when the
            level stopped early).
        converged: True when every level stopped on ``stop_loss`` or ``patience``.
        stop_reasons: per level "stop_loss", "patience", "max_iters" or "non_finite".
        diagnostics: plain facts: loss mode, landmarks used, fallback, seconds, final losses.
    """

    deformation: NeuralDeformationPyramid
    loss_history: list[list[float]]
    iterations: list[int]
    converged: bool
    stop_reasons: list[str] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)


def resolve_loss_mode(mode: str, num_landmarks: int, w_cd: float) -> str:
    """"auto" -> "chamfer" without landmarks, else "mixed" when w_cd > 0, else "landmark"."""
    if mode != "auto":
        return mode
    if num_landmarks == 0:
        return "chamfer"
    return "mixed" if w_cd > 0 else "landmark"


def _adam(params: list[torch.Tensor], lr: float) -> torch.optim.Optimizer:
    """Adam with default betas; the fused kernel where the device/dtype has one.

    Same update rule; the fused step is about three times faster for the ten parameter tensors of a
    level (docs/ndp_cactus.json, row ``micro``; the loop runs the step thousands of times per pair).
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def _copy_all(dst: list[torch.Tensor], src: list[torch.Tensor]) -> None:
    """dst[i] <- src[i] without autograd, in one fused call where available."""
    with torch.no_grad():
        if hasattr(torch, "_foreach_copy_"):
            torch._foreach_copy_(dst, [t.detach() for t in src])
        else:  # pragma: no cover - older torch
            for d, s in zip(dst, src):
                d.copy_(s)


def _clouds(src: torch.Tensor, tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``src`` and ``tgt`` checked (see :func:`_check_cloud`); ``src`` as floats (the default dtype when it holds
    integers), ``tgt`` on src's device and dtype."""
    _check_cloud("src", src)
    _check_cloud("tgt", tgt)
    if not src.is_floating_point():
        src = src.to(torch.get_default_dtype())
    return src, tgt.to(device=src.device, dtype=src.dtype)


def _check_cloud(label: str, pts: torch.Tensor) -> None:
    if not isinstance(pts, torch.Tensor) or pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        shape = tuple(pts.shape) if isinstance(pts, torch.Tensor) else type(pts).__name__
        raise ValueError(f"{label} must be (N, 3) with N >= 1, got {shape}")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError(f"{label} contains non-finite coordinates")


@dataclass
class _Inputs:
    """What the levels of one solve work on, centred by the clouds' means and moved by every finished level.

    Fields:
        use_landmarks, use_chamfer: which terms the loss has.
        src_l, tgt_l: (K, 3) source landmarks (in the previous levels' output space) and their target
            positions, or None without the landmark term; w: (K,) their weights, or None.
        src_s: (S, 3) chamfer source sample (previous levels' output space) or None; target: the fixed
            chamfer target sample, or None.
        trunc_sq, w_cd: chamfer truncation and weight of the mixed loss (None and 1.0 otherwise).
    """

    use_landmarks: bool
    use_chamfer: bool
    src_l: Optional[torch.Tensor]
    tgt_l: Optional[torch.Tensor]
    w: Optional[torch.Tensor]
    src_s: Optional[torch.Tensor]
    target: Optional[ChamferTarget]
    trunc_sq: Optional[float]
    w_cd: float

    @property
    def num_landmarks(self) -> int:
        return 0 if self.src_l is None else int(self.src_l.shape[0])

    def stacked(self) -> torch.Tensor:
        """(K + S, 3): the landmarks, then the chamfer sample (one encoding and one forward for both)."""
        parts = [t for t in (self.src_l, self.src_s) if t is not None]
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def advance(self, moved: torch.Tensor) -> None:
        """Replace the moving points by ``moved`` (detached, stacked as :meth:`stacked`) after a level."""
        k = self.num_landmarks
        if self.src_l is not None:
            self.src_l = moved[:k]
        if self.src_s is not None:
            self.src_s = moved[k:]


@dataclass
class _LevelOutcome:
    """One level's loss at every evaluation (before its step) and why the level stopped."""

    history: list[float]
    reason: str


class NDPOptimizer:
    """Fits a :class:`NeuralDeformationPyramid` to one pair (see the module docstring)."""

    def __init__(self, cfg: Optional[NDPConfig] = None) -> None:
        self.cfg = cfg if cfg is not None else NDPConfig()

    def fit(self, src: torch.Tensor, tgt: torch.Tensor, src_landmarks: Optional[torch.Tensor] = None,
            tgt_landmarks: Optional[torch.Tensor] = None, weights: Optional[torch.Tensor] = None,
            callbacks: Sequence[Callback] = ()) -> DeformationResult:
        """Optimise the pyramid level by level.

        Args:
            src: (N, 3) float source points; tgt: (M, 3) float target points (same device).
            src_landmarks, tgt_landmarks: (K, 3) matched positions in the source / target frame,
                or None (K = 0). Centred by their own cloud's mean.
            weights: (K,) non-negative per-landmark weights (used when ``cfg.use_confidence``), or None.
            callbacks: callables (level, iteration, loss), called after every loss evaluation.

        Returns:
            DeformationResult; the pyramid lives on src's device and dtype.

        Raises:
            ValueError: on malformed shapes or non-finite input coordinates.
        """
        cfg = self.cfg
        t_start = time.perf_counter()
        src, tgt = _clouds(src, tgt)
        src_l, tgt_l, w = self._landmarks(src_landmarks, tgt_landmarks, weights, src.device, src.dtype)
        num_landmarks = 0 if src_l is None else int(src_l.shape[0])
        mode, fallback = self._loss_mode(num_landmarks, w)
        use_landmarks = mode in ("landmark", "mixed")
        diagnostics: dict = {"fallback": fallback, "loss_mode": mode,
                             "num_landmarks": num_landmarks if use_landmarks else 0, "landmarks_given": num_landmarks}

        pyramid, inputs, samples = self._start(src, tgt, mode, src_l, tgt_l, w)
        loss_history: list[list[float]] = []
        stop_reasons: list[str] = []
        robust_scales: list[float] = []
        non_finite_levels: list[int] = []
        levels = bar(desc="deform (NDP levels)", total=pyramid.num_levels, unit="level")
        for level_idx, level in enumerate(pyramid.levels):
            pyramid.set_trainable(level_idx)
            if inputs.use_landmarks:
                scale = self._robust_scale(inputs.src_l, inputs.tgt_l, level_idx, robust_scales)
            else:
                scale = cfg.landmark_scale
            robust_scales.append(scale)
            outcome = self._fit_level(level_idx, level, inputs, scale, callbacks)
            loss_history.append(outcome.history)
            stop_reasons.append(outcome.reason)
            if outcome.reason == STOP_NON_FINITE:
                non_finite_levels.append(level_idx)
            levels.set_postfix(loss=f"{outcome.history[-1]:.4g}" if outcome.history else "-", refresh=False)
            levels.update()
        levels.close()

        pyramid.set_trainable(None)
        pyramid.eval()
        iterations = [len(h) for h in loss_history]
        converged = all(r in (STOP_LOSS, STOP_PATIENCE) for r in stop_reasons)
        diagnostics.update(
            levels=pyramid.num_levels,
            iterations=iterations,
            final_loss=[h[-1] if h else None for h in loss_history],
            stop_reasons=stop_reasons,
            non_finite_levels=non_finite_levels,
            samples=samples,
            seconds=time.perf_counter() - t_start,
        )
        if inputs.use_landmarks:
            diagnostics.update(self._landmark_diagnostics(inputs, robust_scales))
        pyramid.diagnostics = dict(diagnostics)
        return DeformationResult(pyramid, loss_history, iterations, converged, stop_reasons, diagnostics)

    def _loss_mode(self, num_landmarks: int, w: Optional[torch.Tensor]) -> tuple[str, Optional[str]]:
        """The loss mode of a solve with ``num_landmarks`` landmarks (weights ``w``) and the fallback taken, if any:
        a landmark or mixed loss with fewer than ``min_landmarks`` usable (positive-weight) landmarks falls back to
        chamfer, with a RuntimeWarning (attributed to the caller of :meth:`fit`)."""
        cfg = self.cfg
        mode = resolve_loss_mode(cfg.loss, num_landmarks, cfg.w_cd)
        if mode not in ("landmark", "mixed"):
            return mode, None
        usable = num_landmarks if w is None else int((w > 0).sum())
        if usable >= cfg.min_landmarks:
            return mode, None
        warnings.warn(f"NDP: {usable} usable landmark(s) < min_landmarks={cfg.min_landmarks}; "
                      f"falling back from the {mode} loss to chamfer", RuntimeWarning, stacklevel=3)
        return "chamfer", "chamfer"

    def _start(self, src: torch.Tensor, tgt: torch.Tensor, mode: str, src_l, tgt_l, w):
        """The initial pyramid, the centred inputs of the first level and the sample sizes [source, target].

        Sampling and initialisation come from one seeded CPU generator, so they are the same on every device.
        """
        cfg = self.cfg
        device, dtype = src.device, src.dtype
        use_landmarks = mode in ("landmark", "mixed")
        use_chamfer = mode in ("chamfer", "mixed")
        gen = torch.Generator(device="cpu").manual_seed(int(cfg.seed))
        src_mean, tgt_mean = src.mean(0), tgt.mean(0)
        s_idx = torch.randperm(src.shape[0], generator=gen)[: cfg.samples].to(device)
        t_idx = torch.randperm(tgt.shape[0], generator=gen)[: cfg.samples].to(device)
        pyramid = NeuralDeformationPyramid(cfg)
        pyramid.reset_parameters(gen)
        pyramid = pyramid.to(device=device, dtype=dtype)
        pyramid.src_mean.copy_(src_mean)
        pyramid.tgt_mean.copy_(tgt_mean)

        if use_landmarks:
            src_l, tgt_l = src_l - src_mean, tgt_l - tgt_mean
        else:
            src_l = tgt_l = w = None
        inputs = _Inputs(
            use_landmarks=use_landmarks, use_chamfer=use_chamfer, src_l=src_l, tgt_l=tgt_l, w=w,
            src_s=(src[s_idx] - src_mean) if use_chamfer else None,  # (S, 3) centred sample
            target=ChamferTarget(tgt[t_idx] - tgt_mean) if use_chamfer else None,
            trunc_sq=cfg.trunc_cd if mode == "mixed" else None,
            w_cd=cfg.w_cd if mode == "mixed" else 1.0,
        )
        return pyramid, inputs, [int(s_idx.numel()), int(t_idx.numel())]

    def _loss(self, moved: torch.Tensor, inputs: _Inputs, scale: float) -> torch.Tensor:
        """The loss of one evaluation: landmark term on ``moved[:K]``, chamfer term on ``moved[K:]``, or both."""
        cfg = self.cfg
        k = inputs.num_landmarks
        loss = None
        if inputs.use_landmarks:
            loss = landmark_loss(moved[:k], inputs.tgt_l, inputs.w, cfg.landmark_loss, scale, cfg.landmark_normalize)
        if inputs.use_chamfer:
            cd = inputs.target(moved[k:], inputs.trunc_sq, cfg.sqrt_eps)
            loss = cd if loss is None else loss + inputs.w_cd * cd
        return loss

    def _fit_level(self, level_idx: int, level, inputs: _Inputs, scale: float,
                   callbacks: Sequence[Callback]) -> _LevelOutcome:
        """Optimise level ``level_idx`` alone (fresh Adam) until :class:`EarlyStopper` or ``max_iters`` stops it,
        then move ``inputs`` by it (detached).

        A level stopped on a non-finite loss gets back the parameters of its last finite evaluation, so nothing
        NaN travels on to the next level.
        """
        cfg = self.cfg
        params = [p for p in level.parameters()]
        optim = _adam(params, cfg.lr)
        stopper = EarlyStopper.from_config(cfg)
        x_in = inputs.stacked()  # this level's inputs are fixed: concatenate and encode once
        code = level.encode(x_in)

        history: list[float] = []
        snapshot = [p.detach().clone() for p in params]
        reason = STOP_MAX_ITERS
        stepped_after_eval = False
        for it in range(cfg.max_iters):
            moved = level.move(x_in, code)
            loss = self._loss(moved, inputs, scale)
            value = float(loss.item())
            history.append(value)
            for cb in callbacks:
                cb(level_idx, it, value)
            stop = stopper.update(value)
            if stop is not None:
                reason = stop
                stepped_after_eval = False
                break
            _copy_all(snapshot, params)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            stepped_after_eval = True

        if reason == STOP_NON_FINITE:
            _copy_all(params, snapshot)  # back to the parameters of the last finite evaluation
            stepped_after_eval = True
        with torch.no_grad():
            if stepped_after_eval:  # the last evaluation predates the final step: re-evaluate
                moved = level.move(x_in, code)
            moved = moved.detach()
        inputs.advance(moved)
        return _LevelOutcome(history, reason)

    def _landmark_diagnostics(self, inputs: _Inputs, robust_scales: list[float]) -> dict:
        """Robust scales per level (robust losses only) and how many landmarks end within the trust radius."""
        cfg = self.cfg
        out: dict = {}
        if cfg.landmark_loss != "l2":
            out["robust_scale"] = robust_scales
        residuals = residual_norms(inputs.src_l, inputs.tgt_l)  # (K,) after the last level
        trust_radius = cfg.trust_factor * robust_scales[-1]
        out["landmarks_trusted"] = int((residuals < trust_radius).sum())
        out["trust_radius"] = float(trust_radius)
        out["landmark_residual_median"] = float(residuals.median()) if inputs.num_landmarks else None
        return out

    def _robust_scale(self, src_l: torch.Tensor, tgt_l: torch.Tensor, level_idx: int,
                      previous: list[float]) -> float:
        """The robust scale of level ``level_idx`` (``previous``: the scales of the levels before it)."""
        cfg = self.cfg
        if cfg.landmark_loss == "l2":
            return cfg.landmark_scale
        residuals = residual_norms(src_l, tgt_l)  # (K,) at this level's start
        floor = cfg.landmark_scale
        if cfg.landmark_noise_factor > 0 and residuals.numel():
            noise = float(residuals.quantile(cfg.landmark_noise_quantile))
            floor = max(floor, cfg.landmark_noise_factor * noise)
        if cfg.landmark_scale_decay < 1 and level_idx > 0:
            return max(floor, previous[-1] * cfg.landmark_scale_decay)
        if cfg.landmark_scale_adaptive <= 0:
            return floor
        return max(floor, cfg.landmark_scale_adaptive * float(residuals.median()))

    def _landmarks(self, src_l, tgt_l, weights, device, dtype):
        if (src_l is None) != (tgt_l is None):
            raise ValueError("src_landmarks and tgt_landmarks must both be given or both be None")
        if src_l is None:
            return None, None, None
        for label, pts in (("src_landmarks", src_l), ("tgt_landmarks", tgt_l)):
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise ValueError(f"{label} must be (K, 3), got {tuple(pts.shape)}")
        if src_l.shape != tgt_l.shape:
            raise ValueError(f"src_landmarks {tuple(src_l.shape)} and tgt_landmarks "
                             f"{tuple(tgt_l.shape)} must have the same shape")
        src_l = src_l.to(device=device, dtype=dtype)
        tgt_l = tgt_l.to(device=device, dtype=dtype)
        keep = torch.isfinite(src_l).all(1) & torch.isfinite(tgt_l).all(1)
        w = None
        if weights is not None and self.cfg.use_confidence:
            if weights.shape != (src_l.shape[0],):
                raise ValueError(f"weights must be ({src_l.shape[0]},), got {tuple(weights.shape)}")
            w = weights.to(device=device, dtype=dtype)
            keep &= torch.isfinite(w)
            w = w.clamp_min(0)
        if not bool(keep.all()):
            src_l, tgt_l = src_l[keep], tgt_l[keep]
            w = None if w is None else w[keep]
        return src_l, tgt_l, w
