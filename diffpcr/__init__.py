"""Diff-PCR matcher: KPConv backbone, Lepard-style initial matcher, diffusion denoiser over matching matrices.

Submodules (imported on demand; nothing heavy happens at import time):
config, rotary, transformer, sinkhorn, soft_procrustes, matching, lepard, denoiser, diffusion, losses, gt
(core); types, preprocess, kpconv, backbone (backbone); model, train, matcher (integration).
"""

__all__ = [
    "config", "rotary", "transformer", "sinkhorn", "soft_procrustes", "matching", "lepard", "denoiser",
    "diffusion", "losses", "gt", "types", "model", "data", "train", "matcher", "bench",
]
