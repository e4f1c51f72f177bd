"""A tracker that vanishes mid-sequence costs the learner nothing (PROTOCOL.md §9).

A real :class:`LearnerServer` serves in a thread (random weights, so nothing is downloaded),
one real ``python -m tracker_proc`` streams a generated sequence to it and is SIGKILLed
mid-sequence, while a second stream, driven from the test, goes on. The killed stream's session
and buffers must be gone within a second or two (its connection closed), not after the silence
timeout, the bytes the learner holds in buffers must fall back to the surviving stream's, and
the killed stream's name must be free again.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zmq

from learner_proc.learner import OnlineLearner
from learner_proc.server import LearnerServer
from shared import protocol as P
from shared.archs import arch_spec
from shared.models import build_model, model_state
from shared.weights import save_npz
from tools.synth import make_sequence

ROOT = Path(__file__).resolve().parent.parent
SPEC = arch_spec("alexnet3")
REPLY_MS = 30_000


def buffer_bytes(learner: OnlineLearner, stream: str | None = None) -> int:
    """Bytes of patches the learner holds in selective buffers (of one stream, or all)."""
    streams = [learner.streams[stream]] if stream else list(learner.streams.values())
    return sum(p.nbytes for st in streams for b in st.buffers for p in b.patches)


def wait_for(condition, seconds: float, what: str) -> float:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > seconds:
            raise AssertionError(f"not within {seconds} s: {what}")
        time.sleep(0.05)
    return time.monotonic() - t0


@pytest.fixture
def served():
    torch.manual_seed(0)
    state = model_state(build_model("alexnet3"))
    learner = OnlineLearner("alexnet3", state)
    learner.learn = False  # buffers and triplets, no optimisation steps: quick and enough here
    d = Path(tempfile.mkdtemp(prefix="dtl-"))
    ctx = zmq.Context()
    log: list[str] = []
    # A silence timeout far beyond the test: only the closed connection can release a session.
    server = LearnerServer(learner, f"ipc://{d}/l.sock", log=log.append, context=ctx,
                           stream_timeout=3600)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    yield server, learner, log, d, state
    server.stop()
    thread.join(10)
    ctx.destroy(linger=0)
    shutil.rmtree(d, ignore_errors=True)


def dealer(server: LearnerServer) -> zmq.Socket:
    sock = server.ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.endpoint)
    return sock


def ask(sock: zmq.Socket, msg: P.Message) -> P.Message:
    sock.send_multipart(P.encode(msg))
    while True:
        assert sock.poll(REPLY_MS), f"no answer to {msg.TYPE}"
        reply = P.decode(sock.recv_multipart())
        if not isinstance(reply, P.Weights):
            return reply


def frame(sock: zmq.Socket, stream: str, seq: str, n: int, rng) -> P.Ack:
    patches = rng.integers(0, 256, (4, SPEC.patch_size, SPEC.patch_size, 3), dtype=np.uint8)
    reply = ask(sock, P.Frame(stream=stream, seq=seq, frame=n, boxes=np.ones((4, 4)),
                              patches=patches))
    assert isinstance(reply, P.Ack) and reply.frame == n, reply
    return reply


def test_killed_tracker_frees_its_session_and_buffers(served):
    server, learner, log, d, state = served
    save_npz(d / "w.npz", state)
    seq = make_sequence(d / "data", name="LONG", num_frames=400, num_objects=4, seed=2,
                        det_miss_rate=0.0, false_positive_rate=0.0)
    rng = np.random.default_rng(0)
    other = dealer(server)
    assert isinstance(ask(other, P.Hello(stream="other", model="alexnet3",
                                         patch_size=SPEC.patch_size)), P.Welcome)
    ask(other, P.SeqStart(stream="other", seq="o", reset=False))
    for n in range(1, 4):
        frame(other, "other", "o", n, rng)

    tracker = subprocess.Popen(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq), "--out", str(d / "out"),
         "--endpoint", server.endpoint, "--stream", "doomed", "--weights", str(d / "w.npz"),
         "--threads", "1", "--precision", "fp32", "--device", "cpu"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    try:
        # Mid-sequence, with buffers of its own: the learner has seen some of its frames.
        wait_for(lambda: any(s.hello.stream == "doomed" and s.last_frame >= 20
                             for s in list(server.sessions.values())), 120,
                 "the tracker streaming frame 20")
        assert buffer_bytes(learner, "doomed") > 0
        tracker.send_signal(signal.SIGKILL)
        tracker.wait(10)
        took = wait_for(lambda: "doomed" not in learner.streams
                        and all(s.hello.stream != "doomed" for s in server.sessions.values()),
                        5, "the killed stream's session and buffers released")
    finally:
        if tracker.poll() is None:
            tracker.kill()
            tracker.wait()
    assert took < 2  # the connection's closing, not the 3600 s silence timeout
    # Either way the closed connection is what ended it: its close event, or (when a frame it
    # had queued is answered first) the reply that cannot be routed to it any more.
    assert any("'doomed': its connection closed" in line or "stream 'doomed' closed" in line
               for line in log), log
    # What the learner holds is the surviving stream's alone, and that stream goes on.
    assert buffer_bytes(learner) == buffer_bytes(learner, "other")
    assert [s.hello.stream for s in server.sessions.values()] == ["other"]
    for n in range(4, 8):
        frame(other, "other", "o", n, rng)
    assert isinstance(ask(other, P.SeqEnd(stream="other", seq="o", frames=7)), P.SeqDone)
    # The killed stream's name is free: a new connection may take it at once.
    again = dealer(server)
    assert isinstance(ask(again, P.Hello(stream="doomed", model="alexnet3",
                                         patch_size=SPEC.patch_size)), P.Welcome)
    assert server.errors == 0
    other.close()
    again.close()


def test_a_raw_client_that_disconnects_is_released(served):
    """The same for a bare DEALER that closes its socket mid-sequence without a bye."""
    server, learner, *_ = served
    rng = np.random.default_rng(1)
    sock = dealer(server)
    ask(sock, P.Hello(stream="raw", model="alexnet3", patch_size=SPEC.patch_size))
    ask(sock, P.SeqStart(stream="raw", seq="r"))
    for n in range(1, 4):
        frame(sock, "raw", "r", n, rng)
    assert "raw" in learner.streams
    sock.close(0)
    wait_for(lambda: not server.sessions and "raw" not in learner.streams, 5,
             "the closed connection's session released")
    assert server.errors == 0 and buffer_bytes(learner) == 0
