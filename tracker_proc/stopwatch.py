"""Where a run's time goes: wall time per named stage, and per frame."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


class Stopwatch:
    """Adds up the wall time spent in each named stage, and keeps every frame's own time.

    ``with watch("describe"): ...`` times one stage (``last`` then holds its seconds);
    :meth:`lap` closes a frame, ``marked`` setting it apart (a frame with a weight swap). A
    frame's time leaves out the stages named in ``waits`` (waiting for another process, or
    work done in such a wait), so that it is the work the frame itself cost. Stages may nest:
    each adds up its own time, and a wait inside a wait is left out once.
    """

    def __init__(self, waits: tuple[str, ...] = ()) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.waits = waits
        self.last = 0.0
        self._waited = 0.0
        self._in_wait = False
        self.frame_ms: list[float] = []
        self.marked: list[int] = []  # indices into frame_ms
        self._frame_start = time.perf_counter()

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        outer_wait = stage in self.waits and not self._in_wait
        self._in_wait = self._in_wait or outer_wait
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.last = time.perf_counter() - t0
            self.seconds[stage] += self.last
            if outer_wait:
                self._waited += self.last
                self._in_wait = False

    def lap(self, marked: bool = False) -> None:
        """End the current frame here and start the next."""
        now = time.perf_counter()
        if marked:
            self.marked.append(len(self.frame_ms))
        self.frame_ms.append(1000 * (now - self._frame_start - self._waited))
        self._frame_start, self._waited = now, 0.0

    def summary(self) -> dict[str, dict[str, float]]:
        """Milliseconds per frame of each stage, percentiles of the frames' own time, and the
        median own time of the marked frames against the others."""
        n = max(len(self.frame_ms), 1)
        stages = {k: round(1000 * v / n, 3) for k, v in self.seconds.items()}
        frames = np.asarray(self.frame_ms or [0.0])
        times = {f"p{q}": round(float(np.percentile(frames, q)), 3) for q in (50, 90, 99)}
        times["max"] = round(float(frames.max()), 3)
        if self.marked:
            marked = np.zeros(len(self.frame_ms), bool)
            marked[self.marked] = True
            times["marked_p50"] = round(float(np.median(frames[marked])), 3)
            if (~marked).any():
                times["unmarked_p50"] = round(float(np.median(frames[~marked])), 3)
        return {"stage_ms": stages, "frame_ms": times}
