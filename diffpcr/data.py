"""Training data of the Diff-PCR matcher: 4DMatch-format pairs, augmentation, collation into the backbone batch.

Layout (as written by ``nonrigid synth`` and the 4DMatch download): ``DIR/<split>/<shape>/<pair>.npz``; a split
folder is ``DIR/train``, ``DIR/val``, ``DIR/test``; a folder without split sub-folders is one split by itself
(:func:`split_root`). Pairs are found with ``nonrigid.fourdmatch.find_pairs`` (sorted names) and read with
``nonrigid.io.load_4dmatch_npz`` (relation R·(s + s2t_flow) + t ≈ t_pc; the flow is subsampled with the points).

Augmentation (docs/DIFFPCR.md §R1, Lepard's 4DMatch loader), in float64:
- with probability ``TrainConfig.augment_rotation_prob`` a rotation A = Euler zyx, angles uniform in ±``augment_rotation_deg`` (180 = Lepard's [0, 2π)³), is
  applied to the source or to the target (a fair coin picks which). Source: s' = A s, the deformed source
  A(s + f) stays consistent, R' = R Aᵀ. Target: t_pc' = A t_pc, R' = A R, t' = A t. The official loader always
  rotates one of the two (probability 1); here the field is the probability that a rotation happens at all, so a
  preset can switch rotations off (documented in docs/DIFFPCR.md).
- uniform noise (u − 0.5)·a on every source and target point (a = ``augment_noise``); as in the official
  loader the flow is recomputed as (deformed source) − (noisy source), so the GT target positions do not move.

Randomness is a function of (seed, epoch, index) only, so a resumed run and any number of loader workers see the
same samples. An item may be the index alone (the epoch of :meth:`FourDMatchPairs.set_epoch`) or an
``(epoch, index)`` tuple, which lets persistent loader workers serve every epoch.

Preprocessing cache (``cache_preprocessing``, ``TrainConfig.cache_preprocessing``; docs/DIFFPCR.md "Training
throughput"): each sample then carries the :class:`~diffpcr.preprocess.CloudTopology` of its two *unaugmented*
clouds (grid memberships and neighbour indices, computed once per pair and kept in memory) and :func:`collate`
assembles the batch from the augmented points over it (``preprocess.assemble_batch``) instead of searching
again. Without augmentation the batch is the same, tensor for tensor. With augmentation the points, the flow and
the rigid motion are the same as without the cache, but the grids and neighbourhoods are those of the
unaugmented clouds: the voxel lattice turns with a rotated cloud instead of staying in the world frame, and the
memberships of points within the noise amplitude of a voxel face or of a neighbourhood's radius are those of the
noise-free points. A pair with a cloud cut to ``max_points`` (a new subset every epoch) gets its topology
computed each time and not stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from nonrigid.errors import InputError
from nonrigid.fourdmatch import PairRef, find_pairs
from nonrigid.io import load_4dmatch_npz
from nonrigid.ops.se3 import uniform_euler_rotation
from nonrigid.types import PointCloudPair

from .config import BackboneConfig, DiffPCRConfig
from .preprocess import KPBatch, assemble_batch, build_batch, cloud_topology, used_upsample_levels

__all__ = [
    "SPLIT_NAMES",
    "split_root",
    "PairSample",
    "TrainBatch",
    "augment_pair",
    "FourDMatchPairs",
    "Collate",
    "collate",
]

SPLIT_NAMES = ("train", "val", "test")
"""Split folder names of the 4DMatch layout (``nonrigid.synth.SPLITS`` writes the same)."""


def split_root(data: str | Path, split: str) -> Path:
    """The folder holding ``split`` under ``data``: ``data/<split>`` when it exists; ``data`` itself when it has
    no split folder at all (a flat folder of pairs). InputError when ``data`` is missing, or has split folders
    but not this one."""
    root = Path(data)
    if not root.exists():
        raise InputError(root, "no such folder")
    if root.is_file():
        return root
    if (root / split).is_dir():
        return root / split
    present = [name for name in SPLIT_NAMES if (root / name).is_dir()]
    if present:
        raise InputError(root, f"has split folder(s) {', '.join(present)} but no {split!r}")
    return root


@dataclass
class PairSample:
    """One pair ready for the network (float32 tensors on the CPU).

    Fields:
        src: (N, 3) source points; tgt: (M, 3) target points.
        s2t_flow: (N, 3) non-rigid flow of the source points (R(src + s2t_flow) + t ≈ target frame).
        rot: (3, 3), trans: (3,) the rigid part.
        name: the pair's name relative to its split folder.
        topology: (source, target) ``CloudTopology`` of the unaugmented clouds when the dataset caches its
            preprocessing, else None (``collate`` then searches grids and neighbours itself).
    """

    src: torch.Tensor
    tgt: torch.Tensor
    s2t_flow: torch.Tensor
    rot: torch.Tensor
    trans: torch.Tensor
    name: str
    topology: Optional[tuple] = None


@dataclass
class TrainBatch:
    """B pairs collated for ``DiffPCR.training_step``.

    Fields:
        kp: the backbone input (``diffpcr.preprocess.build_batch`` of the B sources and targets).
        dense_src: B tensors (N_b, 3), the source points (the dense side of the coarse GT flow, §R9).
        s2t_flow: B tensors (N_b, 3), their flow.
        rot: (B, 3, 3), trans: (B, 3) the rigid parts.
        names: B pair names.
    """

    kp: KPBatch
    dense_src: list
    s2t_flow: list
    rot: torch.Tensor
    trans: torch.Tensor
    names: list

    @property
    def batch_size(self) -> int:
        return len(self.names)

    def to(self, device: torch.device | str) -> "TrainBatch":
        """A copy with every tensor on ``device``."""
        return TrainBatch(
            kp=self.kp.to(device),
            dense_src=[x.to(device) for x in self.dense_src],
            s2t_flow=[x.to(device) for x in self.s2t_flow],
            rot=self.rot.to(device),
            trans=self.trans.to(device),
            names=list(self.names),
        )


def augment_pair(
    src: np.ndarray,
    tgt: np.ndarray,
    s2t_flow: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    rng: np.random.Generator,
    rotation_prob: float,
    noise: float,
    rotation_deg: float = 180.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random rotation of the source or the target and uniform point noise (module docstring).

    Args:
        src: (N, 3), tgt: (M, 3), s2t_flow: (N, 3), rot: (3, 3), trans: (3,) float64 arrays.
        rng: the sample's generator; rotation_prob: probability of a rotation; noise: amplitude a (metres);
        rotation_deg: largest Euler angle of the rotation, degrees (``nonrigid.ops.se3.uniform_euler_rotation``).

    Returns:
        (src, tgt, s2t_flow, rot, trans) new arrays with R'·(src' + s2t_flow') + t' = A·(old target position)
        for the rotated frame, i.e. the 4DMatch relation still holds.
    """
    if src.shape != s2t_flow.shape or src.ndim != 2 or src.shape[1] != 3 or tgt.ndim != 2 or tgt.shape[1] != 3:
        raise ValueError(f"augment_pair expects src/s2t_flow (N, 3) and tgt (M, 3), got {src.shape}, "
                         f"{s2t_flow.shape}, {tgt.shape}")
    deformed = src + s2t_flow
    rot, trans = rot.copy(), trans.reshape(3).copy()
    if rng.random() < rotation_prob:
        a = uniform_euler_rotation(rng, math.radians(float(rotation_deg)))
        if rng.random() < 0.5:  # a fair coin: rotate the source ...
            src, deformed = src @ a.T, deformed @ a.T
            rot = rot @ a.T
        else:  # ... or the target
            tgt = tgt @ a.T
            rot, trans = a @ rot, a @ trans
    src = src + (rng.random(src.shape) - 0.5) * noise
    tgt = tgt + (rng.random(tgt.shape) - 0.5) * noise
    return src, tgt, deformed - src, rot, trans


class FourDMatchPairs(torch.utils.data.Dataset):
    """The pairs of one split folder as :class:`PairSample` s.

    Args:
        root: a split folder (see :func:`split_root`) or one .npz file.
        cfg: the matcher config (``backbone.max_points`` caps each cloud at load time, ``train.augment_*``).
        augment: apply :func:`augment_pair` (training) or not (validation, calibration).
        seed: base seed; the sample of (epoch, index) is a pure function of (seed, epoch, index).
        cache_preprocessing: attach each pair's unaugmented ``CloudTopology`` (module docstring), computed once
            per pair and kept while the cache holds less than ``train.cache_max_mb``; needs
            ``backbone.neighbour_limits`` by the first item.
    """

    def __init__(self, root: str | Path, cfg: DiffPCRConfig, *, augment: bool, seed: int = 0,
                 cache_preprocessing: bool = False):
        self.root = Path(root)
        self.refs: list[PairRef] = find_pairs(self.root)
        self.cfg = cfg
        self.augment = bool(augment)
        self.seed = int(seed)
        self.epoch = 0
        self.cache_preprocessing = bool(cache_preprocessing)
        self._topologies: dict = {}
        self._cache_bytes = 0

    def __len__(self) -> int:
        return len(self.refs)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws (subsets, rotations, noise) ``__getitem__(index)`` returns."""
        self.epoch = int(epoch)

    def _load_seed(self, epoch: Optional[int] = None) -> int:
        # Training draws a new random subset of an oversized cloud each epoch (the official loader draws one per
        # access); evaluation keeps the name-seeded subset of load_4dmatch_npz.
        if not self.augment:
            return self.seed
        epoch = self.epoch if epoch is None else int(epoch)
        return int(np.random.SeedSequence([self.seed, epoch]).generate_state(1)[0])

    def load_pair(self, index: int, epoch: Optional[int] = None) -> PointCloudPair:
        """The pair ``index`` as loaded in ``epoch`` (default: the current one), capped at ``backbone.max_points``,
        no augmentation."""
        ref = self.refs[index]
        return load_4dmatch_npz(ref.path, max_points=self.cfg.backbone.max_points, seed=self._load_seed(epoch),
                                name=ref.name)

    def __getitem__(self, item) -> PairSample:
        epoch, index = (int(item[0]), int(item[1])) if isinstance(item, (tuple, list)) else (self.epoch, int(item))
        pair = self.load_pair(index, epoch)
        rot, trans = pair.gt_rigid()
        arrays = [x.double().numpy() for x in (pair.src, pair.tgt, pair.gt_s2t_flow, rot, trans)]
        if self.augment:
            rng = np.random.default_rng([self.seed, epoch, index])
            t = self.cfg.train
            arrays = augment_pair(*arrays, rng=rng, rotation_prob=t.augment_rotation_prob, noise=t.augment_noise,
                                  rotation_deg=t.augment_rotation_deg)
        src, tgt, flow, rot, trans = (torch.from_numpy(np.ascontiguousarray(x)).float() for x in arrays)
        topology = self._topology(index, pair) if self.cache_preprocessing else None
        return PairSample(src=src, tgt=tgt, s2t_flow=flow, rot=rot, trans=trans.reshape(3), name=pair.name,
                          topology=topology)

    def _topology(self, index: int, pair: PointCloudPair) -> tuple:
        """The (source, target) topology of the unaugmented pair: from the cache, or computed (and stored when
        neither cloud was cut to ``max_points`` and the cache has room)."""
        found = self._topologies.get(index)
        if found is not None:
            return found
        backbone = self.cfg.backbone
        levels = used_upsample_levels(backbone)
        found = (cloud_topology(pair.src, backbone, levels), cloud_topology(pair.tgt, backbone, levels))
        cap = backbone.max_points
        capped = bool(cap) and max(pair.src.shape[0], pair.tgt.shape[0]) >= int(cap)
        size = sum(t.nbytes for t in found)
        if not capped and self._cache_bytes + size <= float(self.cfg.train.cache_max_mb) * 1e6:
            self._topologies[index] = found
            self._cache_bytes += size
        return found

    @property
    def cache_stats(self) -> dict:
        """{"pairs", "megabytes"} held by this process's preprocessing cache."""
        return {"pairs": len(self._topologies), "megabytes": self._cache_bytes / 1e6}

    def clouds(self):
        """(src, tgt) of every pair in order, unaugmented: the input of ``calibrate_neighbour_limits``."""
        for i in range(len(self)):
            pair = self.load_pair(i)
            yield pair.src, pair.tgt


def collate(samples: list[PairSample], cfg: BackboneConfig) -> TrainBatch:
    """Stack B samples into a :class:`TrainBatch`: ``build_batch`` with cfg's grids and neighbour limits (upsample
    neighbours only where the backbone reads them), or ``assemble_batch`` over the samples' topologies when every
    sample carries one (the preprocessing cache)."""
    if not samples:
        raise ValueError("collate needs at least one sample, got 0")
    src, tgt = [s.src for s in samples], [s.tgt for s in samples]
    if all(s.topology is not None for s in samples):
        kp = assemble_batch(src, tgt, [cloud for s in samples for cloud in s.topology], cfg)
    else:
        kp = build_batch(src, tgt, cfg, used_upsample_levels(cfg))
    return TrainBatch(
        kp=kp,
        dense_src=[s.src for s in samples],
        s2t_flow=[s.s2t_flow for s in samples],
        rot=torch.stack([s.rot for s in samples]),
        trans=torch.stack([s.trans for s in samples]),
        names=[s.name for s in samples],
    )


@dataclass(frozen=True)
class Collate:
    """A picklable ``collate_fn`` for ``torch.utils.data.DataLoader`` workers: ``collate(samples, cfg)``."""

    cfg: BackboneConfig

    def __call__(self, samples: list[PairSample]) -> TrainBatch:
        return collate(samples, self.cfg)
