"""The tracker's learner link against a scripted stand-in learner (no CNN involved)."""

import threading
import time

import numpy as np
import pytest
import zmq

from shared import protocol as P
from tracker_proc.link import QUEUE_FRAMES, LearnerError, LearnerLink

HELLO = P.Hello(stream="t", model="alexnet3", patch_size=4, norm="imagenet")


def weights(version):
    return P.weights_message("alexnet3", version, {"w": np.full(3, version, np.float32)})


class FakeLearner(threading.Thread):
    """Answers like the learner: welcome, weights v1 + ack 0 on seq_start; on frame 2 a
    malformed message, then weights v2 and the ack; acks for every other frame."""

    def __init__(self, ctx, endpoint, push_v2=True):
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.bind(endpoint)
        self.push_v2 = push_v2
        self.version = 1

    def send(self, ident, msg):
        self.sock.send_multipart([ident, *P.encode(msg)])

    def run(self):
        while True:
            ident, *parts = self.sock.recv_multipart()
            msg = P.decode(parts)
            if isinstance(msg, P.Hello):
                self.send(ident, P.Welcome(stream="t", model="alexnet3", patch_size=4,
                                           norm="imagenet", model_version=0, digest="",
                                           batch_size=20, buffer_length=19))
            elif isinstance(msg, P.SeqStart):
                self.send(ident, weights(1))
                self.send(ident, P.Ack(stream="t", seq=msg.seq, frame=0, model_version=1))
            elif isinstance(msg, P.Frame):
                if msg.frame == 2:
                    self.sock.send_multipart([ident, b"\x93garbage"])
                    self.version = 2
                    if self.push_v2:
                        self.send(ident, weights(2))
                self.send(ident, P.Ack(stream="t", seq=msg.seq, frame=msg.frame,
                                       model_version=self.version))
            elif isinstance(msg, P.GetWeights):
                self.send(ident, weights(self.version))
            elif isinstance(msg, P.SeqEnd):
                self.send(ident, P.SeqDone(stream="t", seq=msg.seq, frames=msg.frames,
                                           triplets=0, batches=1, model_version=self.version))
            elif isinstance(msg, P.Bye):
                self.sock.close(0)
                return


@pytest.mark.parametrize("push_v2", [True, False])
def test_deterministic_link_applies_the_acknowledged_version(tmp_path, push_v2):
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/l.sock"
    fake = FakeLearner(ctx, endpoint, push_v2)
    fake.start()
    link = LearnerLink(endpoint, HELLO, mode="deterministic", lag=2, timeout=10, context=ctx)
    link.connect()
    link.start_sequence("s")
    empty = np.zeros((0, 4, 4, 3), np.uint8)
    applied = {}
    for frame in range(1, 7):
        link.send_frame(frame, np.zeros((0, 4)), empty)
        w = link.weights_due(frame)
        if w is not None:
            applied[frame] = w.version
            link.applied(w.version)
    # v1 (seq_start) from frame 1; v2, finished while frame 2 was processed, at frame 2 + lag.
    assert applied == {1: 1, 4: 2}
    assert link.stats.malformed == 1  # dropped and counted, not fatal
    assert link.stats.fetched == (0 if push_v2 else 1)  # never pushed: asked for
    assert link.end_sequence(6).batches == 1
    link.close()
    fake.join(5)
    ctx.term()


class SlowFirstAck(FakeLearner):
    """The ack of frame 1 comes 0.3 s late."""

    def send(self, ident, msg):
        if isinstance(msg, P.Ack) and msg.frame == 1:
            time.sleep(0.3)
        super().send(ident, msg)


def test_a_deterministic_wait_does_the_callers_work_until_none_is_left(tmp_path):
    """weights_due's ``idle``: called between looks at the socket while the ack is awaited, as
    long as it says work is left; then the wait blocks as before."""
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/l.sock"
    fake = SlowFirstAck(ctx, endpoint)
    fake.start()
    link = LearnerLink(endpoint, HELLO, mode="deterministic", lag=1, timeout=10, context=ctx)
    link.connect()
    link.start_sequence("s")
    empty = np.zeros((0, 4, 4, 3), np.uint8)
    pieces = []

    def idle() -> bool:
        pieces.append(time.monotonic())
        return len(pieces) < 3

    link.send_frame(1, np.zeros((0, 4)), empty)
    link.applied(link.weights_due(1).version)  # the ack of seq_start
    link.send_frame(2, np.zeros((0, 4)), empty)
    began = time.monotonic()
    assert link.weights_due(2, idle=idle) is None  # frame 1's ack: v1, in use already
    assert len(pieces) == 3  # every piece, then a plain wait for the late ack
    assert time.monotonic() - began >= 0.25 and pieces[-1] - began < 0.2
    assert link.end_sequence(2).batches == 1
    link.close()
    fake.join(5)
    ctx.term()


@pytest.mark.parametrize(("mode", "linger", "blocking"),
                         [("deterministic", 2000, True), ("async", 500, False)])
def test_link_settings_follow_the_mode_and_the_version_is_told(tmp_path, mode, linger, blocking):
    ctx = zmq.Context()
    link = LearnerLink(f"ipc://{tmp_path}/nobody.sock", HELLO, mode=mode, context=ctx)
    assert link.policy.name == mode and link.policy.blocking_sends is blocking
    assert link.sock.getsockopt(zmq.LINGER) == linger
    assert link.sock.getsockopt(zmq.SNDHWM) == QUEUE_FRAMES
    assert link.model_version == 0
    link.applied(3)
    assert link.model_version == 3
    with pytest.raises(AttributeError):
        link.model_version = 4  # only applied() changes it
    link.close()
    ctx.term()
    with pytest.raises(ValueError, match="deterministic or async"):
        LearnerLink("ipc://unused", HELLO, mode="fast")


def test_deterministic_link_times_out_naming_what_it_waited_for(tmp_path):
    ctx = zmq.Context()
    link = LearnerLink(f"ipc://{tmp_path}/nobody.sock", HELLO, timeout=0.5, context=ctx)
    with pytest.raises(LearnerError, match="no welcome from the learner within 0s"):
        link.connect()
    link.close()
    ctx.term()


def test_async_link_never_waits_on_an_absent_learner(tmp_path, monkeypatch):
    import time

    import tracker_proc.link as link_module

    monkeypatch.setattr(link_module, "HANDSHAKE_WAIT", 0.3)
    ctx = zmq.Context()
    link = LearnerLink(f"ipc://{tmp_path}/nobody.sock", HELLO, mode="async", timeout=300,
                       context=ctx)
    t0 = time.monotonic()
    assert link.connect() is None
    link.start_sequence("s")
    patches = np.zeros((1, 4, 4, 3), np.uint8)
    for frame in range(1, 41):
        link.send_frame(frame, np.zeros((1, 4)), patches)
        assert link.weights_due(frame) is None
    assert link.end_sequence(40) is None  # no learner connected: nobody to wait for
    assert time.monotonic() - t0 < 5
    # The queue holds QUEUE_FRAMES messages (hello and seq_start among them); the rest drop.
    assert link.stats.dropped > 0 and link.stats.sent + link.stats.dropped == 40
    link.close()
    ctx.term()


def test_a_late_seq_done_is_not_the_next_sequences_summary(tmp_path, monkeypatch):
    import tracker_proc.link as link_module

    monkeypatch.setattr(link_module, "HANDSHAKE_WAIT", 0.1)
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/late.sock"
    router = ctx.socket(zmq.ROUTER)
    router.bind(endpoint)
    link = LearnerLink(endpoint, HELLO, mode="async", context=ctx)
    link.connect()  # no welcome: async goes on
    link.start_sequence("s1")
    assert link.end_sequence(3, wait=0.1) is None  # the summary of s1 is late
    ident = None
    while True:  # the learner takes in hello, seq_start and seq_end of s1
        ident, *parts = router.recv_multipart()
        if isinstance(P.decode(parts), P.SeqEnd):
            break
    link.start_sequence("s2")

    def done(seq, frames):
        return P.SeqDone(stream="t", seq=seq, frames=frames, triplets=0, batches=1,
                         model_version=0)

    router.send_multipart([ident, *P.encode(done("s1", 3))])  # s1's, after s2 began
    router.send_multipart([ident, *P.encode(done("s2", 5))])
    summary = link.end_sequence(5, wait=5)
    assert summary is not None and (summary.seq, summary.frames) == ("s2", 5)
    link.close()
    router.close(0)
    ctx.term()


def test_async_link_keeps_no_table_of_every_ack(tmp_path):
    import time

    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/acks.sock"
    fake = FakeLearner(ctx, endpoint)
    fake.start()
    link = LearnerLink(endpoint, HELLO, mode="async", timeout=10, context=ctx)
    link.connect()
    link.start_sequence("s")
    empty = np.zeros((0, 4, 4, 3), np.uint8)
    last_sent = 0
    for frame in range(1, 301):
        if link.send_frame(frame, np.zeros((0, 4)), empty):
            last_sent = frame
        if (w := link.weights_due(frame)) is not None:
            link.applied(w.version)
        time.sleep(0.001)
    assert last_sent > 100
    link._wait(lambda: link._last_ack >= last_sent, "the last ack")
    link.weights_due(300)
    assert len(link._acks) <= 1  # a camera's endless sequence stays bounded
    link.close()
    fake.join(5)
    ctx.term()


class SlowLearner(threading.Thread):
    """Takes in one message at a time and ``delay`` seconds per frame, with room for two
    queued: an async tracker's queue fills and its sends drop. Answers seq_end with the count
    of frames it received (``answer_end`` "done"), a refusal ("refuse") or nothing (None)."""

    def __init__(self, ctx, endpoint, delay, answer_end="done"):
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.RCVHWM, 2)
        self.sock.bind(endpoint)
        self.delay, self.answer_end = delay, answer_end
        self.frames, self.got = 0, []

    def send(self, ident, msg):
        self.sock.send_multipart([ident, *P.encode(msg)])

    def run(self):
        while self.sock.poll(30_000):
            ident, *parts = self.sock.recv_multipart()
            msg = P.decode(parts)
            self.got.append(msg.TYPE)
            if isinstance(msg, P.Hello):
                self.send(ident, P.Welcome(stream="t", model="alexnet3", patch_size=4,
                                           norm="imagenet", model_version=0, digest="",
                                           batch_size=20, buffer_length=19))
            elif isinstance(msg, (P.SeqStart, P.Frame)):
                if isinstance(msg, P.Frame):
                    time.sleep(self.delay)
                    self.frames += 1
                self.send(ident, P.Ack(stream="t", seq=msg.seq, frame=getattr(msg, "frame", 0),
                                       model_version=0))
            elif isinstance(msg, P.SeqEnd) and self.answer_end == "done":
                self.send(ident, P.SeqDone(stream="t", seq=msg.seq, frames=self.frames,
                                           triplets=0, batches=0, model_version=0))
            elif isinstance(msg, P.SeqEnd) and self.answer_end == "refuse":
                self.send(ident, P.Error(code="bad_call", message="no", about="seq_end"))
            elif isinstance(msg, P.Bye):
                return


def stream_frames(link, frames: int) -> None:
    big = np.zeros((4, 64, 64, 3), np.uint8)  # 48 KiB a frame: few fit in the socket buffers
    for frame in range(1, frames + 1):
        link.send_frame(frame, np.zeros((4, 4)), big)


def test_async_end_waits_for_the_queued_frames_and_the_summary(tmp_path):
    """The learner is far behind when the sequence ends: seq_end waits for room (not dropped
    as frames are), and seq_done for every frame queued ahead of it, longer than any fixed
    couple of seconds; then the bye leaves before close() returns."""
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/slow.sock"
    slow = SlowLearner(ctx, endpoint, delay=0.15)
    slow.start()
    link = LearnerLink(endpoint, HELLO, mode="async")  # its own context
    link.connect()
    link.start_sequence("s")
    stream_frames(link, 40)
    assert link.stats.dropped > 0  # the queue was full when the sequence ended
    summary = link.end_sequence(40)
    assert summary is not None and summary.frames == link.stats.sent, summary
    link.close()
    slow.join(10)
    assert slow.got[-2:] == ["seq_end", "bye"] and not slow.is_alive()
    slow.sock.close(0)
    ctx.term()


@pytest.mark.parametrize(("answer", "timeout", "silence"),
                         [(None, 0.5, 30.0), (None, 300, 0.5), ("refuse", 300, 30.0)])
def test_async_end_gives_up_on_a_learner_that_does_not_answer_it(tmp_path, answer, timeout,
                                                                 silence, monkeypatch):
    """Silent after the last ack: one silence of ASYNC_END_SILENCE or the link's timeout,
    the shorter; refused: at once."""
    import tracker_proc.link as link_module

    monkeypatch.setattr(link_module, "ASYNC_END_SILENCE", silence)
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/mute.sock"
    mute = SlowLearner(ctx, endpoint, delay=0.0, answer_end=answer)
    mute.start()
    link = LearnerLink(endpoint, HELLO, mode="async", context=ctx, timeout=timeout)
    link.connect()
    link.start_sequence("s")
    stream_frames(link, 5)
    t0 = time.monotonic()
    assert link.end_sequence(5) is None
    assert time.monotonic() - t0 < 5
    assert not link.stats.lost
    link.close()
    mute.join(10)
    mute.sock.close(0)
    ctx.term()
