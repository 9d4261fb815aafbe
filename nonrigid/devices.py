"""Device helpers shared by the pipeline, the back-ends and the benchmarks."""

from __future__ import annotations

import torch

__all__ = ["synchronize"]


def synchronize(device: torch.device | str) -> None:
    """Wait for the work queued on ``device`` to finish (CUDA kernels run asynchronously), so that a timer read
    next measures it; nothing to wait for on the CPU."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
