"""The link's reconnection rules against scripted stand-in learners (no CNN): one that goes
away mid-sequence, and its successor bound on the same endpoint."""

import contextlib
import threading
import time

import numpy as np
import pytest
import zmq

from shared import protocol as P
from tracker_proc.link import LearnerLink

HELLO = P.Hello(stream="t", model="alexnet3", patch_size=4, norm="imagenet")
BOXES, PATCHES = np.zeros((0, 4)), np.zeros((0, 4, 4, 3), np.uint8)


def weights(version):
    return P.weights_message("alexnet3", version, {"w": np.full(3, version, np.float32)})


class Learner(threading.Thread):
    """Acks every frame at ``version``; with ``die_at`` it closes its socket when that frame
    arrives, unanswered (as a killed learner would). Keeps what it received."""

    def __init__(self, ctx, endpoint, version, die_at=None):
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.bind(endpoint)
        self.version, self.die_at = version, die_at
        self.got: list[P.Message] = []

    def send(self, ident, msg):
        self.sock.send_multipart([ident, *P.encode(msg)])

    def run(self):
        with contextlib.suppress(zmq.ZMQError):  # the test's context destroyed under it
            self.serve()

    def serve(self):
        while True:
            if not self.sock.poll(20000):
                return
            ident, *parts = self.sock.recv_multipart()
            msg = P.decode(parts)
            self.got.append(msg)
            if isinstance(msg, P.Hello):
                w = weights(self.version)
                self.send(ident, P.Welcome(stream="t", model="alexnet3", patch_size=4,
                                           norm="imagenet", model_version=self.version,
                                           digest=w.digest, batch_size=20, buffer_length=19))
            elif isinstance(msg, P.SeqStart):
                self.send(ident, P.Ack(stream="t", seq=msg.seq, frame=0,
                                       model_version=self.version))
            elif isinstance(msg, P.Frame):
                if msg.frame == self.die_at:
                    self.sock.close(0)
                    return
                self.send(ident, P.Ack(stream="t", seq=msg.seq, frame=msg.frame,
                                       model_version=self.version))
            elif isinstance(msg, P.GetWeights):
                self.send(ident, weights(self.version))
            elif isinstance(msg, P.SeqEnd):
                self.send(ident, P.SeqDone(stream="t", seq=msg.seq, frames=msg.frames,
                                           triplets=0, batches=0, model_version=self.version))
            elif isinstance(msg, P.Bye):
                self.sock.close(0)
                return


def restart_later(ctx, endpoint, first, version, delay=0.3):
    """The successor: bound once the first is gone, after a back-off."""
    box = {}

    def go():
        first.join()
        time.sleep(delay)
        box["learner"] = Learner(ctx, endpoint, version)
        box["learner"].start()
    threading.Thread(target=go, daemon=True).start()
    return box


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.destroy(linger=0)  # a failed test may leave a stand-in's socket open


def frames_of(learner):
    return [m.frame for m in learner.got if isinstance(m, P.Frame)]


def test_deterministic_reconnects_at_a_plus_lag_plus_one_and_resends(ctx, tmp_path):
    endpoint = f"ipc://{tmp_path}/l.sock"
    first = Learner(ctx, endpoint, version=3, die_at=5)  # frames 1..4 acknowledged
    first.start()
    box = restart_later(ctx, endpoint, first, version=7)
    link = LearnerLink(endpoint, HELLO, lag=2, timeout=30, context=ctx, reconnect_wait=20)
    link.connect()
    link.start_sequence("S", reset=False, buffer_length=5)
    link.applied(3)
    due = {}
    for f in range(1, 11):
        link.send_frame(f, BOXES, PATCHES)
        w = link.weights_due(f)
        due[f] = w.version if w else None
        if w:
            link.applied(w.version)
    done = link.end_sequence(10)
    link.close()
    lost, back = link.stats.events
    assert lost["acked"] == 4 and back["frame"] == 4 + 2 + 1 and back["resent_from"] == 5
    # Up to frame 6 = A + lag the acks of the first learner; from 7 the successor's weights,
    # fetched although nothing was pushed (its version numbers say nothing about ours).
    assert due == {f: None for f in range(1, 11)} | {7: 7}
    second = box["learner"]
    assert [type(m).__name__ for m in second.got[:2]] == ["Hello", "SeqStart"]
    assert second.got[1].reset is False and second.got[1].seq == "S"
    # The buffers the sequence asked for are asked of the successor too.
    assert [m.buffer_length for m in first.got + second.got
            if isinstance(m, P.SeqStart)] == [5, 5]
    assert frames_of(second) == list(range(5, 11))  # 5..7 resent, then the rest
    assert link.stats.resent == 3 and link.stats.reconnects == 1 and done is not None


def test_deterministic_gives_up_after_the_wait_and_keeps_tracking(ctx, tmp_path):
    endpoint = f"ipc://{tmp_path}/l.sock"
    first = Learner(ctx, endpoint, version=3, die_at=3)
    first.start()
    link = LearnerLink(endpoint, HELLO, lag=1, timeout=30, context=ctx, reconnect_wait=0.5)
    link.connect()
    link.start_sequence("S", reset=False)
    link.applied(3)
    t0 = time.monotonic()
    for f in range(1, 8):
        link.send_frame(f, BOXES, PATCHES)
        assert link.weights_due(f) is None
    assert link.end_sequence(7) is None
    assert time.monotonic() - t0 < 5  # one bounded wait, not one per frame
    link.close()
    assert [e["event"] for e in link.stats.events] == ["lost"]
    assert link.stats.sent + link.stats.dropped == 7


def test_async_reconnects_without_waiting_and_fetches_weights(ctx, tmp_path):
    endpoint = f"ipc://{tmp_path}/l.sock"
    first = Learner(ctx, endpoint, version=3, die_at=4)
    first.start()
    box = restart_later(ctx, endpoint, first, version=9)
    link = LearnerLink(endpoint, HELLO, mode="async", timeout=30, context=ctx,
                       reconnect_wait=20)
    link.connect()
    link.start_sequence("S", reset=False)
    got, f = None, 0
    deadline = time.monotonic() + 20
    while got is None and time.monotonic() < deadline:
        f += 1
        t0 = time.monotonic()
        link.send_frame(f, BOXES, PATCHES)
        got = link.weights_due(f)
        assert time.monotonic() - t0 < 0.5  # never waits
        time.sleep(0.05)
    link.close()
    assert got is not None and got.version == 9
    second = box["learner"]
    kinds = [type(m).__name__ for m in second.got]
    assert kinds[:3] == ["Hello", "GetWeights", "SeqStart"] and not second.got[2].reset
    assert link.stats.events[-1]["event"] == "reconnected"
