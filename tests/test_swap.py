"""Weight swaps off the frame's path (tracker_proc.swap): what the tracker keeps is handed to a
worker in fixed batches, re-described under the staged weights, and put in place with them, all
at once, when the swap is committed."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from shared import protocol as P
from shared.config import HybridConfig
from tracker_proc.swap import StagedSwap
from tracker_proc.trackers.hybrid import HybridTracker

DIM = 8


class FakeDescriber:
    """Stages "weights" that describe every patch as unit vector ``k``; the worker's calls are
    held until ``release`` is set."""

    def __init__(self) -> None:
        self.active_k, self.staged_k = 0, None
        self.release = threading.Event()
        self.calls: list[int] = []

    def stage(self, tensors, version, digest) -> bool:
        self.staged_k = int(tensors["k"])
        return self.staged_k != self.active_k

    def describe_staged(self, patches: np.ndarray) -> np.ndarray:
        self.release.wait(10)
        self.calls.append(len(patches))
        return np.tile(np.eye(DIM, dtype=np.float32)[self.staged_k], (len(patches), 1))

    def commit(self) -> None:
        self.active_k, self.staged_k = self.staged_k, None


def weights(k: int) -> P.Weights:
    return P.Weights(model="alexnet3", version=k, digest=str(k), tensors={"k": np.array(k)})


def frame(tr: HybridTracker, f: int, n: int = 2) -> None:
    boxes = np.array([[100.0 + 200 * i, 50, 20, 40] for i in range(n)])
    desc = np.eye(DIM, dtype=np.float32)[:n]
    tr.update(f, boxes, desc, np.zeros((n, 2, 2, 3), np.uint8))


def test_a_staged_swap_redescribes_everything_kept_then_and_since():
    from concurrent.futures import ThreadPoolExecutor

    tr = HybridTracker(HybridConfig(memory=4), frame_rate=10)
    for f in range(1, 4):
        frame(tr, f)
    describer = FakeDescriber()
    with ThreadPoolExecutor(1) as worker:
        staged = StagedSwap(describer, tr, weights(5), 4, worker, due=4)
        assert staged.changed and not staged.ready()  # the worker is held
        frame(tr, 4)  # the old weights stay in use meanwhile
        staged.handover(4)  # this frame's two new patches
        assert describer.active_k == 0
        describer.release.set()
        assert staged.commit()
    assert describer.calls == [6, 2]  # what was kept at the stage, then each frame's new ones
    assert describer.active_k == 5
    for track in tr.live:  # every remembered descriptor is the new weights'
        np.testing.assert_array_equal(track.memory.descriptors(),
                                      np.tile(np.eye(DIM)[5], (len(track.memory), 1)))


def test_an_async_swap_is_ready_with_only_the_last_frames_patches_left():
    """Frames that come faster than the worker describes each hand it more: ready() does not
    wait for the last frame's (which commit() then waits for), only for everything before."""
    from concurrent.futures import ThreadPoolExecutor

    tr = HybridTracker(HybridConfig(memory=4), frame_rate=10)
    for f in range(1, 4):
        frame(tr, f)
    describer = FakeDescriber()
    describer.release.set()
    with ThreadPoolExecutor(1) as worker:
        staged = StagedSwap(describer, tr, weights(5), 4, worker, due=4)
        frame(tr, 4)
        staged.handover(4)
        worker.submit(lambda: None).result()  # the memory and frame 4's patches are described
        describer.release.clear()
        frame(tr, 5)
        staged.handover(5)  # held in the worker
        assert staged.ready()
        frame(tr, 6)
        staged.handover(6)
        assert not staged.ready()  # frame 5's patches are not the last frame's any more
        describer.release.set()
        assert staged.commit()
    assert describer.calls == [6, 2, 2, 2] and describer.active_k == 5


def test_weights_already_in_use_stage_nothing():
    from concurrent.futures import ThreadPoolExecutor

    tr = HybridTracker(HybridConfig(), frame_rate=10)
    frame(tr, 1)
    describer = FakeDescriber()
    with ThreadPoolExecutor(1) as worker:
        staged = StagedSwap(describer, tr, weights(0), 2, worker, due=2)
        assert not staged.changed and staged.ready() and not staged.commit()
    assert describer.calls == []


class StepClock:
    """Time that moves only when work is done: ``cost`` seconds per item described."""

    def __init__(self, cost: float) -> None:
        self.now, self.cost = 0.0, cost

    def __call__(self) -> float:
        return self.now

    def describe(self, items: np.ndarray) -> np.ndarray:
        self.now += self.cost * len(items)
        return items * 2


def test_an_idle_worker_works_in_slices_that_fit_the_wait():
    from tracker_proc.swap import IdleWorker

    clock = StepClock(cost=0.01)
    worker = IdleWorker(clock=clock)
    first = worker.submit(clock.describe, np.arange(3.0))
    second = worker.submit(clock.describe, np.arange(10.0, 16.0))
    assert not first.done()  # nothing runs until the loop is idle
    left = worker.work_for(0.035)  # one item to measure, then the two that fit
    assert first.done() and not second.done()
    assert clock.now == pytest.approx(0.03) and left == pytest.approx(0.005)
    assert worker.work_for(0.005) == pytest.approx(0.005)  # under one item: nothing begun
    worker.work_for(0.02)
    assert clock.now == pytest.approx(0.05)
    np.testing.assert_array_equal(second.result(), np.arange(20.0, 32.0, 2))  # the rest, now
    assert clock.now == pytest.approx(0.09)
    np.testing.assert_array_equal(first.result(), [0.0, 2.0, 4.0])


def test_a_result_asked_for_first_finishes_the_jobs_queued_before_it():
    from tracker_proc.swap import IdleWorker

    clock = StepClock(cost=0.01)
    worker = IdleWorker(clock=clock)
    first = worker.submit(clock.describe, np.arange(4.0))
    second = worker.submit(clock.describe, np.arange(2.0))
    np.testing.assert_array_equal(second.result(), [0.0, 2.0])
    assert first.done() and clock.now == pytest.approx(0.06)


def _staged_on_an_idle_worker(at: int = 4, due: int | None = None):
    """Weights 5 staged at frame ``at`` on an idle worker, due at ``due`` (default: ``at``,
    so everything kept is handed over at once), the patches of the frames before it kept (a
    memory of four)."""
    from tracker_proc.swap import IdleWorker

    tr = HybridTracker(HybridConfig(memory=4), frame_rate=10)
    for f in range(1, at):
        frame(tr, f)
    describer = FakeDescriber()
    describer.release.set()
    worker = IdleWorker()
    staged = StagedSwap(describer, tr, weights(5), at, worker, due=at if due is None else due)
    return tr, describer, worker, staged


def test_a_staged_swap_on_an_idle_worker_waits_for_the_loops_idle_time():
    tr, describer, worker, staged = _staged_on_an_idle_worker()
    frame(tr, 4)
    staged.handover(4)
    assert not staged.ready() and describer.calls == []  # the loop was never idle
    worker.work_for(60.0)
    assert staged.ready() and describer.calls[0] == 1  # the first slice measures one patch
    assert sum(describer.calls) == 8
    assert staged.commit() and describer.active_k == 5


def test_kept_lasting_leaves_out_what_that_many_updates_could_push_out():
    tr = HybridTracker(HybridConfig(memory=4), frame_rate=10)
    for f in range(1, 6):
        frame(tr, f)  # two tracks, each remembering its last four patches
    keys, _ = tr.kept()
    assert len(keys) == 8
    assert tr.kept(lasting=1)[0] == [k for i, k in enumerate(keys) if i % 4]  # oldest out
    assert tr.kept(lasting=3)[0] == [keys[3], keys[7]]
    assert tr.kept(lasting=4)[0] == []
    frame(tr, 6, n=1)  # the second track missed: its patches stay, one more for the first
    assert tr.kept(lasting=4)[0] == []
    assert len(tr.kept(lasting=1)[0]) == 6


def test_a_swap_due_later_redescribes_only_what_the_tracker_will_still_remember():
    """Staged at frame 6, due at 10: four updates could push out every patch a memory of four
    holds, so nothing is handed over at first; each frame hands over what is sure to stay."""
    tr, describer, _, staged = _staged_on_an_idle_worker(at=6, due=10)
    assert staged.described == 0
    handed = []
    for f in range(6, 10):
        frame(tr, f, n=2 if f < 8 else 1)  # the second track is missed on frames 8 and 9
        staged.handover(f)
        handed.append(staged.described)
    # The first track: its newest patch each frame. The second: frames 6 and 7's, then the
    # two it kept from before the stage, which its misses let stay.
    assert handed == [2, 4, 6, 8]
    assert staged.commit() and describer.active_k == 5
    assert sum(describer.calls) == 8 == len(tr.kept()[0])  # eagerly: 8 kept + 6 new
    for track in tr.live:
        np.testing.assert_array_equal(track.memory.descriptors(),
                                      np.tile(np.eye(DIM)[5], (len(track.memory), 1)))


def test_an_abandoned_swap_drops_what_the_idle_worker_had_not_done():
    _, describer, worker, staged = _staged_on_an_idle_worker()
    staged.abandon()
    worker.work_for(60.0)
    assert describer.calls == [] and describer.active_k == 0


def test_keeping_pace_spreads_what_is_left_over_the_frames_until_it_is_due():
    from tracker_proc.swap import IdleWorker

    clock = StepClock(cost=0.01)
    worker = IdleWorker(slice_items=2, clock=clock)
    job = worker.submit(clock.describe, np.arange(9.0))  # 5 slices of 2 (the last of 1)
    assert worker.keep_pace(frames=3) == 2 and job.begun == 4  # 5 slices over 3 frames
    assert worker.keep_pace(frames=2) == 2 and job.begun == 8
    assert worker.keep_pace(frames=1) == 1 and job.done() and not worker.pending
    np.testing.assert_array_equal(job.result(), np.arange(0.0, 18.0, 2))


def test_staged_weights_are_loaded_by_the_worker_not_by_the_frame(monkeypatch):
    """Loading a state into the spare model takes some 15 ms: ``stage`` (on the frame) only
    notes the weights, and the first re-describing, on the worker, loads them."""
    from concurrent.futures import ThreadPoolExecutor

    import tracker_proc.describer as describer_module
    from shared.weights import load_pretrained

    loads: list[str] = []
    real = describer_module.load_state

    def load_state(model, tensors):
        loads.append(threading.current_thread().name)
        real(model, tensors)

    monkeypatch.setattr(describer_module, "load_state", load_state)
    pretrained = load_pretrained("alexnet3")
    describer = describer_module.HotSwapDescriber("alexnet3", pretrained)
    patches = np.random.default_rng(0).integers(0, 256, (2, 227, 227, 3), dtype=np.uint8)
    before = describer.describe(patches)
    new = {k: v + 0.05 for k, v in pretrained.items()}
    assert describer.stage(new, 1, "new")
    assert loads == []
    with ThreadPoolExecutor(1, thread_name_prefix="redescribe") as worker:
        staged = worker.submit(describer.describe_staged, patches).result()
    assert len(loads) == 1 and loads[0].startswith("redescribe")
    assert not np.allclose(staged, before, atol=1e-3)
    describer.commit()
    assert len(loads) == 1  # loaded once
    np.testing.assert_allclose(describer.describe(patches), staged, atol=1e-6)
    assert describer.swap(pretrained, 2, "back") and len(loads) == 2  # nothing re-described
