"""The cosine triplet loss DELTA trains with."""

from __future__ import annotations

import torch

from shared.distance import paired_cosine_distance_torch


def cosine_triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                        margin: float = 0.3) -> torch.Tensor:
    """Mean over the batch of ``max(0, D(a, p) + margin - D(a, n))`` with cosine distance D.

    All inputs are ``(B, D)`` L2-normalised descriptors.
    """
    d_ap = paired_cosine_distance_torch(anchor, positive)
    d_an = paired_cosine_distance_torch(anchor, negative)
    return torch.clamp(d_ap + margin - d_an, min=0.0).mean()
