"""The method's constants, as the paper fixes them, in one place both processes read."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"


@dataclass(frozen=True)
class TrackerConfig:
    """Association rules of the DELTA tracker (no motion model)."""

    max_cost: float = 0.59  # cosine distance above which a Hungarian match is discarded
    max_misses: int = 1  # a track may miss one frame; the second consecutive miss ends it
    min_length: int = 12  # tracks with fewer patches are erased from the output


@dataclass(frozen=True)
class LearnerConfig:
    """Self-labelling and optimisation settings of the DELTA learner."""

    buffer_length: int = 19  # L: patches a selective buffer holds
    batch_size: int = 20  # triplets per Adam step
    margin: float = 0.3
    lr: float = 3.28e-5
    easy_positives: bool = False  # ablation: anchor one frame back instead of the oldest patch
    random_negatives: bool = False  # ablation: any other detection of the frame, not the nearest
    seed: int = 0
