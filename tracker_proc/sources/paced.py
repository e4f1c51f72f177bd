"""A recorded source delivered at its own frame rate, as a camera delivers it (``--realtime``).

Frame *k* arrives ``(k - 1) / fps`` seconds after the first. When the tracker is ready for the
next frame it gets the newest that has arrived: frames that arrived while it was busy with the
one before are skipped, as a camera's driver keeps only its newest frame; a tracker ahead of the
camera waits for the next frame. Skipped frames are tracked through as a live run would (the
motion model runs on across them), and the run says which they were.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator


class Pace:
    """The frame numbers a tracker gets from a camera of ``fps`` frames per second.

    Parameters
    ----------
    fps : the source's frames per second (``seqinfo.ini``'s ``frameRate``, a video's)
    clock, sleep : time, for tests (default: the monotonic clock)
    """

    def __init__(self, fps: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not fps > 0:
            raise ValueError(f"a frame rate above 0 is needed to pace a source, got {fps}")
        self.fps, self._clock, self._sleep = fps, clock, sleep
        self.skipped: list[tuple[int, int]] = []  # (first, last) of each run of frames skipped

    @property
    def frames_skipped(self) -> int:
        return sum(b - a + 1 for a, b in self.skipped)

    def frames(self, last: int) -> Iterator[int]:
        """Frame numbers up to ``last``, each asked for when the tracker is ready: the newest
        arrived (``last`` once the stream is over: its final frame is the newest there is)."""
        start = None
        done = 0
        while done < last:
            now = self._clock()
            start = now if start is None else start
            newest = min(last, math.floor((now - start) * self.fps + 1e-9) + 1)
            if newest <= done:  # ahead of the camera: wait for the next frame
                self._sleep(max(0.0, start + done / self.fps - now))
                newest = done + 1
            if newest > done + 1:
                self.skipped.append((done + 1, newest - 1))
            done = newest
            yield done
