"""The tracker's end of the wire: one DEALER socket to the learner.

Two policies decide when published weights are applied:

``deterministic``
    Before frame ``f`` the tracker waits for the learner's acknowledgement of frame ``f - lag``
    and applies exactly the model version named there. The tracker may run ``lag`` frames ahead
    of the learner, both work concurrently, and yet the weights used at every frame are a pure
    function of the inputs.
``async``
    The tracker never waits. Sends that would block (the learner's queue is full, or it is
    stopped) drop that frame's observation and count it; between frames the newest weights
    received, if any, are applied.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zmq

from shared import protocol as P

QUEUE_FRAMES = 16  # frames in flight per direction before async sends start dropping
HANDSHAKE_WAIT = 10.0  # async mode: seconds to wait for the welcome before going on without


class LearnerError(RuntimeError):
    """The learner refused a message, went silent, or answered out of protocol."""


@dataclass
class LinkStats:
    sent: int = 0
    dropped: int = 0
    weights_received: int = 0
    refused: int = 0
    fetched: int = 0  # weights asked for with get_weights because they were not pushed to us
    malformed: int = 0  # messages from the learner that failed validation, dropped
    errors: list[str] = field(default_factory=list)


class LearnerLink:
    """Connection of one tracker stream to a learner.

    Parameters
    ----------
    endpoint : the learner's ROUTER endpoint
    hello : what this stream announces
    mode : "deterministic" or "async"
    lag : frames the tracker may run ahead in deterministic mode
    timeout : seconds to wait for the learner before giving up (deterministic waits, handshake)
    record : called with ``(direction, parts, seq, frame, model_version)`` for every message
        in or out, ``frame`` being the last frame sent and ``model_version`` the one in use
    """

    def __init__(self, endpoint: str, hello: P.Hello, *, mode: str = "deterministic",
                 lag: int = 8, timeout: float = 300.0,
                 record: Callable[[str, list, str, int, int], None] | None = None,
                 context: zmq.Context | None = None) -> None:
        if mode not in ("deterministic", "async"):
            raise ValueError(f"mode must be deterministic or async, not {mode!r}")
        self.hello = hello
        self.mode = mode
        self.lag = max(1, lag)
        self.timeout = timeout
        self.record = record
        self.stats = LinkStats()
        self.sock = (context or zmq.Context.instance()).socket(zmq.DEALER)
        # Async: a short linger so the final bye usually leaves, without hanging on a stopped
        # learner.
        self.sock.setsockopt(zmq.LINGER, 500 if mode == "async" else 2000)
        self.sock.setsockopt(zmq.SNDHWM, QUEUE_FRAMES)
        self.sock.setsockopt(zmq.RCVHWM, 1000)
        self.sock.connect(endpoint)
        self.seq: str | None = None
        self.frame = 0  # last frame sent
        self.model_version = 0  # version the tracker is using; set by whoever applies weights
        self._acks: dict[int, int] = {}
        self._weights: dict[int, P.Weights] = {}
        self._done: P.SeqDone | None = None
        self.welcome: P.Welcome | None = None

    # ------------------------------------------------------------ plumbing

    def _send(self, msg: P.Message, block: bool = True) -> bool:
        parts = P.encode(msg)
        try:
            self.sock.send_multipart(parts, copy=False, flags=0 if block else zmq.NOBLOCK)
        except zmq.Again:
            return False
        if self.record:
            self.record("out", parts, self.seq or "", self.frame, self.model_version)
        return True

    def _receive(self, timeout_ms: int) -> bool:
        """Take in one message if one arrives within ``timeout_ms``; returns whether one did."""
        if not self.sock.poll(timeout_ms, zmq.POLLIN):
            return False
        parts = self.sock.recv_multipart(copy=False)
        if self.record:
            self.record("in", parts, self.seq or "", self.frame, self.model_version)
        try:
            msg = P.decode(parts)
        except P.ProtocolError as exc:
            # Dropped, never fatal by itself: a lost ack ends in a timeout naming the frame,
            # lost weights are fetched again (weights_due).
            self.stats.malformed += 1
            print(f"[tracker] dropped a malformed message from the learner: {exc}",
                  file=sys.stderr, flush=True)
            return True
        if isinstance(msg, P.Weights):
            self.stats.weights_received += 1
            if msg.model != self.hello.model:
                raise LearnerError(f"weights for {msg.model!r}, this stream runs "
                                   f"{self.hello.model!r}")
            if self.mode == "async":
                self._weights.clear()  # only the newest matters when nobody waits
            self._weights[msg.version] = msg
        elif isinstance(msg, P.Ack):
            if msg.seq == self.seq:
                self._acks[msg.frame] = msg.model_version
        elif isinstance(msg, P.SeqDone):
            self._done = msg
        elif isinstance(msg, P.Welcome):
            self.welcome = msg
        elif isinstance(msg, P.Error):
            self.stats.refused += 1
            self.stats.errors.append(f"{msg.code}: {msg.message}")
            if self.mode == "deterministic":
                raise LearnerError(f"the learner refused {msg.about or 'a message'}: "
                                   f"{msg.message}")
        return True

    def _wait(self, ready: Callable[[], bool], what: str, limit: float | None = None,
              fail: bool = True) -> bool:
        """Take in messages until ``ready()``, for at most ``limit`` seconds (default: the
        link's timeout); then raise :class:`LearnerError` naming ``what``, or with
        ``fail=False`` return False."""
        limit = self.timeout if limit is None else limit
        deadline = time.monotonic() + limit
        while not ready():
            left = deadline - time.monotonic()
            if left <= 0:
                if fail:
                    raise LearnerError(f"no {what} from the learner within {limit:.0f}s")
                return False
            self._receive(int(min(left, 1.0) * 1000) + 1)
        return True

    def _drain(self) -> None:
        while self._receive(0):
            pass

    # ------------------------------------------------------------ protocol

    def connect(self) -> P.Welcome | None:
        """Handshake; raises :class:`LearnerError` when the learner refuses it.

        Deterministic mode also fails when no welcome comes within ``timeout``. Async mode waits
        at most ``HANDSHAKE_WAIT`` seconds and then goes on without one: the hello is queued
        ahead of every frame, so a learner that is merely slow or stopped still serves the
        stream in order once it runs, and the tracker never waits on it.
        """
        self._send(self.hello)
        deterministic = self.mode == "deterministic"
        wait = self.timeout if deterministic else min(self.timeout, HANDSHAKE_WAIT)
        answered = self._wait(lambda: self.welcome is not None or bool(self.stats.errors),
                              "welcome", limit=wait, fail=deterministic)
        if self.stats.errors:
            raise LearnerError(f"the learner refused the handshake: {self.stats.errors[-1]}")
        if not answered:
            print(f"[tracker] no welcome from the learner within {wait:.0f}s; going on "
                  "without it (async)", file=sys.stderr, flush=True)
        return self.welcome

    def start_sequence(self, seq: str, reset: bool = True) -> None:
        self.seq, self._acks, self._done, self.frame = seq, {}, None, 0
        self._send(P.SeqStart(stream=self.hello.stream, seq=seq, reset=reset),
                   block=self.mode == "deterministic")
        if self.mode == "deterministic":
            self._wait(lambda: 0 in self._acks, "acknowledgement of seq_start")

    def send_frame(self, frame: int, boxes: np.ndarray, patches: np.ndarray) -> bool:
        """Stream one frame's patches; in async mode returns False when it had to be dropped."""
        self.frame = frame
        ok = self._send(P.Frame(stream=self.hello.stream, seq=self.seq, frame=frame,
                                boxes=boxes, patches=patches), block=self.mode == "deterministic")
        if ok:
            self.stats.sent += 1
        else:
            self.stats.dropped += 1
        return ok

    def weights_due(self, frame: int) -> P.Weights | None:
        """The weights to use from frame ``frame`` on, or None to keep the current ones.

        Deterministic: blocks until frame ``frame - lag`` (or the sequence start) is
        acknowledged and returns the version named there. Async: the newest weights received.
        """
        if self.mode == "async":
            self._drain()  # _receive keeps only the newest weights in async mode
            return self._weights.pop(max(self._weights)) if self._weights else None
        target = max(frame - self.lag, 0)  # 0: the seq_start acknowledgement
        self._wait(lambda: target in self._acks, f"acknowledgement of frame {target}")
        self._drain()
        version = self._acks[target]
        for f in [f for f in self._acks if f < target]:
            del self._acks[f]
        for v in [v for v in self._weights if v < version]:
            del self._weights[v]
        if version != self.model_version and version not in self._weights:
            # Weights precede the ack naming them on this pipe, so these were never pushed to
            # us: we joined after they were published (another stream trained them), or they
            # were dropped on a full queue. Catch up with the learner's current weights.
            self.stats.fetched += 1
            self._send(P.GetWeights(stream=self.hello.stream))
            self._wait(lambda: any(v >= version for v in self._weights),
                       f"weights of version {version} or later")
            newest = max(self._weights)
            return self._weights.pop(newest)
        return self._weights.pop(version, None)

    def end_sequence(self, frames: int, wait: float | None = None) -> P.SeqDone | None:
        """Close the sequence; returns the learner's summary, or None if it did not come in
        time (async mode waits at most ``wait`` seconds, default 2)."""
        sent = self._send(P.SeqEnd(stream=self.hello.stream, seq=self.seq, frames=frames),
                          block=self.mode == "deterministic")
        if not sent:
            return None
        if self.mode == "deterministic":
            self._wait(lambda: self._done is not None, "seq_done")
        else:
            self._wait(lambda: self._done is not None, "seq_done",
                       limit=2.0 if wait is None else wait, fail=False)
        done, self.seq = self._done, None
        return done

    def close(self) -> None:
        try:
            self._send(P.Bye(stream=self.hello.stream), block=False)
        finally:
            self.sock.close()
