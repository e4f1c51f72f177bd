"""Weight swaps off the frame's path: the new weights are *staged* in the describer's spare
model while the old ones stay in use, and everything the tracker keeps to compare detections
with is re-described under them on a worker thread; they are put in use at a frame boundary,
all at once, once that is done.

Re-describing a tracker's memory (the hybrid tracker keeps 8 patches a track) costs more than
describing a frame's detections; done at once it stalled the frame of every swap. The worker
does it while the frame loop waits for the learner (deterministic mode) or has time to spare
(a camera's pace), and the loop only ever hands it work, never waits on it, until the swap is
due. What the tracker keeps is handed over in fixed batches (what it kept when the weights
came, then each frame's new patches), so the descriptors do not depend on the worker's timing:

- deterministic mode: a swap staged at frame *f* is put in use at frame *f* + ``spread``, the
  loop waiting there for whatever the worker has left, so the results stay a pure function of
  the inputs;
- async mode: at the first frame boundary after the worker has described the memory and every
  frame's patches but the last frame's, which the loop then waits for (a frame's patches, a
  frame's describing at most). Waiting for the worker to be done with everything would never
  end while frames come faster than it describes: each frame hands it more.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from shared.protocol import Weights
from tracker_proc.describer import HotSwapDescriber
from tracker_proc.trackers import OnlineTracker


class StagedSwap:
    """Weights staged at frame ``frame``, the tracker's kept patches being re-described.

    Parameters
    ----------
    describer : whose spare model the weights are loaded into
    tracker : whose kept patches are re-described (:meth:`OnlineTracker.kept`)
    weights : the new weights
    frame : the frame they were staged before
    worker : a one-thread executor the descriptions run on
    """

    def __init__(self, describer: HotSwapDescriber, tracker: OnlineTracker, weights: Weights,
                 frame: int, worker: ThreadPoolExecutor) -> None:
        self.describer, self.tracker, self.weights = describer, tracker, weights
        self.frame = frame
        self.changed = describer.stage(weights.tensors, weights.version, weights.digest)
        self._worker = worker
        self._jobs: list[tuple[list[int], Future]] = []
        self._last_key = 0
        self.described = 0  # patches handed to the worker
        self.handover()

    def handover(self) -> None:
        """Hand the worker what the tracker kept since the last handover (call after each
        frame's association)."""
        if not self.changed:
            return
        keys, patches = self.tracker.kept(after=self._last_key)
        if keys:
            self._last_key = max(self._last_key, *keys)
            batch = np.stack(patches)
            self._jobs.append((keys, self._worker.submit(self.describer.describe_staged, batch)))
            self.described += len(keys)

    def ready(self) -> bool:
        """Whether the worker has described everything handed over but the last frame's
        patches (the memory's first batch always: the one that would stall a frame)."""
        jobs = [job for _, job in self._jobs]
        return not jobs or (jobs[0].done() and all(job.done() for job in jobs[1:-1]))

    def commit(self) -> bool:
        """Wait for what the worker has left, put the descriptors in the tracker and the weights
        in use; returns whether the weights differed from those in use."""
        if not self.changed:
            return False
        fresh: dict[int, np.ndarray] = {}
        for keys, job in self._jobs:
            fresh.update(zip(keys, job.result(), strict=True))
        self.tracker.refresh(fresh)
        self.describer.commit()
        return True

    def abandon(self) -> None:
        """Never put in use (the sequence ended first): let the worker finish with the spare
        model before anything else loads it."""
        for _, job in self._jobs:
            job.exception()  # waits; an error there concerns nobody now
