"""The Diff-PCR network: KPConv backbone → coarse nodes and features C → Lepard head → denoiser g_θ; its training
objective, DDIM sampling, correspondence extraction and checkpoints.

- ``DiffPCR.training_step`` (paper "Framework Training", Algorithm 2): E⁰ = ``gt.coarse_gt_matrix`` (mutual nearest
  neighbours of the GT-warped source nodes and the target nodes within ``loss.gt_match_radius``);
  L_M + L_W on the Lepard head's matrix and rigid fit; t ~ U{0..T−1} per sample (docs/DIFFPCR.md §R12 #12);
  E^t = q_sample(E⁰, t) without gradient; Ê_0 = g_θ(E^t, t, C) (already Sinkhorn-projected);
  L_simple = focal(Ê_0, E⁰); L = w_M L_M + w_W L_W + w_S L_simple (``losses.total_loss``).
- ``DiffPCR.sample`` (Algorithm 3): DDIM with S steps (20) and η (0) from E^T = Gaussian noise or the Lepard matrix
  (``init = "backbone"``, §R12 #3). S = 0 returns the Lepard matrix itself: that is the ``oneshot`` matcher.
  The denoiser's input transform is the identity in training and sampling alike (§R12 #2; the module is built
  that way, ``Denoiser.project_input``), so nothing here switches it.
- ``extract_correspondences`` (§R11): mutual nearest neighbours of the final matrix above a threshold (0.2).
- ``sample_and_extract``: the one inference path of a pair (cap, encode, sample, extract), used by the matcher
  plugins, training's validation (``match_pair``), the results page, the figures and the ablation; it returns the
  per-step matrices and the encode / sampling seconds on request, so no caller needs a second path.
- Checkpoints hold tensors and plain Python values only (``torch.load(weights_only=True)`` reads them) and the
  config as ``config.to_dict``; the neighbour limits K_l travel inside it and are never recomputed at test time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import numbers
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import numpy as np
import torch
from torch import nn

from nonrigid.devices import synchronize
from nonrigid.errors import InputError
from nonrigid.ops.knn import knn
from nonrigid.types import Correspondences, PointCloudPair

from .backbone import KPFCNBackbone
from .config import DiffPCRConfig, from_dict, to_dict
from .data import TrainBatch
from .denoiser import Denoiser
from .diffusion import CosineSchedule, ddim_sample, q_sample, sample_timesteps
from .gt import coarse_gt_flow, gt_warp, mutual_nn_matrix
from .lepard import InitialMatch, LepardHead
from .losses import focal_loss, lepard_loss, mutual_matches, total_loss
from .preprocess import (CAP_RULES, KPBatch, build_batch, cap_indices, grid_cap_indices, level_grid_sizes,
                         used_upsample_levels)
from .types import CoarseFeatures

__all__ = [
    "DiffPCR",
    "SampleResult",
    "extract_correspondences",
    "prepare_clouds",
    "inference",
    "encode_pair",
    "PairMatch",
    "sample_and_extract",
    "match_pair",
    "grid_offsets",
    "match_with_offsets",
    "coarse_voxel_size",
    "offset_copies",
    "merge_copies",
    "grid_support",
    "needs_find_unused_parameters",
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "checkpoint_payload",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "architecture_differences",
]

CHECKPOINT_FORMAT = "diffpcr-checkpoint"
CHECKPOINT_VERSION = 1
# Config sections (and backbone fields) that define the network and its input; a checkpoint whose values differ
# from the model's here cannot be loaded into it. neighbour_limits / max_points are preprocessing caps that travel
# with the checkpoint, so they are not compared.
_ARCH_SECTIONS = ("backbone", "transformer", "denoiser", "diffusion")
_NOT_ARCH = {("backbone", "neighbour_limits"), ("backbone", "max_points")}


class SampleResult(NamedTuple):
    """Output of ``DiffPCR.sample``.

    matrix: (B, N, M) the final matching matrix in [0, 1], 0 at padding: the last Ê_0 (paper), the Lepard matrix
        when steps = 0, sigmoid(E_final) with ``sampler.compat_official`` (§R12 #5).
    initial: the Lepard head's output when it was computed (steps = 0 or init = "backbone"), else None.
    trajectory: the Ê_0 of every reverse step in order, when asked for (steps = 0: the Lepard matrix), else None.
    steps: S, the number of denoiser calls.
    """

    matrix: torch.Tensor
    initial: Optional[InitialMatch]
    trajectory: Optional[tuple]
    steps: int


def needs_find_unused_parameters(cfg: DiffPCRConfig) -> bool:
    """Whether some parameter gets no gradient from ``training_step`` (DDP must then search for unused ones).

    - ``compat_official`` matching heads use W_P on both sides, so their W_Q exists but is unused (§R12 #8);
    - ``loss.positioning_weight == 0`` leaves the positioning heads unsupervised (their fit only moves a
      gradient-free positional encoding);
    - a zero ``loss.matching_weight`` still back-propagates through the warping loss, a zero
      ``loss.simple_weight`` leaves the denoiser without gradient.
    """
    return bool(cfg.transformer.compat_official or cfg.denoiser.compat_official
                or cfg.loss.positioning_weight == 0 or cfg.loss.simple_weight == 0
                or cfg.loss.matching_weight == 0 and cfg.loss.warp_weight == 0)


class DiffPCR(nn.Module):
    """Backbone + Lepard head + denoiser (``cfg``: a ``DiffPCRConfig``; see the module docstring).

    ``forward(batch: TrainBatch, generator=None) -> dict`` is ``training_step`` (so that DistributedDataParallel,
    which hooks ``forward``, wraps the training objective).
    """

    def __init__(self, cfg: DiffPCRConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = KPFCNBackbone(cfg.backbone)
        self.lepard = LepardHead(cfg.transformer)
        self.denoiser = Denoiser(cfg.denoiser)
        self.schedule = CosineSchedule.from_config(cfg.diffusion)

    # ------------------------------------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return self.backbone.coarse_out.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.backbone.coarse_out.weight.dtype

    def encode(self, batch: KPBatch) -> CoarseFeatures:
        """Coarse nodes P̂, Q̂ and features F (padded): the fixed condition C of g_θ."""
        return self.backbone(batch)

    def build_batch(self, src_list: list, tgt_list: list) -> KPBatch:
        """``preprocess.build_batch`` of (N_i, 3) clouds in the model's dtype, on the model's device (upsample
        neighbours only at the levels the backbone reads)."""
        kp = build_batch([s.detach().to("cpu", self.dtype) for s in src_list],
                         [t.detach().to("cpu", self.dtype) for t in tgt_list], self.cfg.backbone,
                         used_upsample_levels(self.cfg.backbone))
        return kp.to(self.device)

    def gt_targets(self, coarse: CoarseFeatures, batch: TrainBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """(E⁰ (B, N, M) in {0, 1}, GT warp R(c + f) + t of the source nodes (B, N, 3)), no gradient.

        E⁰ = mutual nearest neighbours of the warped source nodes and the target nodes within
        ``loss.gt_match_radius`` (§R9; ``gt.coarse_gt_matrix`` split in two so that L_W can reuse the
        warp).
        """
        lc = self.cfg.loss
        with torch.no_grad():
            flow = coarse_gt_flow(coarse.src_points, coarse.src_mask, batch.dense_src, batch.s2t_flow,
                                  k=lc.gt_flow_k, min_dist=lc.gt_flow_min_dist)
            warped = gt_warp(coarse.src_points, flow, batch.rot, batch.trans)
            e0 = mutual_nn_matrix(warped, coarse.tgt_points, coarse.src_mask, coarse.tgt_mask, lc.gt_match_radius)
        return e0, warped

    # ------------------------------------------------------------------------------------------------ training
    def forward(self, batch: TrainBatch, generator: Optional[torch.Generator] = None) -> dict:
        return self.training_step(batch, generator)

    def training_step(self, batch: TrainBatch, generator: Optional[torch.Generator] = None) -> dict:
        """The training objective of one batch (no optimiser step).

        Args:
            batch: a ``data.TrainBatch`` on the model's device.
            generator: draws t and ε (on the model's device); None = the global RNG.

        Returns:
            {"loss": L, "matching": L_M, "warping": L_W, "simple": L_simple, "recall": coarse recall of the Lepard
            matrix, "num_gt": number of E⁰ matches} as 0-dim tensors; only "loss" carries a gradient.
        """
        if not isinstance(batch, TrainBatch):
            raise ValueError(f"training_step expects a diffpcr.data.TrainBatch, got {type(batch).__name__}")
        cfg = self.cfg
        coarse = self.encode(batch.kp)
        e0, warped = self.gt_targets(coarse, batch)
        initial = self.lepard(coarse)

        b = e0.shape[0]
        device = e0.device
        t = sample_timesteps(b, self.schedule, cfg.diffusion.t_per_sample, generator, device)
        with torch.no_grad():
            noise = torch.randn(e0.shape, generator=generator, dtype=e0.dtype,
                                device=generator.device if generator is not None else device).to(device)
            e_t = q_sample(e0, t, noise, self.schedule)  # Algorithm 2 line 4, no gradient (§R9)
        out = self.denoiser(e_t, t, coarse)

        lc = cfg.loss
        lepard = lepard_loss(initial, e0, coarse.src_points, warped, coarse.src_mask, coarse.tgt_mask, lc)
        simple = focal_loss(out.e0_hat, e0, coarse.src_mask, coarse.tgt_mask, lc.focal_alpha, lc.focal_gamma,
                            lc.focal_eps, lc.focal_balanced)
        loss = total_loss(lepard.matching, lepard.warping, simple, lc)
        return {
            "loss": loss,
            "matching": lepard.matching.detach(),
            "warping": lepard.warping.detach(),
            "simple": simple.detach(),
            "recall": lepard.recall.detach(),
            "num_gt": e0.sum().detach(),
        }

    # ------------------------------------------------------------------------------------------------ sampling
    def sample(
        self,
        coarse: CoarseFeatures,
        steps: Optional[int] = None,
        eta: Optional[float] = None,
        init: Optional[str] = None,
        generator: Optional[torch.Generator] = None,
        return_trajectory: bool = False,
        start_step: Optional[int] = None,
    ) -> SampleResult:
        """Reverse DDIM sampling of the matching matrix (paper Algorithm 3).

        Args:
            coarse: the condition C (``encode``'s output).
            steps: S ≥ 0 denoiser calls (None = ``sampler.steps``, 20); 0 = the Lepard matrix (``oneshot``).
            eta: η ∈ [0, 1] (None = ``sampler.eta``, 0: deterministic).
            init: "gaussian" (E^T ~ N(0, I)) or "backbone" (E^T = the Lepard matrix) (None = ``sampler.init``).
            generator: for E^T and the σz terms; must live on the model's device. None = the global RNG.
            return_trajectory: keep every Ê_0.
            start_step: τ_0 (None = ``sampler.start_step``, None = T − 1).

        Returns:
            SampleResult (see its fields).
        """
        sc = self.cfg.sampler
        steps = sc.steps if steps is None else int(steps)
        eta = sc.eta if eta is None else float(eta)
        init = sc.init if init is None else str(init)
        start_step = sc.start_step if start_step is None else start_step
        if steps < 0:
            raise ValueError(f"sample needs steps >= 0, got {steps}")
        if init not in ("gaussian", "backbone"):
            raise ValueError(f"sample: init must be 'gaussian' or 'backbone', got {init!r}")
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"sample: eta must lie in [0, 1], got {eta}")
        valid = coarse.src_mask[:, :, None] & coarse.tgt_mask[:, None, :]  # (B, N, M)
        initial = self.lepard(coarse) if steps == 0 or init == "backbone" else None
        if steps == 0:
            traj = (initial.matrix,) if return_trajectory else None
            return SampleResult(initial.matrix, initial, traj, 0)

        feats = coarse.src_feats
        shape = valid.shape
        if init == "gaussian":
            e_init = torch.randn(shape, generator=generator, dtype=feats.dtype,
                                 device=generator.device if generator is not None else feats.device).to(feats.device)
        else:
            e_init = initial.matrix

        def denoise(e_t, t):
            return self.denoiser(e_t, t, coarse).e0_hat

        result = ddim_sample(denoise, e_init, steps, eta, self.schedule, generator, start_step=start_step,
                             return_trajectory=return_trajectory, noise_at_last=sc.compat_official)
        if sc.compat_official:  # the shipped code returns sigmoid(E_final) (§R12 #5)
            matrix = torch.sigmoid(result.state)
        else:
            matrix = result.e0_hat
        matrix = torch.where(valid, matrix, torch.zeros_like(matrix))
        return SampleResult(matrix, initial, result.trajectory, steps)


# ---------------------------------------------------------------------------------------------------------------
# correspondences and the single-pair path used by the matcher plugins and validation


def extract_correspondences(
    matrix: torch.Tensor,
    src_nodes: torch.Tensor,
    tgt_nodes: torch.Tensor,
    src_cloud: torch.Tensor,
    tgt_cloud: torch.Tensor,
    threshold: float = 0.2,
    mutual: bool = True,
    meta: Optional[dict] = None,
) -> Correspondences:
    """Coarse correspondences of one pair from its final matrix (§R11).

    Keeps (i, j) with matrix[i, j] > threshold that is (if ``mutual``) both the row and the column maximum.

    Args:
        matrix: (N, M) final matrix in [0, 1] of the pair's valid nodes (no padding).
        src_nodes: (N, 3) source superpoints P̂; tgt_nodes: (M, 3) target superpoints Q̂.
        src_cloud: (P, 3) the pair's source points; tgt_cloud: (Q, 3) its target points (indices refer to these).
        threshold, mutual: the selection rule; meta: provenance stored in the result.

    Returns:
        Correspondences on ``src_cloud``'s device and dtype: src_points / tgt_points = P̂[i], Q̂[j] (the NDP
        landmarks), src_idx / tgt_idx = the input point nearest to each of them, confidence = matrix[i, j]
        (clamped to [0, 1]); rows ordered by (i, j).
    """
    n, m = src_nodes.shape[0], tgt_nodes.shape[0]
    if matrix.shape != (n, m) or src_nodes.shape != (n, 3) or tgt_nodes.shape != (m, 3):
        raise ValueError(f"extract_correspondences expects matrix (N, M) with nodes (N, 3), (M, 3); got "
                         f"{tuple(matrix.shape)}, {tuple(src_nodes.shape)}, {tuple(tgt_nodes.shape)}")
    for name, cloud in (("src_cloud", src_cloud), ("tgt_cloud", tgt_cloud)):
        if cloud.ndim != 2 or cloud.shape[1] != 3 or cloud.shape[0] == 0:
            raise ValueError(f"extract_correspondences expects a non-empty {name} (P, 3), got {tuple(cloud.shape)}")
    keep = mutual_matches(matrix[None], threshold, mutual)[0]  # (N, M) bool
    i, j = keep.nonzero(as_tuple=True)
    like = src_cloud
    src_points = src_nodes[i].to(device=like.device, dtype=like.dtype)
    tgt_points = tgt_nodes[j].to(device=like.device, dtype=like.dtype)
    conf = matrix[i, j].clamp(0.0, 1.0).to(device=like.device, dtype=like.dtype)
    src_idx = knn(src_points, src_cloud, k=1).idx[:, 0] if len(i) else i.new_zeros(0).to(like.device)
    tgt_idx = knn(tgt_points, tgt_cloud.to(like), k=1).idx[:, 0] if len(i) else i.new_zeros(0).to(like.device)
    return Correspondences(src_idx=src_idx.to(like.device), tgt_idx=tgt_idx.to(like.device), src_points=src_points,
                           tgt_points=tgt_points, confidence=conf, meta=dict(meta or {}))


def prepare_clouds(pair: PointCloudPair, max_points: int, generator: Optional[torch.Generator] = None,
                   cap: str = "grid") -> tuple[torch.Tensor, torch.Tensor]:
    """The pair's clouds capped at ``max_points`` each: ((N', 3), (M', 3)).

    ``cap`` (``preprocess.CAP_RULES``): ``"grid"`` keeps ``preprocess.grid_cap_indices`` (an even spread, the same
    for every seed: the inference default, ``diffpcr.matcher.MatcherOptions.cap``); ``"random"`` draws
    ``preprocess.cap_indices`` from ``generator`` (the reference loader's rule, as training draws)."""
    if cap == "random":
        src_keep = cap_indices(pair.src.shape[0], int(max_points), generator)
        tgt_keep = cap_indices(pair.tgt.shape[0], int(max_points), generator)
    elif cap == "grid":
        src_keep = grid_cap_indices(pair.src, int(max_points))
        tgt_keep = grid_cap_indices(pair.tgt, int(max_points))
    else:
        raise ValueError(f"cap must be one of {', '.join(CAP_RULES)}, got {cap!r}")
    return pair.src[src_keep.to(pair.src.device)], pair.tgt[tgt_keep.to(pair.tgt.device)]


@contextlib.contextmanager
def inference(model: DiffPCR):
    """Eval mode and no gradient inside the block; the model's training flag is restored afterwards."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield model
    finally:
        model.train(was_training)


def encode_pair(model: DiffPCR, pair: PointCloudPair, max_points: int, seed: int, cap: str = "grid"
                ) -> tuple[CoarseFeatures, torch.Generator]:
    """The clouds capped at ``max_points`` (rule ``cap`` of :func:`prepare_clouds`; a random cap draws from a CPU
    generator seeded with ``seed``), encoded without gradient, and
    a generator on the model's device seeded with ``seed``, in the state ``sample_and_extract`` samples with:
    (coarse features, device generator). ``sample_and_extract`` encodes with it (its first half)."""
    cpu_gen = torch.Generator().manual_seed(int(seed))
    src, tgt = prepare_clouds(pair, int(max_points), cpu_gen, cap)
    dev_gen = torch.Generator(device=model.device).manual_seed(int(seed))
    with inference(model):
        coarse = model.encode(model.build_batch([src], [tgt]))
    return coarse, dev_gen


@dataclass
class PairMatch:
    """What :func:`sample_and_extract` returns for one pair.

    correspondences: the matches (``Correspondences`` on ``pair.src``'s device; ``meta`` names the matcher, steps,
        eta, init, threshold, mutual, superpoint counts and preset).
    coarse: the encoded pair (``CoarseFeatures``, a batch of one): pass it back as ``coarse=`` to sample another
        setting of the same pair (same ``max_points`` and ``seed``) without encoding it again.
    matrix: (N, M) the final matrix over the valid superpoints (``SampleResult.matrix`` without padding).
    trajectory: with ``trajectory=True``, S + 1 matrices (N, M): index 0 the Lepard head's matrix (what
        ``oneshot`` matches), index k ≥ 1 the Ê_0 of the k-th denoiser call (the last is ``matrix`` except with
        ``sampler.compat_official``, whose output is sigmoid(E^0)); else None.
    steps: S, the number of denoiser calls.
    encode_s: seconds spent capping, batching and encoding (0.0 when ``coarse`` was given).
    sample_s: seconds spent sampling and extracting ``correspondences``. Both clocks are read after the device
        finished its queued work (``nonrigid.devices.synchronize``).
    """

    correspondences: Correspondences
    coarse: CoarseFeatures
    matrix: torch.Tensor
    trajectory: Optional[tuple]
    steps: int
    encode_s: float
    sample_s: float
    _extract: Callable[[torch.Tensor, Optional[dict]], Correspondences] = field(repr=False, compare=False)

    def correspondences_at(self, step: int) -> Correspondences:
        """The matches of trajectory step ``step`` (0 = the Lepard head's matrix), extracted with the same
        threshold, mutual rule and clouds as ``correspondences``; needs ``trajectory=True``."""
        if self.trajectory is None:
            raise ValueError("correspondences_at needs sample_and_extract(..., trajectory=True)")
        if not 0 <= int(step) < len(self.trajectory):
            raise ValueError(f"step must lie in [0, {len(self.trajectory) - 1}], got {step}")
        return self._extract(self.trajectory[int(step)], {**self.correspondences.meta, "trajectory_step": int(step)})


def sample_and_extract(
    model: DiffPCR,
    pair: PointCloudPair,
    *,
    steps: Optional[int] = None,
    eta: Optional[float] = None,
    init: Optional[str] = None,
    start_step: Optional[int] = None,
    threshold: Optional[float] = None,
    mutual: Optional[bool] = None,
    max_points: Optional[int] = None,
    seed: int = 0,
    cap: str = "grid",
    matcher: str = "diffpcr",
    coarse: Optional[CoarseFeatures] = None,
    trajectory: bool = False,
) -> PairMatch:
    """Correspondences of one pair: cap the clouds, build the batch, encode, sample, extract (no gradient, eval
    mode; the model's training flag is restored). The one inference path of a pair.

    Arguments left None come from ``model.cfg`` (sampler, correspondence, backbone.max_points). ``seed`` fixes the
    subsampling (a CPU generator) and E^T / σz (a generator on the model's device): same seed, same output.

    Args:
        model, pair: the network and the pair (``pair.src`` (P, 3), ``pair.tgt`` (Q, 3); indices refer to them).
        steps, eta, init, start_step: the sampler (``DiffPCR.sample``); steps = 0 is the Lepard matrix.
        threshold, mutual: the selection rule (``extract_correspondences``).
        max_points, seed: the cap per cloud and the seed.
        cap: how a cloud above the cap is cut (:func:`prepare_clouds`).
        matcher: the name recorded in the correspondences' ``meta``.
        coarse: the pair already encoded (``PairMatch.coarse`` of an earlier call with the same ``max_points``,
            ``cap`` and ``seed``): skips capping and encoding, the sampler is seeded as if it had encoded.
        trajectory: also return every step's matrix (``PairMatch.trajectory``, ``PairMatch.correspondences_at``).

    Returns:
        PairMatch (see its fields).
    """
    cfg = model.cfg
    threshold = cfg.correspondence.threshold if threshold is None else float(threshold)
    mutual = cfg.correspondence.mutual if mutual is None else bool(mutual)
    max_points = cfg.backbone.max_points if max_points is None else int(max_points)
    encode_s = 0.0
    if coarse is None:
        t0 = time.perf_counter()
        coarse, _ = encode_pair(model, pair, max_points, seed, cap)
        synchronize(model.device)
        encode_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    dev_gen = torch.Generator(device=model.device).manual_seed(int(seed))  # as encode_pair's: fresh per call
    n, m = int(coarse.src_mask[0].sum()), int(coarse.tgt_mask[0].sum())
    src_nodes, tgt_nodes = coarse.src_points[0, :n], coarse.tgt_points[0, :m]

    def extract(matrix: torch.Tensor, meta: Optional[dict]) -> Correspondences:
        return extract_correspondences(matrix, src_nodes, tgt_nodes, pair.src, pair.tgt, threshold, mutual, meta)

    with inference(model):
        result = model.sample(coarse, steps=steps, eta=eta, init=init, generator=dev_gen, start_step=start_step,
                              return_trajectory=trajectory)
        matrices = None
        if trajectory:
            if result.steps == 0:
                matrices = (result.matrix,)
            else:
                lepard = result.initial if result.initial is not None else model.lepard(coarse)
                matrices = (lepard.matrix, *result.trajectory)
            matrices = tuple(e[0, :n, :m] for e in matrices)
    sc = cfg.sampler
    used_steps = result.steps
    meta = {
        "matcher": matcher,
        "steps": used_steps,
        "eta": (sc.eta if eta is None else float(eta)) if used_steps else None,
        "init": (sc.init if init is None else str(init)) if used_steps else None,
        "threshold": threshold,
        "mutual": mutual,
        "num_superpoints": {"src": n, "tgt": m},
        "cap": cap,
        "preset": cfg.preset,
    }
    matrix = result.matrix[0, :n, :m]
    corr = extract(matrix, meta)
    synchronize(model.device)
    return PairMatch(corr, coarse, matrix, matrices, used_steps, encode_s, time.perf_counter() - t0, extract)


def match_pair(model: DiffPCR, pair: PointCloudPair, **options) -> Correspondences:
    """``sample_and_extract(model, pair, **options).correspondences``: the matches alone (same keyword arguments)."""
    return sample_and_extract(model, pair, **options).correspondences


def _radical_inverse(index: int, base: int) -> float:
    """The van der Corput radical inverse of ``index`` in ``base``: its digits mirrored about the point."""
    value, scale = 0.0, 1.0 / base
    while index > 0:
        index, digit = divmod(index, base)
        value += digit * scale
        scale /= base
    return value


def grid_offsets(count: int, spacing: float) -> torch.Tensor:
    """(count, 3) float64 translations: the first ``count`` points of the Halton sequence in bases 2, 3, 5 (the
    first is the origin), times ``spacing``. With ``spacing`` the coarse voxel size, every further offset moves
    the voxel lattice of the coarse level, and of the finer ones, by a different fraction of a voxel on each axis."""
    if int(count) < 1:
        raise ValueError(f"grid_offsets needs count >= 1, got {count}")
    rows = [[_radical_inverse(k, b) for b in (2, 3, 5)] for k in range(int(count))]
    return torch.tensor(rows, dtype=torch.float64) * float(spacing)


def coarse_voxel_size(model: DiffPCR) -> float:
    """The voxel size of the model's coarse level: the spacing of its superpoints, the unit of the grid offsets
    and of ``grid_support_radius``."""
    return level_grid_sizes(model.cfg.backbone)[model.cfg.backbone.coarse_level]


def offset_copies(model: DiffPCR, pair: PointCloudPair, offsets: int, start: int = 0,
                  **options) -> list[Correspondences]:
    """The matches of copies ``start`` .. ``offsets`` − 1 of ``pair``, the k-th translated as a whole by the k-th
    of :func:`grid_offsets` (the coarse level's voxel size; copy 0 is the pair itself), matched by
    :func:`match_pair` with the same ``options`` (seed included) and moved back. The offsets are a sequence, so
    the first k copies of any count are the same copies."""
    offsets = int(offsets)
    if offsets < 1 or not 0 <= int(start) < offsets:
        raise ValueError(f"offset_copies needs offsets >= 1 and 0 <= start < offsets, got {offsets}, {start}")
    parts = []
    for delta in grid_offsets(offsets, coarse_voxel_size(model))[int(start):]:
        shift = delta.to(device=pair.src.device, dtype=pair.src.dtype)
        moved = dataclasses.replace(pair, src=pair.src + shift, tgt=pair.tgt + shift)
        corr = match_pair(model, moved, **options)
        parts.append(Correspondences(corr.src_idx, corr.tgt_idx, corr.src_points - shift.to(corr.src_points),
                                     corr.tgt_points - shift.to(corr.tgt_points), corr.confidence, corr.meta))
    return parts


def grid_support(src_points: torch.Tensor, tgt_points: torch.Tensor, copy: torch.Tensor, radius: float,
                 chunk: int = 1024) -> torch.Tensor:
    """(N,) long: for every match i, the number of *other* copies c (``copy`` (N,) long, the copy of each match)
    with at least one match j of copy c within ``radius`` of match i in both clouds:
    ‖src_j − src_i‖ < radius and ‖tgt_j − tgt_i‖ < radius. Rows ``chunk`` at a time (memory chunk × N)."""
    n = int(src_points.shape[0])
    out = torch.zeros(n, dtype=torch.long, device=src_points.device)
    if n == 0:
        return out
    copies = int(copy.max()) + 1
    for start in range(0, n, int(chunk)):
        stop = min(n, start + int(chunk))
        near = ((torch.cdist(src_points[start:stop], src_points) < radius)
                & (torch.cdist(tgt_points[start:stop], tgt_points) < radius))
        hits = torch.zeros(stop - start, copies, dtype=torch.float32, device=src_points.device)
        hits.index_add_(1, copy, near.to(torch.float32))
        hits[torch.arange(stop - start, device=hits.device), copy[start:stop]] = 0  # its own copy does not count
        out[start:stop] = (hits > 0).sum(1)
    return out


def merge_copies(parts: list[Correspondences], support: float = 0.0, support_radius: float = 0.0) -> Correspondences:
    """The matches of the copies of :func:`offset_copies` put together: rows of the first copy, then the second's,
    ...; a superpoint pair found by two copies (the same positions) kept once, with the higher confidence.

    ``support`` q > 0 first keeps only the matches that at least ⌈q · (copies − 1)⌉ other copies repeat
    (:func:`grid_support` within ``support_radius``, in the clouds' units): a match that only one grid gives is
    likelier to be wrong than one the other grids find again. ``meta`` is the first copy's, plus ``grid_offsets``
    (the count), ``offset_counts`` (matches per copy) and, with a support, ``grid_support`` (the fraction, the
    radius, the copies needed, the matches given and those the test kept, before duplicates are merged)."""
    if not parts:
        raise ValueError("merge_copies needs at least one copy")
    src_points = torch.cat([c.src_points for c in parts])
    tgt_points = torch.cat([c.tgt_points for c in parts])
    confidence = torch.cat([c.confidence for c in parts])
    src_idx, tgt_idx = torch.cat([c.src_idx for c in parts]), torch.cat([c.tgt_idx for c in parts])
    meta = {**parts[0].meta, "grid_offsets": len(parts), "offset_counts": [len(c) for c in parts]}
    rows = torch.arange(src_points.shape[0], device=src_points.device)
    if support > 0:
        copy = torch.cat([torch.full((len(c),), k, dtype=torch.long, device=src_points.device)
                          for k, c in enumerate(parts)])
        need = math.ceil(float(support) * (len(parts) - 1) - 1e-9)
        counts = grid_support(src_points, tgt_points, copy, float(support_radius))
        rows = rows[counts >= need]
        meta["grid_support"] = {"fraction": float(support), "radius": float(support_radius), "copies_needed": need,
                                "given": int(src_points.shape[0]), "kept": int(rows.numel())}
    keep = rows[_first_of_duplicates(torch.cat([src_points[rows], tgt_points[rows]], dim=1), confidence[rows])]
    return Correspondences(src_idx[keep], tgt_idx[keep], src_points[keep], tgt_points[keep], confidence[keep], meta)


def match_with_offsets(model: DiffPCR, pair: PointCloudPair, offsets: int, support: float = 0.0,
                       support_radius: float = 0.5, **options) -> Correspondences:
    """The matches of ``offsets`` copies of ``pair`` on shifted grids (:func:`offset_copies`), put together by
    :func:`merge_copies`; ``support_radius`` is in coarse voxels here (0.5: half a voxel).

    A translation of both clouds changes no distance between them, but it moves the voxel grids the backbone
    subsamples on (their origin is a multiple of the voxel size, ``preprocess``): each copy has other superpoints,
    so other nodes to match. ``offsets`` = 1 is :func:`match_pair` (no support test: there is no other copy)."""
    offsets = int(offsets)
    if offsets < 1:
        raise ValueError(f"match_with_offsets needs offsets >= 1, got {offsets}")
    if offsets == 1:
        return match_pair(model, pair, **options)
    return merge_copies(offset_copies(model, pair, offsets, **options), support=support,
                        support_radius=float(support_radius) * coarse_voxel_size(model))


def _first_of_duplicates(rows: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """Indices (ascending) of one row per distinct ``rows`` (K, D) value: the one with the highest confidence,
    the first of equals."""
    if rows.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=rows.device)
    _, inverse = torch.unique(rows, dim=0, return_inverse=True)
    group = inverse.cpu().numpy()
    order = np.lexsort((np.arange(len(group)), -confidence.detach().cpu().double().numpy(), group))
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order][1:] != group[order][:-1]
    return torch.from_numpy(np.sort(order[first])).to(device=rows.device, dtype=torch.long)


# ---------------------------------------------------------------------------------------------------------------
# checkpoints


class Checkpoint(NamedTuple):
    """A loaded checkpoint: config (DiffPCRConfig, neighbour limits included), model_state (state dict),
    payload (the whole dict: optimizer, scheduler, epoch, step, rng, ...), path."""

    config: DiffPCRConfig
    model_state: dict
    payload: dict
    path: Path


def _cpu_state(state, where: str = "checkpoint") -> object:
    """A (nested) state of CPU tensors and builtin values only, so that ``torch.load(weights_only=True)`` reads
    it back (str/number subclasses such as ``torch.__version__`` or numpy scalars become builtins).

    Raises TypeError naming the entry for anything else (found at save time, not at load time)."""
    if isinstance(state, torch.Tensor):
        return state.detach().cpu()
    if isinstance(state, dict):
        return {(k if isinstance(k, (int, str)) else str(k)): _cpu_state(v, f"{where}.{k}") for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        items = [_cpu_state(v, f"{where}[{i}]") for i, v in enumerate(state)]
        return items if isinstance(state, list) else tuple(items)
    if state is None or type(state) in (bool, int, float, str):
        return state
    if isinstance(state, str):
        return str(state)
    if isinstance(state, (bool, np.bool_)):
        return bool(state)
    if isinstance(state, numbers.Integral):
        return int(state)
    if isinstance(state, numbers.Real):
        return float(state)
    raise TypeError(f"{where}: {type(state).__name__} cannot be stored in a weights-only checkpoint")


def checkpoint_payload(model: DiffPCR, **extra) -> dict:
    """The dict ``save_checkpoint`` writes: format, version, config (to_dict), neighbour_limits, model state (CPU
    tensors), plus ``extra`` (optimizer/scheduler state dicts, epoch, step, rng, ...: tensors and plain values)."""
    cfg = model.cfg
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": to_dict(cfg),
        "neighbour_limits": None if cfg.backbone.neighbour_limits is None else list(cfg.backbone.neighbour_limits),
        "model": _cpu_state(model.state_dict()),
        "torch_version": str(torch.__version__),
    }
    payload.update({k: _cpu_state(v, k) for k, v in extra.items()})
    return payload


def save_checkpoint(path: str | os.PathLike, model: DiffPCR, **extra) -> Path:
    """Write ``checkpoint_payload(model, **extra)`` atomically (``nonrigid.fsutil.atomic_path``)."""
    from nonrigid.fsutil import atomic_path

    path = Path(path)
    payload = checkpoint_payload(model, **extra)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def architecture_differences(a: DiffPCRConfig, b: DiffPCRConfig) -> list[str]:
    """"section.field: a_value != b_value" for every network-defining field where ``a`` and ``b`` differ."""
    da, db = to_dict(a), to_dict(b)
    out = []
    for section in _ARCH_SECTIONS:
        for key in sorted(set(da[section]) | set(db[section])):
            if (section, key) in _NOT_ARCH:
                continue
            va, vb = da[section].get(key), db[section].get(key)
            if va != vb:
                out.append(f"{section}.{key}: {va!r} != {vb!r}")
    return out


def load_checkpoint(
    path: str | os.PathLike,
    map_location: str | torch.device = "cpu",
    *,
    preset: Optional[str] = None,
    model: Optional[DiffPCR] = None,
) -> Checkpoint:
    """Read a checkpoint written by ``save_checkpoint`` (``torch.load(weights_only=True)``).

    Args:
        path: the .pt file; map_location: where tensors land ("cpu", "cuda", a torch.device).
        preset: when given, the checkpoint's preset must be this one.
        model: when given, the checkpoint's network-defining config must equal ``model.cfg``
            (``architecture_differences``) and its state dict must load into it (the model is left unchanged).

    Raises:
        InputError(path, ...): the file is missing, unreadable, not a Diff-PCR checkpoint, its config is invalid,
        its preset differs from ``preset``, or it does not match ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint file not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # unpickling, zip and I/O errors all mean: not a checkpoint we can read
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        # torch's weights-only refusal puts the reason on an "...error: ..." line after its advice
        first = next((ln for ln in lines if "error:" in ln.lower()), lines[0] if lines else type(exc).__name__)
        raise InputError(path, f"not a readable checkpoint ({first})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a Diff-PCR checkpoint (no format {CHECKPOINT_FORMAT!r}; write one with "
                               "`nonrigid train`)")
    if int(payload.get("version", -1)) > CHECKPOINT_VERSION:
        raise InputError(path, f"checkpoint version {payload.get('version')} is newer than this code "
                               f"({CHECKPOINT_VERSION})")
    if not isinstance(payload.get("config"), dict) or not isinstance(payload.get("model"), dict):
        raise InputError(path, "checkpoint has no config or no model state")
    try:
        cfg = from_dict(payload["config"])
    except InputError as exc:
        raise InputError(path, f"checkpoint config is invalid ({exc.message})") from None
    if preset is not None and cfg.preset != preset:
        raise InputError(path, f"checkpoint was trained with preset {cfg.preset!r}, but preset {preset!r} was "
                               "requested")
    if model is not None:
        diffs = architecture_differences(cfg, model.cfg)
        if diffs:
            shown = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "")
            raise InputError(path, f"checkpoint config does not match the model (checkpoint != model: {shown})")
        own = model.state_dict()
        missing = sorted(set(own) - set(payload["model"]))
        unexpected = sorted(set(payload["model"]) - set(own))
        wrong = sorted(k for k in set(own) & set(payload["model"]) if own[k].shape != payload["model"][k].shape)
        if missing or unexpected or wrong:
            raise InputError(path, f"checkpoint weights do not fit the model (missing {missing[:3]}, unexpected "
                                   f"{unexpected[:3]}, wrong shape {wrong[:3]})")
    return Checkpoint(cfg, payload["model"], payload, path)


def load_model(
    path: str | os.PathLike,
    map_location: str | torch.device = "cpu",
    *,
    preset: Optional[str] = None,
) -> DiffPCR:
    """A ``DiffPCR`` built from a checkpoint's config and weights, on ``map_location``, in eval mode.

    Raises InputError as :func:`load_checkpoint`, also when the weights do not fit the network of the config.
    """
    ckpt = load_checkpoint(path, "cpu", preset=preset)
    model = DiffPCR(ckpt.config)
    try:
        model.load_state_dict(ckpt.model_state, strict=True)
    except RuntimeError as exc:
        raise InputError(path, f"checkpoint weights do not fit its config ({str(exc).splitlines()[0]})") from None
    return model.to(map_location).eval()
