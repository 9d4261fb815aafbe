"""KPFCN backbone: the KPConv encoder and the coarse head that gives the superpoint features (docs/DIFFPCR.md §R1).

Widths scale with ``first_feats`` = F (4DMatch F = 128, i.e. the reference ``first_feats_dim`` 256 halved by its
simple block): level l has width w_l = 2F·2^l (256, 512, 1024, 2048).

    level 0        simple(1 → F), resnetb(F → w_0)
    level l ≥ 1    resnetb_strided(w_{l−1} → w_{l−1}; pools of level l−1), resnetb(w_{l−1} → w_l), resnetb(w_l → w_l)
    coarse head    from the last level down to ``coarse_level`` c: nearest upsample, concat the level's skip
                   (the output of its last resnetb), unary(w_{l+1} + w_l → w_l); then Linear(w_c → d) with bias
                   (the reference Conv1d(1024 → 528) with kernel size 1).

With 4 levels and c = 2 this is the reference's 3072 → 1024 → 528 head; the rest of its decoder is never run and
is not built here. Input feature = constant 1.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from .config import BackboneConfig
from .kpconv import ResnetBottleneckBlock, Segments, SimpleBlock, UnaryBlock, nearest_upsample
from .preprocess import KPBatch
from .types import CoarseFeatures

__all__ = ["KPFCNBackbone", "level_widths"]


def level_widths(cfg: BackboneConfig) -> list[int]:
    """w_l = 2 · first_feats · 2^l for every level."""
    return [2 * cfg.first_feats * 2**level for level in range(cfg.num_levels)]


class KPFCNBackbone(nn.Module):
    """KPConv encoder + coarse head. ``forward(batch: KPBatch) -> CoarseFeatures`` (padded per pair)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        if cfg.num_levels < 1 or not 0 <= cfg.coarse_level < cfg.num_levels:
            raise ValueError(f"need 0 <= coarse_level < num_levels, got {cfg.coarse_level} and {cfg.num_levels}")
        if cfg.first_feats % 2:
            raise ValueError(f"first_feats must be even (resnetb widths divisible by 4), got {cfg.first_feats}")
        self.cfg = cfg
        widths = level_widths(cfg)
        self.widths = widths
        self.simple = SimpleBlock(1, cfg.first_feats, 0, cfg)
        self.levels = nn.ModuleList()
        self.strided = nn.ModuleList()
        for level in range(cfg.num_levels):
            if level == 0:
                blocks = [ResnetBottleneckBlock(cfg.first_feats, widths[0], 0, cfg)]
            else:
                self.strided.append(ResnetBottleneckBlock(widths[level - 1], widths[level - 1], level - 1, cfg,
                                                          strided=True))
                blocks = [ResnetBottleneckBlock(widths[level - 1], widths[level], level, cfg),
                          ResnetBottleneckBlock(widths[level], widths[level], level, cfg)]
            self.levels.append(nn.ModuleList(blocks))
        # Coarse head: one unary per upsampling step, from the last level down to the coarse level.
        self.decoder = nn.ModuleList(
            UnaryBlock(widths[level + 1] + widths[level], widths[level], cfg)
            for level in range(cfg.num_levels - 2, cfg.coarse_level - 1, -1)
        )
        self.coarse_out = nn.Linear(widths[cfg.coarse_level], cfg.feature_dim, bias=True)

    def encode(self, batch: KPBatch) -> torch.Tensor:
        """Stacked coarse-level features (N_c, d) of ``batch`` (order of ``batch.points[coarse_level]``)."""
        cfg = self.cfg
        if batch.num_levels != cfg.num_levels:
            raise ValueError(f"batch has {batch.num_levels} levels, the backbone {cfg.num_levels}")
        param = self.coarse_out.weight
        if batch.features.dtype != param.dtype or batch.features.device != param.device:
            raise ValueError(f"batch is {batch.features.dtype} on {batch.features.device}, the backbone "
                             f"{param.dtype} on {param.device}: build the batch from points of the model's dtype")
        # Cloud ids of every row, needed by the per-cloud norm only.
        segs = [Segments(tuple(lengths.tolist())) if cfg.norm == "instance_cloud" else None for lengths in batch.lengths]
        pts, nbrs = batch.points, batch.neighbours

        # Kernel influences depend on geometry only: convolutions sharing a level's neighbours reuse them.
        cache: dict = {}
        x = self.simple(batch.features, pts[0], nbrs[0], segs[0], cache)
        skips = []
        for level, blocks in enumerate(self.levels):
            if level > 0:
                x = self.strided[level - 1](x, pts[level], pts[level - 1], batch.pools[level - 1],
                                            segs[level], segs[level - 1], cache)
            for block in blocks:
                x = block(x, pts[level], pts[level], nbrs[level], segs[level], segs[level], cache)
            skips.append(x)
        cache.clear()

        level = cfg.num_levels - 1
        for unary in self.decoder:
            level -= 1
            x = nearest_upsample(x, batch.upsamples[level])
            x = unary(torch.cat([x, skips[level]], dim=1), segs[level])
        return self.coarse_out(x)

    def forward(self, batch: KPBatch) -> CoarseFeatures:
        """Coarse nodes and features of every pair of ``batch``, padded: see ``CoarseFeatures``."""
        feats = self.encode(batch)
        level = self.cfg.coarse_level
        counts = batch.lengths[level].tolist()
        points = batch.points[level].split(counts)
        chunks = feats.split(counts)
        device = feats.device
        src_n = torch.tensor(counts[0::2], device=device)
        tgt_n = torch.tensor(counts[1::2], device=device)
        src_points = pad_sequence(list(points[0::2]), batch_first=True)
        tgt_points = pad_sequence(list(points[1::2]), batch_first=True)
        src_mask = torch.arange(src_points.shape[1], device=device)[None, :] < src_n[:, None]
        tgt_mask = torch.arange(tgt_points.shape[1], device=device)[None, :] < tgt_n[:, None]
        src_in = torch.tensor([c.shape[0] for c in batch.src_input], dtype=torch.long, device=device)
        tgt_in = torch.tensor([c.shape[0] for c in batch.tgt_input], dtype=torch.long, device=device)
        return CoarseFeatures(
            src_points=src_points,
            tgt_points=tgt_points,
            src_feats=pad_sequence(list(chunks[0::2]), batch_first=True),
            tgt_feats=pad_sequence(list(chunks[1::2]), batch_first=True),
            src_mask=src_mask,
            tgt_mask=tgt_mask,
            src_input_lengths=src_in,
            tgt_input_lengths=tgt_in,
        )
