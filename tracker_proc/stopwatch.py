"""Where a run's time goes: wall time per named stage, and per frame."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


class Stopwatch:
    """Adds up the wall time spent in each named stage, and keeps every frame's total.

    ``with watch("describe"): ...`` times one stage (``last`` then holds its seconds);
    :meth:`lap` closes a frame.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.last = 0.0
        self.frame_ms: list[float] = []
        self._frame_start = time.perf_counter()

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.last = time.perf_counter() - t0
            self.seconds[stage] += self.last

    def lap(self) -> None:
        """End the current frame here and start the next."""
        now = time.perf_counter()
        self.frame_ms.append(1000 * (now - self._frame_start))
        self._frame_start = now

    def summary(self) -> dict[str, dict[str, float]]:
        """Milliseconds per frame of each stage, and percentiles of the frame time."""
        n = max(len(self.frame_ms), 1)
        stages = {k: round(1000 * v / n, 3) for k, v in self.seconds.items()}
        frames = np.asarray(self.frame_ms or [0.0])
        return {"stage_ms": stages,
                "frame_ms": {f"p{q}": round(float(np.percentile(frames, q)), 3)
                             for q in (50, 90, 99)} | {"max": round(float(frames.max()), 3)}}
