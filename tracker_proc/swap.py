"""Weight swaps off the frame's path: the new weights are *staged* in the describer's spare
model while the old ones stay in use, and everything the tracker keeps to compare detections
with is re-described under them by a worker; they are put in use at a frame boundary, all at
once, once that is done.

Re-describing a tracker's memory (the hybrid tracker keeps 8 patches a track) costs more than
describing a frame's detections; done at once it stalled the frame of every swap. A worker does
it while the frame loop waits or has time to spare, and the loop only ever hands it work, never
waits on it, until the swap is due. A swap staged at frame *f* is due at frame *f* +
``spread``, and only what the tracker will still keep then is re-described: each frame hands
the worker, in one batch, the patches that the updates left before the swap is due cannot
push out of the memory (a track matched on every frame of a spread as long as its memory has
forgotten all it kept when the weights came; on PETS09 that is 40% less re-describing than
everything kept then and since). The batches are a function of the tracker's state, so the
descriptors do not depend on the worker's timing:

- deterministic mode: the swap is put in use at the frame it is due, the loop waiting there
  for whatever the worker has left, so the results stay a pure function of the inputs;
- async mode: at the first frame boundary, from the one it is due on, after the worker has
  described everything handed over but the last frame's patches, which the loop then waits
  for (a frame's patches, a frame's describing at most). Waiting for the worker to be done
  with everything would never end while frames come faster than it describes: each frame
  hands it more.

Where the loop waits, the worker is an :class:`IdleWorker`: the frame loop itself, describing
while it waits for a deterministic learner's acknowledgement, or for a paced source's
(``--realtime``) next frame. Async frames that come as fast as they can have no wait to work
in: there the worker is a thread (:class:`~concurrent.futures.ThreadPoolExecutor`). A thread
competes with the frames for the cores (on two cores the learner holds one): frames take
longer, and a frame longer than a camera's period makes the camera's next frame be skipped.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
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
    worker : a one-thread executor the descriptions run on, or an :class:`IdleWorker`
    due : the frame the swap will be put in use at, at the earliest (``frame``: everything
        the tracker keeps is handed over now)
    """

    def __init__(self, describer: HotSwapDescriber, tracker: OnlineTracker, weights: Weights,
                 frame: int, worker: ThreadPoolExecutor | IdleWorker, due: int) -> None:
        self.describer, self.tracker, self.weights = describer, tracker, weights
        self.frame, self.due = frame, due
        self.changed = describer.stage(weights.tensors, weights.version, weights.digest)
        self._worker = worker
        self._jobs: list[tuple[list[int], Future | SlicedJob]] = []
        self._handed: set[int] = set()
        self.described = 0  # patches handed to the worker
        self._hand(frame - 1)

    def handover(self, frame: int) -> None:
        """Hand the worker what the tracker kept since the last handover (call after each
        frame's association, ``frame`` the frame associated)."""
        self._hand(frame)

    def _hand(self, frame: int | None) -> None:
        """Only what the tracker will still keep when the swap is due, whatever the updates
        until then bring (:meth:`OnlineTracker.kept`'s ``lasting``): a track matched
        on every frame of a spread as long as its memory has forgotten every patch it kept when
        the weights came by the time they are put in use, and those need no re-describing."""
        if not self.changed:
            return
        lasting = 0 if frame is None else max(0, self.due - frame - 1)
        keys, patches = self.tracker.kept(lasting=lasting)
        new = [i for i, k in enumerate(keys) if k not in self._handed]
        if new:
            keys = [keys[i] for i in new]
            self._handed.update(keys)
            batch = np.stack([patches[i] for i in new])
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
        self._hand(None)  # anything kept still not handed over (a frame without an update)
        fresh: dict[int, np.ndarray] = {}
        for keys, job in self._jobs:
            fresh.update(zip(keys, job.result(), strict=True))
        self.tracker.refresh(fresh)
        self.describer.commit()
        return True

    def abandon(self) -> None:
        """Never put in use (the sequence ended first): what the worker has not begun is
        dropped, and what it has is let finish with the spare model before anything else
        loads it."""
        for _, job in self._jobs:
            if not job.cancel():
                job.exception()  # waits; an error there concerns nobody now


class IdleWorker:
    """Runs what is submitted on the frame loop's own thread, in slices, when the loop would
    otherwise wait: work that never competes with a frame for the cores. Used in place of a
    one-thread executor by :class:`StagedSwap`; what must be done by a given frame and the
    waits have not done is spread over the frames left (:meth:`keep_pace`).

    A wait of known length (the camera's next frame) is filled by :meth:`work_for`, a slice's
    size taken from the last slice's time per item, so the wait is overrun by about one item's
    time at most; a wait of unknown length (the learner's acknowledgement) by :meth:`work_once`
    called between looks, ``slice_items`` at a time, a size that does not depend on timing, so
    that deterministic runs batch their describing alike. A job whose result is asked for is
    finished at once (the loop waits for it then, as it would for a thread).

    Parameters
    ----------
    slice_items : items a :meth:`work_once` describes
    clock : seconds, for tests (default: :func:`time.perf_counter`)
    """

    def __init__(self, slice_items: int = 8,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.slice_items = slice_items
        self._clock = clock
        self._queue: deque[SlicedJob] = deque()
        self.item_seconds: float | None = None  # the last slice's time per item

    def submit(self, fn: Callable[[np.ndarray], np.ndarray], items: np.ndarray) -> SlicedJob:
        """Queue ``fn`` over ``items`` (a batch along the first axis, ``fn`` row-wise)."""
        job = SlicedJob(self, fn, items)
        self._queue.append(job)
        return job

    def work_for(self, seconds: float) -> float:
        """Work through the queue, in order, for up to ``seconds``; returns the seconds left."""
        deadline = self._clock() + seconds
        while self._queue:
            left = deadline - self._clock()
            per_item = self.item_seconds
            if per_item is None:
                n = 1  # nothing measured yet: one item tells
            elif left < per_item:
                break
            else:
                n = int(left // per_item)
            self._slice(self._queue[0], n)
        return max(0.0, deadline - self._clock())

    @property
    def pending(self) -> bool:
        """Whether anything submitted is not done."""
        return bool(self._queue)

    def work_once(self) -> None:
        """Describe the next ``slice_items`` items of the queue (:attr:`pending` says whether
        any are left)."""
        if self._queue:
            self._slice(self._queue[0], self.slice_items)

    def keep_pace(self, frames: int) -> int:
        """Describe a ``frames``-th of what is queued (in whole ``work_once`` slices), so that
        what the waits did not do is spread over the frames left before it is needed, not left
        to the last one; returns the slices described."""
        left = sum(len(job.items) - job.begun for job in self._queue)
        slices = math.ceil(math.ceil(left / self.slice_items) / max(frames, 1))
        for _ in range(slices):
            self.work_once()
        return slices

    def _slice(self, job: SlicedJob, n: int) -> None:
        began = self._clock()
        done = job.run(n)
        if done:
            self.item_seconds = (self._clock() - began) / done
        if job.done():
            self._queue.remove(job)

    def finish(self, job: SlicedJob) -> None:
        """Run what ``job`` has left, now (after the jobs queued before it: they are the
        memory's descriptions and must not be left behind)."""
        while not job.done():
            self._slice(self._queue[0], len(self._queue[0].items))

    def shutdown(self, wait: bool = True) -> None:
        """Drop what was not done (nothing runs behind the loop's back: nothing to wait for)."""
        for job in self._queue:
            job.cancel()
        self._queue.clear()


class SlicedJob:
    """One batch given to an :class:`IdleWorker`, described a slice at a time; answers
    ``done``, ``result``, ``cancel`` and ``exception`` as a :class:`~concurrent.futures.Future`
    does for :class:`StagedSwap`."""

    def __init__(self, worker: IdleWorker, fn: Callable[[np.ndarray], np.ndarray],
                 items: np.ndarray) -> None:
        self.worker, self.fn, self.items = worker, fn, items
        self._parts: list[np.ndarray] = []
        self.begun = 0  # items described so far
        self._cancelled = False

    def run(self, n: int) -> int:
        """Describe the next ``n`` items (fewer at the end); returns how many were."""
        if self._cancelled:
            return 0  # nothing described: no time per item to learn from
        part = self.items[self.begun:self.begun + max(1, n)]
        if len(part):
            self._parts.append(self.fn(part))
            self.begun += len(part)
        return len(part)

    def done(self) -> bool:
        return self._cancelled or self.begun >= len(self.items)

    def result(self) -> np.ndarray:
        if self._cancelled:
            raise RuntimeError("the job was cancelled")
        self.worker.finish(self)
        return np.concatenate(self._parts)

    def cancel(self) -> bool:
        self._cancelled = True
        return True

    def exception(self) -> BaseException | None:
        return None
