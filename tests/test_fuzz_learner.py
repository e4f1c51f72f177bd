"""The learner survives malformed input.

A real :class:`LearnerServer` (real alexnet3 weights) runs in a background thread of the test
process on a private ipc endpoint. Several DEALERs throw malformed and out-of-order messages at
it: one that never said hello, and some that did (one of them in the middle of a sequence), so
that call-order errors are exercised. Every refused message must be answered with an ``error``
and leave the learner exactly as it was; memory must stay flat; and afterwards a good stream
must still train.

The edge cases at the bottom pin down decoder bugs found this way (a crash of the serve loop,
error replies over the header limit, a float accepted as the protocol version).
"""

from __future__ import annotations

import gc
import itertools
import random
import shutil
import tempfile
import threading
import time
import traceback
import tracemalloc
from collections import deque
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from learner_proc.learner import OnlineLearner
from learner_proc.server import MAX_STREAMS, LearnerServer
from shared import protocol as P
from shared.archs import arch_spec
from shared.digest import state_digest
from shared.weights import load_pretrained
from tools.synth import make_sequence
from tracker_proc.patches import crop_patches
from tracker_proc.sources.folder import load_sequence

ARCH = "alexnet3"
SPEC = arch_spec(ARCH)
SIDE = SPEC.patch_size
REPLY_MS = 20_000  # a refusal comes back in milliseconds; this only bounds a dead learner
TRAIN_MS = 120_000  # a frame that completes a batch costs one Adam step on the CPU
BULK_MESSAGES = 5200
WARMUP_MESSAGES = 600
MEMORY_BOUND = 20 << 20


# ------------------------------------------------------------------------------------ harness


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


class Harness:
    """A LearnerServer serving in a thread, with a fresh context and a short ipc path."""

    def __init__(self, pretrained: dict[str, np.ndarray], **server_kw: Any) -> None:
        self.dir = tempfile.mkdtemp(prefix="dfz-")  # ipc paths are limited to ~100 bytes
        self.ctx = zmq.Context()
        self.log_lines = 0
        self.log_tail: deque[str] = deque(maxlen=20)
        self.crash: str | None = None
        self.learner = OnlineLearner(ARCH, pretrained)
        server_kw.setdefault("stream_timeout", 3600.0)
        self.server = LearnerServer(self.learner, f"ipc://{self.dir}/learner.sock",
                                    log=self._log, context=self.ctx, **server_kw)
        self.sockets: list[zmq.Socket] = []
        self.thread = threading.Thread(target=self._serve, name="learner", daemon=True)
        self.thread.start()

    def _log(self, line: str) -> None:
        self.log_lines += 1
        self.log_tail.append(line[:300])  # refusals echo what they refuse: keep the log small

    def _serve(self) -> None:
        try:
            self.server.serve()
        except BaseException:
            self.crash = traceback.format_exc()

    def dealer(self) -> zmq.Socket:
        sock = self.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDTIMEO, REPLY_MS)
        sock.connect(self.server.endpoint)
        self.sockets.append(sock)
        return sock

    def recv(self, sock: zmq.Socket, timeout_ms: int = REPLY_MS) -> P.Message:
        if not sock.poll(timeout_ms, zmq.POLLIN):
            state = "alive" if self.thread.is_alive() else "dead"
            raise AssertionError(f"no reply within {timeout_ms} ms; learner thread {state}\n"
                                 f"{self.crash or ''}\nlog tail: {list(self.log_tail)[-5:]}")
        return P.decode(sock.recv_multipart(copy=False))

    def ask(self, sock: zmq.Socket, parts: list, timeout_ms: int = REPLY_MS) -> P.Message:
        sock.send_multipart(parts, copy=False)
        return self.recv(sock, timeout_ms)

    def close(self) -> None:
        self.server.stop()
        self.thread.join(10)
        for sock in self.sockets:
            sock.close(0)
        self.ctx.destroy(linger=0)
        shutil.rmtree(self.dir, ignore_errors=True)


def snapshot(h: Harness) -> tuple:
    """Everything a refused message must leave alone (``last_seen`` may move: the peer spoke)."""
    lr, srv = h.learner, h.server
    streams = {name: (id(s), s.frames, s.triplets, s.gaps, s.last_frame, id(s.buffers),
                      len(s.buffers), tuple(len(b) for b in s.buffers))
               for name, s in lr.streams.items()}
    sessions = {ident: (s.hello, s.seq, s.last_frame, s.loss_mark)
                for ident, s in srv.sessions.items()}
    return (lr.version, lr.batches, len(lr.losses), len(lr.pending), id(lr.optimizer),
            streams, sessions, srv._weights[0] if srv._weights else None)


def expect_refused(h: Harness, sock: zmq.Socket, parts: list, what: str = "") -> P.Error:
    before, errors = snapshot(h), h.server.errors
    reply = h.ask(sock, parts)
    assert isinstance(reply, P.Error), f"{what}: expected an error, got {reply!r}"
    assert reply.code in ("bad_message", "bad_call"), f"{what}: {reply!r}"
    assert h.server.errors == errors + 1, what
    assert snapshot(h) == before, f"{what}: a refused message changed the learner's state"
    return reply


def as_bytes(parts: list) -> list[bytes]:
    return [p if isinstance(p, bytes) else bytes(memoryview(p).cast("B")) for p in parts]


def pack(header: Any) -> bytes:
    return msgpack.packb(header, use_bin_type=True)


def hello_parts(stream: str, **kw: Any) -> list:
    return P.encode(P.Hello(stream=stream, model=ARCH, patch_size=SIDE, norm=SPEC.norm, **kw))


# ------------------------------------------------------------------------------------ corpus

# Valid messages of every type: the starting points that one mutation turns into garbage.
_TENSORS = {"a.weight": np.arange(6, dtype=np.float32).reshape(2, 3),
            "a.bias": np.ones(2, dtype=np.float32)}


def valid_message(kind: str, stream: str = "fz-anon", seq: str = "q") -> P.Message:
    patches = np.full((2, 4, 4, 3), 7, dtype=np.uint8)
    return {
        "hello": P.Hello(stream=stream, model=ARCH, patch_size=SIDE, norm=SPEC.norm),
        "welcome": P.Welcome(stream=stream, model=ARCH, patch_size=SIDE, norm=SPEC.norm,
                             model_version=0, digest="ab", batch_size=20, buffer_length=19),
        "seq_start": P.SeqStart(stream=stream, seq=seq, reset=False),
        "frame": P.Frame(stream=stream, seq=seq, frame=5, boxes=np.ones((2, 4)),
                         patches=patches),
        "ack": P.Ack(stream=stream, seq=seq, frame=3, model_version=1),
        "seq_end": P.SeqEnd(stream=stream, seq=seq, frames=3),
        "seq_done": P.SeqDone(stream=stream, seq=seq, frames=3, triplets=1, batches=1,
                              model_version=2, losses=[0.5]),
        "weights": P.weights_message(ARCH, 3, _TENSORS, stream=stream, seq=seq, frame=2),
        "get_weights": P.GetWeights(stream=stream),
        "describe": P.Describe(stream=stream, request=1, patches=patches),
        "descriptors": P.Descriptors(stream=stream, request=1, model_version=0,
                                     descriptors=np.zeros((2, 3), np.float32)),
        "bye": P.Bye(stream=stream),
        "error": P.Error(code="oops", message="m", about="frame"),
    }[kind]


KINDS = sorted(P.MESSAGE_TYPES)
BUFFERED = {"frame", "describe", "descriptors", "weights"}
# Field -> what it must be. Fields with a default may be left out; everything else is required.
NAME, NAME0, STR, INT, BOOL, NUMS = "name", "name0", "str", "int", "bool", "nums"
FIELDS: dict[str, dict[str, str]] = {
    "hello": {"stream": NAME, "model": NAME, "patch_size": INT, "norm": NAME, "learn": BOOL,
              "weights": BOOL},
    "welcome": {"stream": NAME, "model": NAME, "patch_size": INT, "norm": NAME,
                "model_version": INT, "digest": STR, "batch_size": INT, "buffer_length": INT},
    "seq_start": {"stream": NAME, "seq": NAME, "reset": BOOL, "buffer_length": INT},
    "frame": {"stream": NAME, "seq": NAME, "frame": INT, "count": INT, "patch_size": INT,
              "boxes": NUMS},
    "ack": {"stream": NAME, "seq": NAME, "frame": INT, "model_version": INT},
    "seq_end": {"stream": NAME, "seq": NAME, "frames": INT},
    "seq_done": {"stream": NAME, "seq": NAME, "frames": INT, "triplets": INT, "batches": INT,
                 "model_version": INT, "losses": NUMS},
    "weights": {"model": NAME, "version": INT, "digest": STR, "stream": NAME0, "seq": NAME0,
                "frame": INT, "tensors": "tensors"},
    "get_weights": {"stream": NAME},
    "describe": {"stream": NAME, "request": INT, "count": INT, "patch_size": INT},
    "descriptors": {"stream": NAME, "request": INT, "model_version": INT, "count": INT,
                    "dim": INT},
    "bye": {"stream": NAME},
    "error": {"code": NAME, "message": STR, "about": STR},
}
OPTIONAL = {("hello", "learn"), ("hello", "weights"), ("seq_start", "reset"),
            ("seq_start", "buffer_length"),
            ("seq_done", "losses"), ("weights", "stream"), ("weights", "seq"),
            ("error", "about")}
UPPER = {("hello", "patch_size"): P.MAX_PATCH_SIDE, ("frame", "count"): P.MAX_PATCHES,
         ("frame", "patch_size"): P.MAX_PATCH_SIDE, ("describe", "count"): P.MAX_PATCHES,
         ("describe", "patch_size"): P.MAX_PATCH_SIDE, ("descriptors", "count"): P.MAX_PATCHES,
         ("descriptors", "dim"): 1 << 20}
LOWER = {("frame", "frame"): 1}  # frame numbers start at 1 (0 is the seq_start's ack)


def valid_parts(kind: str, stream: str = "fz-anon", seq: str = "q") -> tuple[dict, list[bytes]]:
    parts = as_bytes(P.encode(valid_message(kind, stream, seq)))
    return msgpack.unpackb(parts[0], raw=False), parts[1:]


def _bad_values(kind: str, fieldname: str, tag: str) -> list:
    """Values that must be refused for this field (one pass of the seeded bulk generator)."""
    not_str = [None, 0, -1, 1.5, float("nan"), True, [], ["s"], {}, {"a": 1}, b""]
    if tag in (NAME, NAME0):
        return [*not_str, "x" * (P.MAX_NAME_LEN + 1), "é" * 200] + ([""] if tag == NAME else [])
    if tag == STR:
        return not_str
    if tag == INT:
        upper, lower = UPPER.get((kind, fieldname), 2**53), LOWER.get((kind, fieldname), 0)
        return [-1, -(2**63), True, False, 1.0, 2.5, float("nan"), float("inf"), "3", None,
                [], [1], {}, upper + 1, 2**64 - 1, *range(lower)]
    if tag == BOOL:
        return [0, 1, "true", None, 1.5, [], {}, b""]
    if tag == NUMS:
        n = 8 if kind == "frame" else None
        bad_items = [float("nan"), float("inf"), -float("inf"), True, "1", None, [], {}]
        vals: list = [None, "x", 3, {}, True]
        vals += [([0.0] * ((n or 2) - 1)) + [b] for b in bad_items]
        if n:
            vals += [[0.0] * (n - 1), [0.0] * (n + 1), [], [0.0] * 4000]
        return vals
    if tag == "tensors":
        return [None, "x", 3, {}, [1], [None], [[]], ["a"], [{"name": "a.bias"}] * 2,
                [{}] * 2]
    raise AssertionError(tag)


def _tensor_spec_mutations(header: dict, bufs: list[bytes]) -> list[tuple[dict, list[bytes]]]:
    """Weights messages that lie about their tensors (shapes kept clear of int64 overflow)."""
    out = []

    def with_spec(i: int, **change: Any) -> tuple[dict, list[bytes]]:
        h = {**header, "tensors": [dict(s) for s in header["tensors"]]}
        for k, v in change.items():
            if v is _DROP:
                h["tensors"][i].pop(k)
            else:
                h["tensors"][i][k] = v
        return h, list(bufs)

    for i in range(len(header["tensors"])):
        for dtype in ["O", ">f4", "<f16", "float32", "", 4, None, True]:
            out.append(with_spec(i, dtype=dtype))
        for shape in [[-1], [True], [1.5], "6", None, [1] * 9, [[2, 3]], [7], [2, 2], [0],
                      [2**31, 2**31], [12], []]:
            out.append(with_spec(i, shape=shape))
        for name in ["", 7, None, "x" * 200, []]:
            out.append(with_spec(i, name=name))
        for key in ("name", "dtype", "shape"):
            out.append(with_spec(i, **{key: _DROP}))
    specs = header["tensors"]
    out.append(({**header, "tensors": [specs[0], specs[0]]}, [bufs[0], bufs[0]]))  # twice
    out.append((header, bufs[:1]))  # a buffer short
    out.append((header, [*bufs, b"\0" * 8]))  # a buffer over
    out.append(({**header, "digest": "0" * 64}, bufs))
    out.append(({**header, "digest": header["digest"].upper()}, bufs))
    flipped = bytearray(bufs[0])
    flipped[-1] ^= 0x40
    out.append((header, [bytes(flipped), *bufs[1:]]))
    many = [{"name": f"t{i}", "dtype": "|u1", "shape": [1]} for i in range(P.MAX_TENSORS + 1)]
    out.append(({**header, "tensors": many}, [b"\0"] * len(many)))
    return out


_DROP = object()


def structured_corpus() -> list[tuple[str, list[bytes]]]:
    """One mutation of one valid message each: all refused by ``decode``."""
    corpus: list[tuple[str, list[bytes]]] = []
    for kind in KINDS:
        header, bufs = valid_parts(kind)
        for fieldname, tag in FIELDS[kind].items():
            if (kind, fieldname) not in OPTIONAL:
                h = dict(header)
                h.pop(fieldname)
                corpus.append((f"{kind} without {fieldname}", [pack(h), *bufs]))
            for bad in _bad_values(kind, fieldname, tag):
                corpus.append((f"{kind}.{fieldname}={bad!r:.40}",
                               [pack({**header, fieldname: bad}), *bufs]))
        for v in [None, 0, 2, -1, "1", True, 1.5, [1], {"v": 1}, 2**64 - 1]:
            corpus.append((f"{kind} v={v!r}", [pack({**header, "v": v}), *bufs]))
        no_v = dict(header)
        no_v.pop("v")
        corpus.append((f"{kind} without v", [pack(no_v), *bufs]))
        if kind in BUFFERED:
            corpus.append((f"{kind} without buffers", [pack(header)]))
            corpus.append((f"{kind} with an extra part", [pack(header), *bufs, b"extra"]))
            if kind != "weights":
                b = bufs[0]
                for size in (0, 1, len(b) - 1, len(b) + 1, len(b) * 2):
                    corpus.append((f"{kind} buffer of {size} bytes", [pack(header), b"\1" * size]))
        else:
            for extra in ([b""], [b"x"], [b"x", b"y"], [b"\0" * 4096]):
                corpus.append((f"{kind} with {len(extra)} extra parts", [pack(header), *extra]))
        for t in ["", "HELLO", "frames", "hello ", "x" * 1000, 1, None, True, [], {}]:
            corpus.append((f"type={t!r:.20}", [pack({**header, "type": t}), *bufs]))
        no_type = dict(header)
        no_type.pop("type")
        corpus.append((f"{kind} without type", [pack(no_type), *bufs]))
        raw = pack(header)
        for cut in sorted({0, 1, 2, len(raw) // 2, len(raw) - 1}):
            corpus.append((f"{kind} header cut at {cut}", [raw[:cut], *bufs]))
    # Huge counts and impossible sizes.
    for kind in ("frame", "describe"):
        header, bufs = valid_parts(kind)
        for count in (3, P.MAX_PATCHES + 1, 10**6, 2**63, 2**64 - 1):
            h = {**header, "count": count}
            if kind == "frame":
                h["boxes"] = [0.0] * min(4 * count, 4 * (P.MAX_PATCHES + 1))
            corpus.append((f"{kind} count={count}", [pack(h), *bufs]))
        corpus.append((f"{kind} count=1 side=0", [pack({**header, "count": 1, "patch_size": 0,
                                                         "boxes": [0.0] * 4}), b""]))
    header, bufs = valid_parts("weights")
    corpus += [(f"weights spec mutation {i}", [pack(h), *b])
               for i, (h, b) in enumerate(_tensor_spec_mutations(header, bufs))]
    # Valid msgpack that is not a map; maps with nothing useful.
    for obj in [None, 0, 1, -5, 2**64 - 1, 1.5, "hello", [], [1, "hello"], {}, {"v": 1},
                {"type": "hello"}, {"v": 1, "type": "hello"}, [{"v": 1, "type": "bye"}]]:
        corpus.append((f"msgpack {obj!r:.30}", [pack(obj)]))
    # Not msgpack at all, or msgpack the decoder refuses by policy.
    corpus += [
        ("reserved byte", [b"\xc1"]),
        ("bin header", [b"\xc4\x03abc"]),
        ("ext header", [b"\xd4\x01\x00"]),
        ("int map key", [pack({1: 2, "v": 1, "type": "bye", "stream": "s"})]),
        ("trailing bytes", [pack({"v": 1, "type": "bye", "stream": "s"}) + b"\x00"]),
        ("bin field", [pack({"v": 1, "type": "bye", "stream": b"abc"})]),
        ("map of 2**32-1", [b"\xdf\xff\xff\xff\xff"]),
        ("str of 2**32-1", [b"\xdb\xff\xff\xff\xff" + b"x" * 16]),
        ("nested 500", [b"\x82\xa1v\x01\xa4type" + b"\x91" * 500 + b"\xc0"]),
        ("nested 2000", [b"\x81\xa1v" + b"\x91" * 2000 + b"\xc0"]),
    ]
    # A key twice (msgpack-python keeps the last copy; the protocol refuses the map), and bin or
    # ext of length zero (which the unpacker's length limits alone let through), at any depth.
    bye = b"\xa1v\x01\xa4type\xa3bye\xa6stream\xa6fz-idle"
    corpus += [
        ("stream twice", [b"\x84" + bye + b"\xa6stream\xa6fz-seq"]),
        ("v twice", [b"\x84" + bye + b"\xa1v\x01"]),
        ("type twice", [b"\x84" + bye + b"\xa4type\xa3bye"]),
        ("key twice in a nested map", [b"\x84" + bye + b"\xa1x\x82\xa1a\x01\xa1a\x01"]),
        ("empty bin value", [b"\x84" + bye + b"\xa1x\xc4\x00"]),
        ("empty bin key", [b"\x84" + bye + b"\xc4\x00\x01"]),
        ("empty bin in an array", [b"\x84" + bye + b"\xa1x\x91\xc4\x00"]),
        ("empty ext value", [b"\x84" + bye + b"\xa1x\xc7\x00\x01"]),
    ]
    return corpus


def oversized_corpus() -> list[tuple[str, list[bytes]]]:
    big = pack({"v": 1, "type": "bye", "stream": "s", "pad": "x" * P.MAX_HEADER_BYTES})
    near = pack({"v": 1, "type": "bye", "stream": "y" * (P.MAX_HEADER_BYTES - 64)})
    return [("header over the limit", [big]), ("header at the limit, long name", [near]),
            ("random megabyte", [bytes(np.random.default_rng(5).integers(
                0, 256, P.MAX_HEADER_BYTES + 1, dtype=np.uint8))])]


def local_verdict(parts: list[bytes]) -> P.Message | None:
    """None when ``decode`` refuses the message; the message when it is well formed."""
    try:
        return P.decode(parts)
    except P.ProtocolError:
        return None


def garble(rng: random.Random, raw: bytes) -> bytes:
    b = bytearray(raw)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        if op < 0.5 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.75 and b:
            del b[rng.randrange(len(b))]
        else:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
    return bytes(b)


# ------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def pretrained() -> dict[str, np.ndarray]:
    return load_pretrained(ARCH, log=lambda _m: None)


@pytest.fixture(scope="module")
def harness(pretrained):
    h = Harness(pretrained)
    yield h
    h.close()


class Peers:
    """DEALERs in the states call-order errors need."""

    def __init__(self, h: Harness) -> None:
        self.anon = h.dealer()  # never says hello
        self.idle = h.dealer()  # said hello, no sequence
        self.inseq = h.dealer()  # said hello, sequence "q1" started, frames 1 and 2 sent
        self.nolearn = h.dealer()  # learn=False, sequence "q2" started
        assert isinstance(h.ask(self.idle, hello_parts("fz-idle", weights=False)), P.Welcome)
        assert isinstance(h.ask(self.inseq, hello_parts("fz-seq", weights=False)), P.Welcome)
        assert isinstance(h.ask(self.nolearn, hello_parts("fz-nolearn", learn=False,
                                                          weights=False)), P.Welcome)
        for sock, name, seq in ((self.inseq, "fz-seq", "q1"), (self.nolearn, "fz-nolearn", "q2")):
            ack = h.ask(sock, P.encode(P.SeqStart(stream=name, seq=seq, reset=False)))
            assert isinstance(ack, P.Ack) and ack.frame == 0
        rng = np.random.default_rng(0)
        for f, n in ((1, 2), (2, 2)):  # two real frames through the CNN: buffers to protect
            patches = rng.integers(0, 256, (n, SIDE, SIDE, 3), dtype=np.uint8)
            ack = h.ask(self.inseq, P.encode(P.Frame(stream="fz-seq", seq="q1", frame=f,
                                                     boxes=np.ones((n, 4)), patches=patches)))
            assert isinstance(ack, P.Ack) and ack.frame == f
        assert len(h.learner.streams["fz-seq"].buffers) == 2
        self.names = {"fz-idle": self.idle, "fz-seq": self.inseq, "fz-nolearn": self.nolearn}
        self.sessions = [self.idle, self.inseq, self.nolearn]
        self.all = [self.anon, *self.sessions]


@pytest.fixture(scope="module")
def peers(harness):
    return Peers(harness)


# ------------------------------------------------------------------------------------ hypothesis

_scalar = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
           | st.text(max_size=8))
_any = st.recursive(_scalar, lambda c: st.lists(c, max_size=4)
                    | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=16)
_not_str = _scalar.filter(lambda v: not isinstance(v, str)) | st.lists(_scalar, max_size=3)
_not_int = (st.none() | st.booleans() | st.floats() | st.text(max_size=5)
            | st.lists(st.integers(0, 9), max_size=3) | st.dictionaries(st.text(max_size=3),
                                                                       st.integers(0, 9)))
_not_bool = st.none() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=5)


@st.composite
def bad_field(draw) -> list[bytes]:
    """A valid message with one field replaced by a value of the wrong type or out of range."""
    kind = draw(st.sampled_from(KINDS))
    header, bufs = valid_parts(kind)
    fieldname, tag = draw(st.sampled_from(sorted(FIELDS[kind].items())))
    if tag in (NAME, NAME0):
        bad = draw(_not_str | st.text(min_size=P.MAX_NAME_LEN + 1, max_size=400)
                   | (st.just("") if tag == NAME else st.nothing()))
    elif tag == STR:
        bad = draw(_not_str)
    elif tag == INT:
        upper, lower = UPPER.get((kind, fieldname), 2**53), LOWER.get((kind, fieldname), 0)
        bad = draw(_not_int | st.integers(-(2**63), lower - 1)
                   | st.integers(upper + 1, 2**64 - 1))
    elif tag == BOOL:
        bad = draw(_not_bool)
    elif tag == NUMS:
        n = 8 if kind == "frame" else draw(st.integers(1, 6))
        good = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(2**63), 2**63)
        items = draw(st.lists(good, min_size=n - 1, max_size=n - 1))
        poison = draw(st.none() | st.booleans() | st.text(max_size=3)
                      | st.sampled_from([float("nan"), float("inf"), -float("inf")]))
        options = [st.just([*items, poison]),
                   _not_int.filter(lambda v: not isinstance(v, list))]
        if kind == "frame":  # boxes must hold exactly 4 numbers per patch
            options.append(st.lists(good, max_size=20).filter(lambda v: len(v) != 8))
        bad = draw(st.one_of(options))
    else:  # tensors
        bad = draw(_any.filter(lambda v: not isinstance(v, list))
                   | st.lists(_scalar, min_size=1, max_size=3))
    return [pack({**header, fieldname: bad}), *bufs]


@st.composite
def random_header(draw) -> list[bytes]:
    """Anything msgpack can carry, some of it close to a real header."""
    kind = draw(st.sampled_from(KINDS))
    fields = {name: _any for name in FIELDS[kind]}
    shape = draw(st.sampled_from(["any", "near", "bytes"]))
    if shape == "any":
        head = pack(draw(_any))
    elif shape == "near":
        head = pack(draw(st.fixed_dictionaries(
            {"v": st.sampled_from([1, 1, 1, 0, 2, "1"]), "type": st.just(kind)},
            optional=fields)))
    else:
        head = draw(st.binary(max_size=200))
    extra = draw(st.lists(st.binary(max_size=64), max_size=2))
    return [head, *extra]


@st.composite
def mangled(draw) -> list[bytes]:
    """A valid header truncated or with bytes flipped, inserted or deleted."""
    kind = draw(st.sampled_from(KINDS))
    header, bufs = valid_parts(kind)
    raw = bytearray(pack(header))
    if draw(st.booleans()):
        raw = raw[:draw(st.integers(0, len(raw) - 1))]
    else:
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
    return [bytes(raw), *bufs]


@settings(max_examples=500, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.filter_too_much])
@given(parts=st.one_of(bad_field(), random_header(), mangled()), who=st.integers(0, 3))
def test_hypothesis_garbage_is_refused_and_changes_nothing(harness, peers, parts, who):
    msg = local_verdict(parts)
    if msg is None:
        sock = peers.all[who]  # refused by decode whoever sends it
    else:
        assume(not isinstance(msg, P.Hello))  # a well-formed hello might be welcome
        assume(not isinstance(msg, P.Bye))  # a bye without a session is ignored, not refused
        sock = peers.anon  # anything else before hello is a call-order error
    expect_refused(harness, sock, parts, repr([p[:60] for p in parts]))


def test_structured_corpus_is_refused_by_decode():
    """Every entry of the hand-written corpus really is malformed (guards the generator)."""
    for what, parts in structured_corpus() + oversized_corpus():
        assert local_verdict(parts) is None, what


# ------------------------------------------------------------------------------------ bulk


def call_order_messages(rng: random.Random, peers: Peers, h: Harness) -> tuple[zmq.Socket, list,
                                                                              str]:
    """A well-formed message sent at the wrong time, on the wrong connection or for the wrong
    stream: refused by the server, not by ``decode``."""
    inseq_last = next(s.last_frame for s in h.server.sessions.values()
                      if s.hello.stream == "fz-seq")
    side = rng.choice([1, 8, 64, SIDE - 1, SIDE + 1])
    n = rng.randint(1, 3)
    off_patches = np.full((n, side, side, 3), rng.randrange(256), np.uint8)
    empty = np.zeros((0, SIDE, SIDE, 3), np.uint8)
    choice = rng.randrange(16)
    if choice == 0:  # frame before seq_start
        return peers.idle, P.encode(P.Frame(stream="fz-idle", seq="q1", frame=rng.randint(1, 9),
                                            boxes=np.zeros((0, 4)), patches=empty)), "frame idle"
    if choice == 1:  # frames going backwards or repeating
        return peers.inseq, P.encode(P.Frame(stream="fz-seq", seq="q1",
                                             frame=rng.randint(1, inseq_last),
                                             boxes=np.zeros((0, 4)), patches=empty)), "backwards"
    if choice == 2:  # a frame of another sequence
        return peers.inseq, P.encode(P.Frame(stream="fz-seq", seq=rng.choice(["q2", "Q1", "q"]),
                                             frame=rng.randint(3, 2**53),
                                             boxes=np.zeros((0, 4)), patches=empty)), "other seq"
    if choice == 3:  # wrong patch size (decodes fine)
        return peers.inseq, P.encode(P.Frame(stream="fz-seq", seq="q1",
                                             frame=rng.randint(3, 2**53),
                                             boxes=np.ones((n, 4)), patches=off_patches)), "side"
    if choice == 4:  # seq_end for another sequence, or with none started
        sock, name = rng.choice([(peers.inseq, "fz-seq"), (peers.idle, "fz-idle"),
                                 (peers.nolearn, "fz-nolearn")])
        return sock, P.encode(P.SeqEnd(stream=name, seq="zz", frames=rng.randint(0, 99))), "end"
    if choice == 5:  # seq_start while a sequence runs
        sock, name = rng.choice([(peers.inseq, "fz-seq"), (peers.nolearn, "fz-nolearn")])
        return sock, P.encode(P.SeqStart(stream=name, seq=rng.choice(["q1", "q2", "new"]),
                                         reset=rng.random() < 0.5)), "restart"
    if choice == 6:  # second hello, with its own or another name
        sock = rng.choice(peers.sessions)
        return sock, hello_parts(rng.choice([*peers.names, "fz-other"])), "second hello"
    if choice == 7:  # hello with the stream name of another connection
        return peers.anon, hello_parts(rng.choice(list(peers.names))), "name taken"
    if choice == 8:  # hello for another model / patch size / normalisation
        bad = rng.choice([dict(model="vgg16"), dict(model="resnet"), dict(patch_size=224),
                          dict(patch_size=0), dict(norm="none")])
        fields = dict(stream="fz-new", model=ARCH, patch_size=SIDE, norm=SPEC.norm)
        return peers.anon, P.encode(P.Hello(**{**fields, **bad})), "hello mismatch"
    if choice == 9:  # naming another connection's stream, even to say bye
        sock = rng.choice(peers.sessions)
        other = rng.choice([n for n, s in peers.names.items() if s is not sock])
        msg = rng.choice([P.Bye(stream=other), P.GetWeights(stream=other),
                          P.SeqStart(stream=other, seq="x", reset=True),
                          P.SeqEnd(stream=other, seq="q1", frames=1)])
        return sock, P.encode(msg), "other stream"
    if choice == 10:  # messages only the learner sends
        sock = rng.choice(peers.sessions)
        name = next(n for n, s in peers.names.items() if s is sock)
        kind = rng.choice(["welcome", "ack", "seq_done", "weights", "descriptors", "error"])
        return sock, P.encode(valid_message(kind, stream=name)), f"learner-only {kind}"
    if choice == 11:  # describe with the wrong patch size
        sock = rng.choice(peers.sessions)
        name = next(n for n, s in peers.names.items() if s is sock)
        return sock, P.encode(P.Describe(stream=name, request=rng.randint(0, 9),
                                         patches=off_patches)), "describe side"
    # Anything at all before hello (but bye: without a session it is accepted and ignored).
    msg = rng.choice([P.SeqStart(stream="fz-anon", seq="s"), P.GetWeights(stream="fz-anon"),
                      P.SeqEnd(stream="fz-anon", seq="s", frames=0),
                      P.Frame(stream="fz-anon", seq="s", frame=1, boxes=np.zeros((0, 4)),
                              patches=empty),
                      P.Describe(stream="fz-anon", request=0, patches=off_patches)])
    return peers.anon, P.encode(msg), f"{msg.TYPE} before hello"


def bulk_messages(rng: random.Random, peers: Peers, h: Harness, count: int):
    corpus = structured_corpus()
    rng.shuffle(corpus)
    entries = itertools.cycle(corpus)  # ~1800 draws: every entry at least once
    templates = [pack(valid_parts(k)[0]) for k in KINDS if k != "hello"]
    for _ in range(count):
        r = rng.random()
        if r < 0.35:
            what, parts = next(entries)
            yield rng.choice(peers.all), parts, what
        elif r < 0.55:
            yield call_order_messages(rng, peers, h)
        elif r < 0.7:
            size = rng.choice([0, 1, 2, 5, 16, 100, 1000, 5000])
            parts = [rng.randbytes(size), *[rng.randbytes(rng.randint(0, 50))
                                            for _ in range(rng.randint(0, 2))]]
            if local_verdict(parts) is None:
                yield rng.choice(peers.all), parts, "random bytes"
        else:
            parts = [garble(rng, rng.choice(templates))]
            msg = local_verdict(parts)
            if msg is None:
                yield rng.choice(peers.all), parts, "garbled"
            elif not isinstance(msg, (P.Hello, P.Bye)):  # bye before hello gets no answer
                yield peers.anon, parts, "garbled, still well formed, before hello"


def probe_closed(h: Harness, sock: zmq.Socket, name: str) -> bool:
    """Whether ``sock`` has no session (a cheap message gets 'before hello')."""
    reply = h.ask(sock, P.encode(P.SeqEnd(stream=name, seq="probe", frames=0)))
    assert isinstance(reply, P.Error)
    return "before hello" in reply.message


@pytest.mark.slow
def test_bulk_garbage_then_a_good_stream_trains(harness, peers, tmp_path, capsys):
    h = harness
    pretrained_digest = state_digest(h.learner.state())
    assert pretrained_digest == state_digest(h.learner._pretrained)
    rng = random.Random(20240611)
    sent = 0

    def throw(messages) -> None:
        nonlocal sent
        for sock, parts, what in messages:
            expect_refused(h, sock, parts, what)
            sent += 1

    def oversized():
        for i, (what, parts) in enumerate(oversized_corpus()):
            yield peers.all[i % len(peers.all)], parts, what

    gen = bulk_messages(rng, peers, h, BULK_MESSAGES)
    tracemalloc.start()
    try:
        throw(next(gen) for _ in range(WARMUP_MESSAGES))
        throw(oversized())
        gc.collect()
        warm_traced, warm_rss = tracemalloc.get_traced_memory()[0], _rss()
        throw(gen)
        throw(oversized())
        gc.collect()
        end_traced, end_rss = tracemalloc.get_traced_memory()[0], _rss()
    finally:
        tracemalloc.stop()
    assert sent >= 5000, sent
    assert h.thread.is_alive(), h.crash
    growth = end_traced - warm_traced
    with capsys.disabled():
        print(f"\n[fuzz] {sent} refused messages; traced memory {warm_traced / 2**20:.1f} -> "
              f"{end_traced / 2**20:.1f} MiB (+{growth / 2**20:.2f}); RSS "
              f"{warm_rss / 2**20:.0f} -> {end_rss / 2**20:.0f} MiB")
    assert growth < MEMORY_BOUND, f"traced memory grew by {growth / 2**20:.1f} MiB"
    assert end_rss - warm_rss < 3 * MEMORY_BOUND, "RSS grew by more than 60 MiB"

    # Nothing the garbage said was acted on.
    lr, srv = h.learner, h.server
    assert (lr.version, lr.batches, lr.losses, lr.pending) == (0, 0, [], [])
    assert state_digest(lr.state()) == pretrained_digest
    assert sorted(s.hello.stream for s in srv.sessions.values()) == sorted(peers.names)
    assert sorted(lr.streams) == ["fz-nolearn", "fz-seq"]
    assert lr.streams["fz-seq"].frames == 2 and len(lr.streams["fz-seq"].buffers) == 2

    # Sessions are bounded: fill every slot, the next hello is refused, byes free them all.
    extra = []
    for i in range(MAX_STREAMS - len(srv.sessions)):
        sock = h.dealer()
        assert isinstance(h.ask(sock, hello_parts(f"fz-fill-{i}", weights=False)), P.Welcome)
        extra.append((sock, f"fz-fill-{i}"))
    assert len(srv.sessions) == MAX_STREAMS
    late = h.dealer()
    reply = expect_refused(h, late, hello_parts("fz-late"), "hello beyond MAX_STREAMS")
    assert str(MAX_STREAMS) in reply.message
    for sock, name in extra:
        sock.send_multipart(P.encode(P.Bye(stream=name)))
    assert all(probe_closed(h, sock, name) for sock, name in extra)
    for name, sock in peers.names.items():
        sock.send_multipart(P.encode(P.Bye(stream=name)))
        assert probe_closed(h, sock, name)
    assert not srv.sessions and not lr.streams
    # A name freed by bye can be taken by another connection.
    again = h.dealer()
    assert isinstance(h.ask(again, hello_parts("fz-seq", weights=False)), P.Welcome)
    again.send_multipart(P.encode(P.Bye(stream="fz-seq")))
    assert probe_closed(h, again, "fz-seq")

    # A good stream still trains.
    t0 = time.perf_counter()
    done = run_good_stream(h, tmp_path, pretrained_digest)
    with capsys.disabled():
        print(f"[fuzz] good stream: {done.frames} frames, {done.triplets} triplets, "
              f"{done.batches} batches, version {done.model_version}, "
              f"{time.perf_counter() - t0:.1f}s")
    assert h.thread.is_alive(), h.crash


def run_good_stream(h: Harness, tmp_path: Path, pretrained_digest: str, frames: int = 30,
                    ) -> P.SeqDone:
    # Detections without misses or false positives, so that 30 frames fill buffers of 19.
    seq = load_sequence(make_sequence(tmp_path, name="GOOD", num_frames=frames, num_objects=5,
                                      seed=0, det_miss_rate=0.0, false_positive_rate=0.0))
    sock = h.dealer()
    welcome = h.ask(sock, hello_parts("good"))
    assert isinstance(welcome, P.Welcome) and welcome.digest == pretrained_digest
    weights: list[P.Weights] = []

    def until(kind: type, timeout_ms: int = REPLY_MS):
        while True:
            msg = h.recv(sock, timeout_ms)
            if isinstance(msg, P.Weights):
                assert msg.digest == state_digest(msg.tensors)
                assert msg.model == ARCH
                weights.append(msg)
                continue
            assert isinstance(msg, kind), msg
            return msg

    sock.send_multipart(P.encode(P.SeqStart(stream="good", seq="GOOD", reset=True)))
    ack = until(P.Ack)
    assert ack.frame == 0 and ack.model_version == 1  # the reset counts as a version
    versions = [ack.model_version]
    for f in range(1, frames + 1):
        dets = seq.frame_detections(f)
        patches, kept = crop_patches(seq.read_frame(f), dets, SIDE)
        assert patches.shape[1:] == (SIDE, SIDE, 3)
        sock.send_multipart(P.encode(P.Frame(stream="good", seq="GOOD", frame=f,
                                             boxes=dets[kept, :4], patches=patches)),
                            copy=False)
        ack = until(P.Ack, TRAIN_MS)
        assert (ack.seq, ack.frame) == ("GOOD", f)
        # every version an ack names was pushed before it
        assert ack.model_version in {1} | {w.version for w in weights}
        versions.append(ack.model_version)
    assert versions == sorted(versions)
    sock.send_multipart(P.encode(P.SeqEnd(stream="good", seq="GOOD", frames=frames)))
    done = until(P.SeqDone)
    assert done.frames == frames and done.batches >= 1 and done.triplets >= 20
    assert done.batches == h.learner.batches == len(done.losses)
    assert all(np.isfinite(done.losses))
    assert done.model_version == h.learner.version == 1 + done.batches
    trained = [w for w in weights if w.digest != pretrained_digest]
    assert trained, "no trained weights were pushed"
    assert weights[0].digest == pretrained_digest and weights[0].version == 1  # the reset
    assert trained[-1].version == h.learner.version
    assert trained[-1].digest == state_digest(h.learner.state())
    assert len({w.digest for w in trained}) == len(trained)
    sock.send_multipart(P.encode(P.Bye(stream="good")))
    assert probe_closed(h, sock, "good")
    return done


# -------------------------------------------------------------------- edge cases, fixed bugs


@pytest.fixture
def fresh(pretrained):
    h = Harness(pretrained)
    yield h
    h.close()


def _survives(h: Harness, parts: list[bytes]) -> None:
    sock = h.dealer()
    sock.send_multipart(parts)
    for _ in range(100):  # up to 5 s, but a dead learner is noticed at once
        if sock.poll(50, zmq.POLLIN) or not h.thread.is_alive():
            break
    assert h.thread.is_alive(), f"the learner died:\n{h.crash}"
    reply = P.decode(sock.recv_multipart())
    assert isinstance(reply, P.Error) and reply.code == "bad_message", reply
    assert isinstance(h.ask(sock, hello_parts("after")), P.Welcome)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62, 4], [0, 2**63], [2**31, 2**31, 0]])
def test_weights_header_with_overflowing_shape_does_not_kill_learner(fresh, shape):
    head = pack({"v": 1, "type": "weights", "model": ARCH, "version": 1, "digest": "x",
                 "frame": 0, "tensors": [{"name": "w", "dtype": "<f4", "shape": shape}]})
    _survives(fresh, [head, b""])


@pytest.mark.parametrize("key", [b"\xa1v", b"\xa4type"])
def test_deeply_nested_header_does_not_kill_learner(fresh, key):
    rest = b"\xa4type\xa3bye" if key == b"\xa1v" else b"\xa1v\x01"
    _survives(fresh, [b"\x82" + rest + key + b"\x91" * 1010 + b"\xc0"])


def test_float_protocol_version_is_refused():
    with pytest.raises(P.ProtocolError, match="version"):
        P.decode([pack({"v": 1.0, "type": "bye", "stream": "s"})])


def test_describe_without_patches_answers_no_descriptors(fresh):
    sock = fresh.dealer()
    assert isinstance(fresh.ask(sock, hello_parts("d")), P.Welcome)
    reply = fresh.ask(sock, P.encode(P.Describe(stream="d", request=4,
                                                patches=np.zeros((0, SIDE, SIDE, 3), np.uint8))))
    assert isinstance(reply, P.Descriptors), reply
    assert reply.descriptors.shape == (0, SPEC.dim)


@pytest.mark.parametrize("field", ["type", "v", "dtype"])
def test_error_reply_stays_within_the_header_limit(fresh, field):
    def head(value: str) -> dict:
        if field == "dtype":
            return {"v": 1, "type": "weights",
                    "tensors": [{"name": "w", "dtype": value, "shape": [1]}]}
        return {"v": 1, "type": "bye", "stream": "s", field: value}

    # A request of exactly the limit (a str32 costs 4 bytes more than an empty fixstr).
    long = "y" * (P.MAX_HEADER_BYTES - len(pack(head(""))) - 4)
    parts = [pack(head(long))] + ([b"\0" * 4] if field == "dtype" else [])
    assert len(parts[0]) == P.MAX_HEADER_BYTES
    sock = fresh.dealer()
    sock.send_multipart(parts)
    assert sock.poll(REPLY_MS, zmq.POLLIN)
    reply = sock.recv_multipart()
    assert len(reply[0]) <= P.MAX_HEADER_BYTES, f"error header is {len(reply[0])} bytes"
    assert isinstance(P.decode(reply), P.Error)
