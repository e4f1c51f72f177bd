"""The cosine triplet loss DELTA trains with."""

from __future__ import annotations

import torch


def cosine_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise ``1 - cos(a_i, b_i)`` for unit-norm rows."""
    return 1.0 - (a * b).sum(dim=1)


def cosine_triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                        margin: float = 0.3) -> torch.Tensor:
    """Mean over the batch of ``max(0, D(a, p) + margin - D(a, n))`` with cosine distance D.

    All inputs are ``(B, D)`` L2-normalised descriptors.
    """
    d_ap = cosine_distance(anchor, positive)
    d_an = cosine_distance(anchor, negative)
    return torch.clamp(d_ap + margin - d_an, min=0.0).mean()
