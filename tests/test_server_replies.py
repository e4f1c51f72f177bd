"""Which reply the learner gives, case by case, as PROTOCOL.md §3, §4 and §8 state it.

A real :class:`LearnerServer` serves in a thread on a private ipc endpoint. Its model has random
weights (these tests are about replies, not learning), so nothing is downloaded or loaded.
"""

from __future__ import annotations

import contextlib
import importlib.util
import inspect
import re
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
import zmq

import learner_proc.server as server_module
from learner_proc.learner import OnlineLearner
from learner_proc.server import LearnerServer
from shared import protocol as P
from shared.archs import arch_spec
from shared.config import LearnerConfig
from shared.digest import state_digest
from shared.models import build_model, describe, model_state

ARCH = "alexnet3"
SPEC = arch_spec(ARCH)
SIDE = SPEC.patch_size
REPLY_MS = 20_000
QUIET_MS = 300  # how long "no answer" is waited for before a probe proves it
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "external_tracker.py"


class Server:
    """``config``: the learner's (default: the paper's); ``options``: more of
    :class:`LearnerServer`'s keyword arguments."""

    def __init__(self, config: LearnerConfig | None = None, **options: Any) -> None:
        torch.manual_seed(0)
        self.learner = OnlineLearner(ARCH, model_state(build_model(ARCH)), config)
        self.dir = tempfile.mkdtemp(prefix="dsr-")
        self.ctx = zmq.Context()
        self.log: list[str] = []
        self.server = LearnerServer(self.learner, f"ipc://{self.dir}/learner.sock",
                                    log=self.log.append, context=self.ctx,
                                    **{"stream_timeout": 3600, **options})
        self.thread = threading.Thread(target=self.server.serve, daemon=True)
        self.thread.start()
        self.names = (f"s{i}" for i in range(10**6))
        self.sockets: list[zmq.Socket] = []

    def dealer(self) -> zmq.Socket:
        sock = self.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.server.endpoint)
        self.sockets.append(sock)
        return sock

    def hang_up(self, timeout: float = 10.0) -> None:
        """Close every connection made and wait until the learner has released their sessions,
        so that no release happens during the next test (which compares the learner's state)."""
        for sock in self.sockets:
            sock.close(0)
        self.sockets.clear()
        deadline = time.monotonic() + timeout
        while self.server.sessions and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not self.server.sessions, f"sessions left open; log tail {self.log[-3:]}"

    def recv(self, sock: zmq.Socket) -> P.Message:
        assert sock.poll(REPLY_MS, zmq.POLLIN), f"no reply; log tail {self.log[-3:]}"
        return P.decode(sock.recv_multipart())

    def ask(self, sock: zmq.Socket, parts: list) -> P.Message:
        sock.send_multipart(parts)
        return self.recv(sock)

    def session(self, *, seq: str | None = None) -> tuple[zmq.Socket, str]:
        """A connection that said hello (and, with ``seq``, started it, reset off)."""
        sock, name = self.dealer(), next(self.names)
        hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=False)
        assert isinstance(self.ask(sock, P.encode(hello)), P.Welcome)
        if seq is not None:
            ack = self.ask(sock, P.encode(P.SeqStart(stream=name, seq=seq, reset=False)))
            assert isinstance(ack, P.Ack) and ack.frame == 0
        return sock, name

    def close(self) -> None:
        self.server.stop()
        self.thread.join(10)
        self.ctx.destroy(linger=0)
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="module")
def srv():
    s = Server()
    yield s
    s.close()


@pytest.fixture(autouse=True)
def _hang_up(request):
    """After each test on the shared server: its connections closed and their sessions gone."""
    yield
    if "srv" in request.fixturenames:
        request.getfixturevalue("srv").hang_up()


def pack(header: dict) -> bytes:
    return msgpack.packb(header, use_bin_type=True)


def empty_frame(stream: str, seq: str, frame: int) -> list:
    return P.encode(P.Frame(stream=stream, seq=seq, frame=frame, boxes=np.zeros((0, 4)),
                            patches=np.zeros((0, SIDE, SIDE, 3), np.uint8)))


def with_pair(parts: list, key: bytes, value: bytes) -> list:
    """``parts`` with one more key/value pair packed by hand into the header map (msgpack-python
    cannot pack a repeated key); header must be a fixmap."""
    head = bytes(memoryview(parts[0]).cast("B"))
    assert 0x80 <= head[0] < 0x8f
    return [bytes([head[0] + 1]) + head[1:] + key + value, *parts[1:]]


def state(s: Server) -> tuple:
    lr = s.learner
    return (lr.version, lr.batches, len(lr.pending), state_digest(lr.state()),
            {n: (st.frames, st.last_frame, len(st.buffers)) for n, st in lr.streams.items()},
            {i: (x.hello.stream, x.seq, x.last_frame) for i, x in s.server.sessions.items()})


def expect_error(s: Server, sock: zmq.Socket, parts: list, code: str, about: str) -> P.Error:
    before, errors = state(s), s.server.errors
    reply = s.ask(sock, parts)
    assert isinstance(reply, P.Error), reply
    assert (reply.code, reply.about) == (code, about), reply
    assert s.server.errors == errors + 1
    assert state(s) == before, "a refused message changed the learner's state"
    return reply


def expect_no_answer(s: Server, sock: zmq.Socket, parts: list) -> None:
    """Nothing comes back for ``parts``: the answer to a probe sent after it comes first."""
    errors = s.server.errors
    sock.send_multipart(parts)
    assert not sock.poll(QUIET_MS, zmq.POLLIN)
    probe = s.ask(sock, P.encode(P.GetWeights(stream="probe")))  # refused, session or not
    assert isinstance(probe, P.Error) and probe.about == "get_weights", probe
    assert s.server.errors == errors + 1  # the probe's refusal only


def has_session(s: Server, sock: zmq.Socket) -> bool:
    reply = s.ask(sock, P.encode(P.SeqEnd(stream="probe", seq="probe", frames=0)))
    assert isinstance(reply, P.Error) and reply.code == "bad_call", reply
    return "before hello" not in reply.message


# ------------------------------------------------------------------- §8: which error wins


def test_a_malformed_message_is_bad_message_whatever_the_state(srv):
    anon = srv.dealer()
    sock, name = srv.session(seq="q")
    bare = {"v": 1, "type": "seq_done"}
    for who, stream in ((anon, "x"), (sock, name)):
        expect_error(srv, who, [pack(bare)], "bad_message", "")  # not bad_call: step 1 first
        expect_error(srv, who, [pack({**bare, "stream": stream})], "bad_message", "")
    # A malformed hello before any hello, and one from a connection that already has a session.
    for who in (anon, sock):
        expect_error(srv, who, [pack({"v": 1, "type": "hello", "stream": "h", "model": ARCH,
                                      "norm": SPEC.norm})], "bad_message", "")
    # A malformed frame that is also out of order (wrong sequence, number going back).
    expect_error(srv, sock, [pack({"v": 1, "type": "frame", "stream": name, "seq": "zz",
                                   "frame": 1, "count": 1, "patch_size": SIDE, "boxes": []}),
                             b""], "bad_message", "")
    assert has_session(srv, sock) and not has_session(srv, anon)


@pytest.mark.parametrize("kind", ["welcome", "ack", "seq_done", "weights", "descriptors",
                                  "error"])
def test_a_well_formed_learner_to_tracker_type_is_bad_call(srv, kind):
    sock, name = srv.session()
    msg = {
        "welcome": P.Welcome(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm,
                             model_version=0, digest="ab", batch_size=20, buffer_length=19),
        "ack": P.Ack(stream=name, seq="q", frame=1, model_version=0),
        "seq_done": P.SeqDone(stream=name, seq="q", frames=1, triplets=0, batches=0,
                              model_version=0),
        "weights": P.weights_message(ARCH, 1, {"w": np.ones(2, np.float32)}, stream=name),
        "descriptors": P.Descriptors(stream=name, request=1, model_version=0,
                                     descriptors=np.zeros((1, 4), np.float32)),
        "error": P.Error(code="bad_call", message="m"),
    }[kind]
    expect_error(srv, sock, P.encode(msg), "bad_call", kind)
    expect_error(srv, srv.dealer(), P.encode(msg), "bad_call", kind)  # before hello too


# ---------------------------------------------------------------- §2/§4: frame, boxes, keys


def test_frame_zero_is_bad_message_and_a_repeated_number_bad_call(srv):
    sock, name = srv.session(seq="q")
    expect_error(srv, sock, empty_frame(name, "q", 0), "bad_message", "")
    ack = srv.ask(sock, empty_frame(name, "q", 1))
    assert isinstance(ack, P.Ack) and ack.frame == 1
    expect_error(srv, sock, empty_frame(name, "q", 1), "bad_call", "frame")


def test_labels_of_the_wrong_count_are_bad_call_and_change_nothing(srv):
    sock, name = srv.session(seq="q")
    patches = np.full((2, SIDE, SIDE, 3), 9, np.uint8)
    ack = srv.ask(sock, P.encode(P.Frame(stream=name, seq="q", frame=1, boxes=np.zeros((2, 4)),
                                         patches=patches)))
    assert isinstance(ack, P.Ack), ack

    def frame2(labels):
        return P.encode(P.Frame(stream=name, seq="q", frame=2, boxes=np.zeros((2, 4)),
                                patches=patches, labels_frame=1, labels=labels))

    reply = expect_error(srv, sock, frame2((4,)), "bad_call", "frame")
    assert "labels of frame 1: 1 labels for the 2 patches of frame 1" in reply.message
    ack = srv.ask(sock, frame2((4, 5)))  # the same frame, well labelled, is taken
    assert isinstance(ack, P.Ack) and ack.frame == 2, ack
    assert list(srv.learner.streams[name].tracks) == [4, 5]


def test_descriptors_are_taken_when_offered_and_refused_otherwise(srv, monkeypatch):
    """A hello that offers descriptors is welcomed with them taken, and the learner builds its
    buffers from those a frame brings instead of describing the patches; without the offer,
    or of the wrong dimension, a frame's descriptors are bad_call and change nothing."""
    sock, name = srv.dealer(), next(srv.names)
    hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=False,
                    descriptors=True)
    assert srv.ask(sock, P.encode(hello)).descriptors is True
    assert isinstance(srv.ask(sock, P.encode(P.SeqStart(stream=name, seq="d", reset=False))),
                      P.Ack)
    patches = np.zeros((2, SIDE, SIDE, 3), np.uint8)
    seen = []
    observe = srv.learner.observe
    monkeypatch.setattr(srv.learner, "observe",
                        lambda *a: seen.append(a[3]) or observe(*a))
    d = np.eye(2, SPEC.dim, dtype=np.float32)
    frame = P.Frame(stream=name, seq="d", frame=1, boxes=np.zeros((2, 4)), patches=patches,
                    descriptors=d)
    assert isinstance(srv.ask(sock, P.encode(frame)), P.Ack)
    np.testing.assert_array_equal(seen[-1], d)
    wrong = P.Frame(stream=name, seq="d", frame=2, boxes=np.zeros((2, 4)), patches=patches,
                    descriptors=d[:, :7])
    assert "7 dimensions" in expect_error(srv, sock, P.encode(wrong), "bad_call",
                                          "frame").message
    other, other_name = srv.session(seq="e")  # no offer in its hello
    frame = P.Frame(stream=other_name, seq="e", frame=1, boxes=np.zeros((2, 4)),
                    patches=patches, descriptors=d)
    assert "did not offer them" in expect_error(srv, other, P.encode(frame), "bad_call",
                                                "frame").message
    assert len(seen) == 1


def test_negative_box_values_are_accepted(srv):
    sock, name = srv.session(seq="q")
    patches = np.full((1, SIDE, SIDE, 3), 9, np.uint8)
    parts = P.encode(P.Frame(stream=name, seq="q", frame=1, boxes=np.zeros((1, 4)),
                             patches=patches))
    head = msgpack.unpackb(parts[0])
    head["boxes"] = [-12, -3.5, 40, -(2**63)]  # negative ints, a huge one, negative float
    ack = srv.ask(sock, [pack(head), parts[1]])
    assert isinstance(ack, P.Ack) and ack.frame == 1, ack


def test_repeated_keys_and_empty_bin_are_bad_message(srv):
    sock, name = srv.session()
    get = P.encode(P.GetWeights(stream=name))
    expect_error(srv, sock, with_pair(get, b"\xa6stream", b"\xa5other"), "bad_message", "")
    expect_error(srv, sock, with_pair(get, b"\xa6stream", b"\xa0"), "bad_message", "")
    expect_error(srv, sock, with_pair(get, b"\xa1x", b"\xc4\x00"), "bad_message", "")
    expect_error(srv, sock, with_pair(get, b"\xa1x", b"\xc7\x00\x01"), "bad_message", "")
    assert isinstance(srv.ask(sock, with_pair(get, b"\xa1x", b"\xa0")), P.Weights)  # unknown key


# -------------------------------------------------------------------------------- describe


@pytest.mark.parametrize("side", [0, 5, SIDE])
def test_describe_of_no_patches_answers_no_descriptors(srv, side):
    sock, name = srv.session()
    head = pack({"v": 1, "type": "describe", "stream": name, "request": 7, "count": 0,
                 "patch_size": side})
    sock.send_multipart([head, b""])
    assert sock.poll(REPLY_MS, zmq.POLLIN)
    raw = sock.recv_multipart()
    assert len(raw) == 2 and raw[1] == b""
    assert msgpack.unpackb(raw[0])["dim"] == SPEC.dim
    reply = P.decode(raw)
    assert isinstance(reply, P.Descriptors) and reply.request == 7
    assert reply.descriptors.shape == (0, SPEC.dim)


def test_describe_goes_through_the_learners_public_method(srv, monkeypatch):
    calls = []
    real = srv.learner.describe

    def spy(patches):
        calls.append(patches.shape)
        return real(patches)

    monkeypatch.setattr(srv.learner, "describe", spy)
    sock, name = srv.session()
    patches = np.random.default_rng(3).integers(0, 256, (2, SIDE, SIDE, 3), dtype=np.uint8)
    reply = srv.ask(sock, P.encode(P.Describe(stream=name, request=1, patches=patches)))
    assert isinstance(reply, P.Descriptors) and calls == [(2, SIDE, SIDE, 3)]
    np.testing.assert_allclose(reply.descriptors, real(patches), rtol=0, atol=0)
    assert not re.search(r"learner\.model\b", inspect.getsource(server_module))


def test_learner_describe_changes_nothing():
    torch.manual_seed(1)
    lr = OnlineLearner(ARCH, model_state(build_model(ARCH)))
    patches = np.random.default_rng(4).integers(0, 256, (3, SIDE, SIDE, 3), dtype=np.uint8)
    before = (lr.version, lr.batches, len(lr.pending), state_digest(lr.state()), dict(lr.streams))
    d = lr.describe(patches)
    assert d.dtype == np.float32 and d.shape == (3, SPEC.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(d, describe(lr.model.eval(), patches, lr.device))
    assert lr.describe(patches[:0]).shape == (0, SPEC.dim)
    assert (lr.version, lr.batches, len(lr.pending), state_digest(lr.state()),
            dict(lr.streams)) == before


# ------------------------------------------------------------------------------------- bye


def test_bye_without_a_session_is_never_answered(srv):
    anon = srv.dealer()
    expect_no_answer(srv, anon, P.encode(P.Bye(stream="never-said-hello")))
    sock, name = srv.session(seq="q")  # bye with a sequence open: no seq_done, no answer
    expect_no_answer(srv, sock, P.encode(P.Bye(stream=name)))
    assert not has_session(srv, sock)
    expect_no_answer(srv, sock, P.encode(P.Bye(stream=name)))  # said twice: still nothing
    assert name not in srv.learner.streams
    hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=False)
    assert isinstance(srv.ask(sock, P.encode(hello)), P.Welcome)  # the name is free again
    assert has_session(srv, sock)


def test_a_refused_bye_is_still_answered(srv):
    sock, _ = srv.session()
    _, other = srv.session()
    expect_error(srv, sock, P.encode(P.Bye(stream=other)), "bad_call", "bye")
    expect_error(srv, sock, [pack({"v": 1, "type": "bye", "stream": ""})], "bad_message", "")
    expect_error(srv, srv.dealer(), [pack({"v": 1, "type": "bye"})], "bad_message", "")
    assert has_session(srv, sock)


# -------------------------------------------------------------- the example, same rule (§2)


def _load_example() -> Any:
    spec = importlib.util.spec_from_file_location("external_tracker_replies", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_example_does_not_act_on_a_header_with_a_repeated_key():
    ext = _load_example()
    client = ext.Learner.__new__(ext.Learner)  # no socket: only the header check is exercised
    ack = P.encode(P.Ack(stream="s", seq="q", frame=1, model_version=2))
    with pytest.raises(ext.LearnerError, match="twice"):
        client._take(with_pair(ack, b"\xa5frame", b"\x05"))


# ------------------------------------------------------- a disk that fails after a step (§3)


def learning_frames(n: int, objects: int = 2):
    """Frames whose buffers fill at once: with buffers of 2 and batches of 2, a step a frame
    from frame 2 (test_learner.frames)."""
    from test_learner import frames
    return frames(n, objects)


def test_a_failing_checkpoint_or_trace_write_still_acks_and_pushes(monkeypatch, tmp_path):
    import errno
    import os

    import learner_proc.checkpoint as C
    from learner_proc.__main__ import _trace_writer

    def full_disk(folder, learner, reason):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(folder / "ckpt.npz"))

    monkeypatch.setattr(C, "write_checkpoint", full_disk)
    trace = open("/dev/full", "w")  # every flush fails with ENOSPC  # noqa: SIM115
    srv = Server(LearnerConfig(buffer_length=2, batch_size=2),
                 checkpointer=C.Checkpointer(tmp_path, every=1, log=print),
                 trace=_trace_writer(trace))
    try:
        sock, name = srv.dealer(), "disk"
        hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=True)
        assert isinstance(srv.ask(sock, P.encode(hello)), P.Welcome)
        assert isinstance(srv.ask(sock, P.encode(P.SeqStart(stream=name, seq="q",
                                                             reset=False))), P.Ack)
        pushed = []
        for f, patches in enumerate(learning_frames(4), start=1):
            sock.send_multipart(P.encode(P.Frame(stream=name, seq="q", frame=f,
                                                 boxes=np.ones((2, 4)), patches=patches)))
            reply = srv.recv(sock)
            while isinstance(reply, P.Weights):
                pushed.append(reply.version)
                reply = srv.recv(sock)
            assert isinstance(reply, P.Ack) and reply.frame == f, reply
        assert srv.learner.batches >= 2 and pushed and pushed[-1] == srv.learner.version
        assert srv.server.errors == 0
        failed = [line for line in srv.log if line.startswith("could not write")]
        assert len(failed) == 2, failed  # each once, naming the file
        assert any(f"a checkpoint in {tmp_path}" in line and "No space left" in line
                   for line in failed)
        assert any("the trace" in line and "/dev/full" in line for line in failed)
        assert srv.server.write_failures == {f"a checkpoint in {tmp_path}": 3,
                                             "the trace": 4}
    finally:
        srv.close()
        with contextlib.suppress(OSError):  # what it still holds cannot be written either
            trace.close()


# ----------------------------------------------- §6: pushes to a stream that says nothing


def hello_weights(srv: Server, name: str) -> zmq.Socket:
    sock = srv.dealer()
    hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=True)
    assert isinstance(srv.ask(sock, P.encode(hello)), P.Welcome)
    return sock


def train_frames(srv: Server, sock: zmq.Socket, name: str, frames, start: int) -> list[int]:
    """Send ``frames`` as frames ``start``, ``start + 1``, ...; the versions pushed before
    their acks."""
    pushed = []
    for f, patches in enumerate(frames, start=start):
        sock.send_multipart(P.encode(P.Frame(stream=name, seq="q", frame=f,
                                             boxes=np.ones((len(patches), 4)), patches=patches)))
        while isinstance(reply := srv.recv(sock), P.Weights):
            pushed.append(reply.version)
        assert isinstance(reply, P.Ack) and reply.frame == f, reply
    return pushed


def weights_waiting(sock: zmq.Socket) -> list[int]:
    got = []
    while sock.poll(QUIET_MS, zmq.POLLIN):
        msg = P.decode(sock.recv_multipart())
        assert isinstance(msg, P.Weights), msg
        got.append(msg.version)
    return got


def test_a_silent_stream_is_pushed_a_bounded_number_of_versions():
    srv = Server(LearnerConfig(buffer_length=2, batch_size=2))
    try:
        quiet = hello_weights(srv, "quiet")  # connected, then silent: a stalled tracker
        busy = hello_weights(srv, "busy")
        busy.send_multipart(P.encode(P.SeqStart(stream="busy", seq="q", reset=False)))
        assert isinstance(srv.recv(busy), P.Ack)
        frames = list(learning_frames(12))
        pushed = train_frames(srv, busy, "busy", frames[:8], 1)  # a step a frame from 2
        assert pushed == list(range(1, 8))  # the stream that talks gets every version
        limit = server_module.MAX_UNANSWERED_PUSHES
        assert weights_waiting(quiet) == pushed[:limit]
        assert srv.server.withheld_pushes == len(pushed) - limit
        # It speaks again: it catches up (get_weights, PROTOCOL §6), and pushes resume.
        now = srv.ask(quiet, P.encode(P.GetWeights(stream="quiet")))
        assert isinstance(now, P.Weights) and now.version == srv.learner.version
        more = train_frames(srv, busy, "busy", frames[8:], 9)
        assert len(more) == 4 and weights_waiting(quiet) == more[:limit]
    finally:
        srv.close()


# ---------------------------------------------------------------- §4: --once ends on bye


def test_once_ends_on_the_last_bye_not_on_a_closed_connection_or_silence():
    srv = Server(once=True, stream_timeout=0.5)
    try:
        lost, name = srv.session(seq="q")
        lost.close(0)  # its tracker reconnects: the old connection goes first
        deadline = time.monotonic() + 10
        while srv.server.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not srv.server.sessions and "its connection closed" in " ".join(srv.log)
        quiet, _ = srv.session()  # and one that goes silent past the stream timeout
        deadline = time.monotonic() + 10
        while srv.server.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not srv.server.sessions and any("silent for" in line for line in srv.log)
        time.sleep(0.5)
        assert srv.thread.is_alive() and not quiet.closed  # still serving a new connection
        back = srv.dealer()
        hello = P.Hello(stream=name, model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=False)
        assert isinstance(srv.ask(back, P.encode(hello)), P.Welcome)
        back.send_multipart(P.encode(P.Bye(stream=name)))
        srv.thread.join(10)
        assert not srv.thread.is_alive() and srv.log[-1].startswith("stopped:")
    finally:
        srv.close()


def test_a_bye_read_after_its_connection_closed_still_ends_once():
    """A bye read after its closed connection's session was released (the serving loop handles
    what was queued first, test below; this is the fallback): it is late, but the session
    ended by bye all the same, so --once must exit, not wait for ever."""
    srv = Server(once=True)
    srv.close()  # its loop stopped: the messages are handled here, in the order that races
    ctx = zmq.Context()
    tmp = tempfile.mkdtemp(prefix="dsr-")
    server = LearnerServer(srv.learner, f"ipc://{tmp}/l.sock", log=lambda _m: None,
                           context=ctx, once=True)
    tracker = ctx.socket(zmq.DEALER)
    try:
        tracker.connect(server.endpoint)
        hello = P.Hello(stream="t", model=ARCH, patch_size=SIDE, norm=SPEC.norm, weights=False)
        for msg in (hello, P.Bye(stream="t")):
            tracker.send_multipart(P.encode(msg))
        assert server.sock.poll(REPLY_MS)
        ident, *parts = server.sock.recv_multipart(copy=False)
        server.handle(ident.bytes, parts)
        assert isinstance(P.decode(tracker.recv_multipart()), P.Welcome)
        server._release(ident.bytes)  # the close, seen first
        assert not server._bye_ended
        assert server.sock.poll(REPLY_MS)
        ident, *parts = server.sock.recv_multipart(copy=False)
        server.handle(ident.bytes, parts)  # then the bye it had queued
        assert server._bye_ended and server.late_messages == 1 and not server.sessions
    finally:
        tracker.close(0)
        server.sock.close(0)
        ctx.destroy(linger=0)
        shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------- §9: a closed connection's queued messages


def slow_describe(srv: Server, monkeypatch, seconds: float, seen: list | None = None) -> None:
    """Make ``describe`` take ``seconds``: the learner is busy while a peer's messages and its
    close event queue up; ``seen`` gets the streams with a session at each call."""
    real = srv.learner.describe

    def slow(patches):
        if seen is not None:
            seen.append({s.hello.stream for s in list(srv.server.sessions.values())})
        time.sleep(seconds)
        return real(patches)

    monkeypatch.setattr(srv.learner, "describe", slow)


def test_what_a_connection_queued_before_it_closed_is_handled_in_order(monkeypatch):
    """A tracker sends its last frame, seq_end and bye and exits while the learner is busy: the
    close event is there before those messages are read. They are handled all the same (the
    sequence's summary logged, the session ended by bye, so --once exits), none is late."""
    srv = Server(once=True)
    try:
        sock, name = srv.session(seq="q")
        slow_describe(srv, monkeypatch, 1.0)
        patches = np.full((1, SIDE, SIDE, 3), 7, np.uint8)
        for msg in (P.Describe(stream=name, request=1, patches=patches),
                    P.Frame(stream=name, seq="q", frame=1, boxes=np.ones((1, 4)),
                            patches=patches),
                    P.SeqEnd(stream=name, seq="q", frames=1), P.Bye(stream=name)):
            sock.send_multipart(P.encode(msg))
        sock.close(linger=5000)  # the messages leave, then the connection closes
        srv.thread.join(20)
        assert not srv.thread.is_alive(), srv.log[-5:]  # the bye ended the last session
        log = "\n".join(srv.log)
        assert f"stream {name!r}: its connection closed" in log  # seen before the messages
        assert f"{name}/q: 1 frames" in log  # the frame and seq_end were handled
        # At least the frame, seq_end and bye (the describe too if the close came before it)
        assert srv.server.late_messages == 0 and srv.server.after_close >= 3, log
        assert srv.server.errors == 0 and not srv.server.sessions
    finally:
        srv.close()


def test_a_closed_connection_is_released_while_other_streams_keep_the_learner_busy(
        monkeypatch):
    """A stream whose connection closes with nothing queued is released within a few rounds of
    the other connections' messages, not when the socket next runs empty."""
    srv = Server()
    try:
        gone, gone_name = srv.session()
        busy, busy_name = srv.session()
        seen: list[set] = []
        slow_describe(srv, monkeypatch, 0.2, seen)
        requests = 10
        for r in range(requests):  # pipelined: the socket never runs empty meanwhile
            busy.send_multipart(P.encode(P.Describe(
                stream=busy_name, request=r, patches=np.zeros((0, SIDE, SIDE, 3), np.uint8))))
        time.sleep(0.05)  # the first is being described
        gone.close(0)
        for r in range(requests):
            reply = srv.recv(busy)
            assert isinstance(reply, P.Descriptors) and reply.request == r, reply
        assert gone_name in seen[0] and gone_name not in seen[-1], seen
        released = next(i for i, streams in enumerate(seen) if gone_name not in streams)
        assert released <= 2 + server_module.DRAIN_ROUNDS, seen
        assert busy_name in seen[-1] and has_session(srv, busy)
        assert srv.server.late_messages == 0
    finally:
        srv.close()
