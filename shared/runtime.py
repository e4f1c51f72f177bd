"""Process-wide torch settings that make a run repeatable."""

from __future__ import annotations

import os

import torch

from shared.models import resolve_device


def configure_torch(device: str, threads: int, seed: int) -> torch.device:
    """Fix threads, seeds and deterministic kernels; returns the device to run on.

    ``threads=0`` takes half the cores (the tracker and the learner share the machine). Results
    are repeatable for the same thread count on the same machine; a different count may change
    float sums in the last bits.
    """
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    n = threads if threads > 0 else max(1, (os.cpu_count() or 2) // 2)
    torch.set_num_threads(n)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=False)
    torch.backends.cudnn.benchmark = False
    return resolve_device(device)
