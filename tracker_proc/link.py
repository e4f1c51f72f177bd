"""The tracker's end of the wire: one DEALER socket to the learner.

Two policies decide when published weights are applied, each a small object the link defers to
wherever the modes differ (:class:`DeterministicPolicy`, :class:`AsyncPolicy`):

``deterministic``
    Before frame ``f`` the tracker waits for the learner's acknowledgement of frame ``f - lag``
    and applies exactly the model version named there. The tracker may run ``lag`` frames ahead
    of the learner, both work concurrently, and yet the weights used at every frame are a pure
    function of the inputs. So nothing is ever dropped (sends wait for room), the handshake,
    the ``seq_start`` and ``seq_done`` answers are waited for up to the link's timeout, and a
    message the learner refuses is fatal.
``async``
    The tracker never waits. Sends that would block (the learner's queue is full, or it is
    stopped) drop that frame's observation and count it; between frames the newest weights
    received, if any, are applied (older ones are discarded on arrival). The welcome is waited
    for at most ``HANDSHAKE_WAIT`` seconds, and a refusal is counted in :class:`LinkStats` but
    does not stop the tracker. Only the end of a sequence waits on a connected learner:
    ``seq_end`` waits for room in the queue and ``seq_done`` is waited for, both as long as the
    learner keeps answering (:meth:`AsyncPolicy.seq_done_wait`), so that the frames still
    queued are handled and the summary comes.

A learner that is lost (it exited, or stopped answering heartbeats) leaves the link offline;
with ``reconnect_wait`` > 0 the link reconnects to a learner restarted on the same endpoint,
between frames, and the stream goes on with a new ``hello`` and a ``seq_start`` with ``reset``
false, so that the restarted learner keeps the model it resumed (from its checkpoint). The two
policies reconnect by different rules:

``deterministic``
    Nothing changes until the weights due at a frame are those of a frame the lost learner
    never acknowledged: at that frame, ``A + lag + 1`` where ``A`` is the last frame it
    acknowledged, the link waits up to ``reconnect_wait`` seconds for a learner that completes
    a ZMTP handshake, says ``hello``, resends every frame after ``A`` (it keeps the frames not
    yet acknowledged, at most ``lag + 1``), and then waits for acknowledgements as usual. So
    the run is a pure function of its inputs and the fault: ``A`` and the state the restarted
    learner resumed (both in ``run.json``), whatever the restart took within the wait. A
    learner not back by then stays lost for the rest of the sequence (the weights in use are
    kept); the next sequence's start tries again with the same wait.
``async``
    At every frame boundary while offline the link checks, without waiting, whether a learner
    answers on fresh connections; once one does it says ``hello``, asks for the current
    weights, starts the sequence again and streams the next frames (the frames in between
    were dropped and counted).
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from shared import protocol as P
from shared.curve import ClientKeys

# A learner that dies closes its connections at once; one that stalls (stopped, hung, its
# machine gone) stops answering ZMTP heartbeats on the link's second, idle connection (on the
# data connection a ping could wait behind megabytes of patches), which closes after this long.
HEARTBEAT_IVL_MS = 1000
HEARTBEAT_TIMEOUT_MS = 5000
QUEUE_FRAMES = 16  # frames in flight per direction before async sends start dropping
HANDSHAKE_WAIT = 10.0  # async mode: seconds to wait for the welcome before going on without
LOSS_GRACE_MS = 100  # on a loss, messages already arriving on the data connection are taken in
# Async mode, end of a sequence: the longest silence waited for while the learner works through
# the frames queued ahead of the summary. One frame's work is a describe and maybe a training
# step: under a second on an idle CPU, up to 14 s measured on two cores shared by four runs.
ASYNC_END_SILENCE = 30.0

Labels = tuple[int, list[int]]  # (frame, the tracker's identity of each of its patches; 0: none)
Described = tuple[np.ndarray, int]  # (the tracker's descriptors of a frame's patches, version)


class LearnerError(RuntimeError):
    """The learner refused a message, went silent, or answered out of protocol."""


class LearnerLost(LearnerError):
    """The connection to the learner closed (it died or stalled); the link is offline."""


@dataclass
class LinkStats:
    sent: int = 0  # frames delivered to a live connection when they came
    dropped: int = 0  # frames not delivered when they came (full async queue, learner lost)
    resent: int = 0  # frames sent again to a restarted learner (deterministic mode)
    weights_received: int = 0
    refused: int = 0
    fetched: int = 0  # weights asked for with get_weights because they were not pushed to us
    malformed: int = 0  # messages from the learner that failed validation, dropped
    bytes_sent: int = 0  # every part of every message sent, headers included
    lost: str = ""  # why the learner was lost, the last time it was
    lost_after_frame: int | None = None  # the last frame sent before it was
    reconnects: int = 0
    # "lost" and "reconnected" events in order: {"event", "seq", "frame", ...} (run.json)
    events: list[dict] = field(default_factory=list)
    # Milliseconds from taking weights off the socket to the tracker using them (applied()).
    swap_delays_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


class _Wait(NamedTuple):
    """How long to wait for an answer, and whether its absence is a :class:`LearnerError`;
    ``renew``: the limit runs again from each message taken in (the learner is working
    through what was queued ahead of the answer)."""

    limit: float
    required: bool
    renew: bool = False


class DeterministicPolicy:
    """Wait for the learner wherever the results depend on it: weights follow the acks.

    A policy holds no state. The link reads its settings and asks it how long to wait for each
    answer (:class:`_Wait`, or None: not at all) and which weights are due; ``weights_due``
    acts on the :class:`LearnerLink` it serves.
    """

    name = "deterministic"
    linger_ms = 2000  # closing lets the final bye and anything queued leave
    blocking_sends = True  # a full queue waits: a dropped observation would change the results
    newest_weights_only = False  # weights_due looks up the version an ack names
    errors_fatal = True  # a refused message means the run no longer follows its inputs
    reconnect_blocking = True  # one bounded wait, at a frame fixed by the fault (module doc)

    def handshake_wait(self, timeout: float) -> _Wait:
        """The wait for the welcome, given the link's ``timeout``."""
        return _Wait(timeout, required=True)

    def seq_start_wait(self, timeout: float) -> _Wait | None:
        """The wait for the acknowledgement of ``seq_start`` (frame 0)."""
        return _Wait(timeout, required=True)

    def seq_done_wait(self, timeout: float, wait: float | None, connected: bool) -> _Wait:
        """The wait for ``seq_done``; ``wait`` is the caller's limit and ``connected`` whether
        a learner answers the link's idle connection, which only async uses."""
        return _Wait(timeout, required=True)

    def weights_due(self, link: LearnerLink, frame: int,
                    idle: Callable[[], bool] | None = None) -> P.Weights | None:
        """Block until frame ``frame - lag`` (or the sequence start) is acknowledged, doing
        ``idle``'s work meanwhile; return the weights of the version named there, or None when
        the tracker already uses it."""
        target = max(frame - link.lag, 0)  # 0: the seq_start acknowledgement
        link._wait(lambda: target in link._acks, f"acknowledgement of frame {target}",
                   idle=idle)
        link._drain()
        version = link._acks[target]
        for f in [f for f in link._acks if f < target]:
            del link._acks[f]
        for v in [v for v in link._weights if v < version]:
            del link._weights[v]
        have = max(link.model_version, link._held)  # in use, or taken to be used (a stage)
        if (version != have or link._stale) and version not in link._weights:
            # Weights precede the ack naming them on this pipe, so these were never pushed to
            # us: we joined after they were published (another stream trained them), or they
            # were dropped on a full queue. Catch up with the learner's current weights.
            link.stats.fetched += 1
            link._send(P.GetWeights(stream=link.hello.stream))
            link._wait(lambda: any(v >= version for v in link._weights),
                       f"weights of version {version} or later")
            newest = max(link._weights)
            return link._weights.pop(newest)
        return link._weights.pop(version, None)


class AsyncPolicy:
    """Never wait on the learner: drop what does not fit, apply the newest weights received.

    The same settings and methods as :class:`DeterministicPolicy`.
    """

    name = "async"
    linger_ms = 500  # the final bye leaves a live learner, without hanging on a stopped one
    blocking_sends = False  # a full queue drops the message (counted) instead of waiting
    newest_weights_only = True  # nobody waits for a given version: older weights are useless
    errors_fatal = False  # counted in the stats; the tracker goes on
    reconnect_blocking = False  # look at every frame boundary, never wait

    def handshake_wait(self, timeout: float) -> _Wait:
        # Read at call time: HANDSHAKE_WAIT is a module setting (tests shorten it).
        return _Wait(min(timeout, HANDSHAKE_WAIT), required=False)

    def seq_start_wait(self, timeout: float) -> _Wait | None:
        return None

    def seq_done_wait(self, timeout: float, wait: float | None, connected: bool) -> _Wait:
        """Also the wait for room for ``seq_end``. Up to 16 + 64 frames may be queued ahead of
        it (PROTOCOL.md §9), each a describe and maybe a training step for the learner, which
        it shares with every other stream: under a second a step on an idle machine, seconds
        on a busy one. So no fixed limit fits; the wait lasts while answers come (an ack per
        frame, pushes), each silence up to ``ASYNC_END_SILENCE`` (or ``timeout``, if shorter).
        A dead or stalled learner ends it sooner (it is lost), and with none connected nobody
        is waited for."""
        if wait is not None:  # the caller's limit, a fixed one
            return _Wait(wait, required=False)
        silence = min(timeout, ASYNC_END_SILENCE)
        return _Wait(silence if connected else 0.0, required=False, renew=True)

    def weights_due(self, link: LearnerLink, frame: int,
                    idle: Callable[[], bool] | None = None) -> P.Weights | None:
        """The newest weights received since the last call, or None (nothing is waited for, so
        ``idle`` is not called). Acknowledgements are not waited for here: all but the newest
        are let go, or an endless stream (a camera) would keep one per frame."""
        link._drain()  # _receive keeps only the newest weights (newest_weights_only)
        for f in [f for f in link._acks if f < link._last_ack]:
            del link._acks[f]
        return link._weights.pop(max(link._weights)) if link._weights else None


Policy = DeterministicPolicy | AsyncPolicy
POLICIES: dict[str, type[Policy]] = {"deterministic": DeterministicPolicy, "async": AsyncPolicy}


class LearnerLink:
    """Connection of one tracker stream to a learner.

    Parameters
    ----------
    endpoint : the learner's ROUTER endpoint
    hello : what this stream announces
    mode : "deterministic" or "async": which policy (module docstring) the link follows
    lag : frames the tracker may run ahead in deterministic mode
    timeout : seconds to wait for the learner before giving up (deterministic waits, handshake)
    record : called with ``(direction, parts, seq, frame, model_version)`` for every message
        in or out, ``frame`` being the last frame sent and ``model_version`` the one in use
    reconnect_wait : seconds to wait for a restarted learner (module docstring); 0: a lost
        learner stays lost
    curve : keys for a CURVE learner (PROTOCOL.md §13), applied to both connections
    context : the ZeroMQ context to use; by default the link has its own, which
        :meth:`close` terminates so that what is still queued (the bye) leaves first
    """

    def __init__(self, endpoint: str, hello: P.Hello, *, mode: str = "deterministic",
                 lag: int = 8, timeout: float = 300.0,
                 record: Callable[[str, list, str, int, int], None] | None = None,
                 context: zmq.Context | None = None, reconnect_wait: float = 0.0,
                 curve: ClientKeys | None = None) -> None:
        if mode not in POLICIES:
            raise ValueError(f"mode must be deterministic or async, not {mode!r}")
        self.hello = hello
        self.mode = mode
        self.policy: Policy = POLICIES[mode]()
        self.lag = max(1, lag)
        self.timeout = timeout
        self.record = record
        self.stats = LinkStats()
        self.endpoint = endpoint
        self.reconnect_wait = reconnect_wait
        self.curve = curve
        # Its own context unless given one: terminating it is the only way to wait until the
        # queue has left (within the linger), and a process with several links must not wait
        # on the others' queues.
        self._own_context = context is None
        self._ctx = context or zmq.Context()
        self._open()
        self.seq: str | None = None
        self.frame = 0  # last frame sent
        self._model_version = 0  # version the tracker is using: see applied()
        self._acks: dict[int, int] = {}
        self._weights: dict[int, P.Weights] = {}
        self._arrived: dict[int, float] = {}  # version -> perf_counter() when taken in
        self._done: P.SeqDone | None = None
        self._end_refused = False  # the learner refused this sequence's seq_end
        self.welcome: P.Welcome | None = None
        self._offline = ""  # why the learner is lost, while it is
        self._last_ack = -1  # the highest frame of this sequence acknowledged (0: seq_start)
        # Deterministic mode: frames sent and not yet acknowledged, to resend to a restarted
        # learner; at most lag + 1, since the tracker waits for the ack of frame f - lag.
        self._unacked: dict[int, tuple[np.ndarray, np.ndarray, Labels | None,
                                       Described | None]] = {}
        self._gave_up = False  # deterministic: this sequence's one reconnection wait failed
        self._fresh = False  # connections opened since the loss, not yet used
        self._stale = False  # the version numbers in use are an earlier learner's
        self._held = -1  # the newest version taken to be used later (hold()), -1: none
        self._buffer_length = 0  # the open sequence's seq_start field

    @property
    def model_version(self) -> int:
        """The model version the tracker describes with, as last told by :meth:`applied`."""
        return self._model_version

    def applied(self, version: int) -> None:
        """Tell the link which model version the tracker now uses.

        Call it after resetting to the pretrained weights (version 0) and after handling
        weights from :meth:`weights_due`. The version is recorded with every message, and
        deterministic mode fetches the weights an ack names only when they differ from it.
        """
        arrived = self._arrived.pop(version, None)
        if arrived is not None and version != self._model_version:
            self.stats.swap_delays_ms.append(1000 * (time.perf_counter() - arrived))
        self._arrived = {v: t for v, t in self._arrived.items() if v > version}
        self._model_version = version
        self._stale = False

    def hold(self, version: int) -> None:
        """Tell the link the tracker has taken the weights of ``version`` and will apply them
        later (a staged swap, :mod:`tracker_proc.swap`): deterministic mode does not ask for
        them again while acks name them before they are applied."""
        self._held = max(self._held, version)
        self._stale = False  # a version of the learner now answering

    @property
    def online(self) -> bool:
        """Whether a learner is connected (False from a loss until a reconnection)."""
        return not self._offline

    # ------------------------------------------------------------ plumbing

    def _open(self) -> None:
        """Fresh data and pulse connections to the endpoint (at start and to reconnect)."""
        self.sock = self._ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, self.policy.linger_ms)
        self.sock.setsockopt(zmq.SNDHWM, QUEUE_FRAMES)
        self.sock.setsockopt(zmq.RCVHWM, 1000)
        self.sock.setsockopt(zmq.SNDTIMEO, 1000)  # blocking sends wait in slices (_send)
        if self.curve:
            self.curve.apply(self.sock)
        self.sock.connect(self.endpoint)
        # The pulse carries no message; its connection events tell a learner that died or
        # stalled from one that is just busy, and a restarted one that answers (a completed
        # ZMTP handshake) from a stopped one, whose socket still accepts connections.
        self._pulse = self._ctx.socket(zmq.DEALER)
        self._pulse.setsockopt(zmq.LINGER, 0)
        self._pulse.setsockopt(zmq.HEARTBEAT_IVL, HEARTBEAT_IVL_MS)
        self._pulse.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_TIMEOUT_MS)
        if self.curve:
            self.curve.apply(self._pulse)
        self._monitor = self._pulse.get_monitor_socket(
            zmq.EVENT_CONNECTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL)
        self._pulse.connect(self.endpoint)
        self._poller = zmq.Poller()
        self._poller.register(self.sock, zmq.POLLIN)
        self._poller.register(self._monitor, zmq.POLLIN)
        self._connected = self._answered = False

    def _shut(self) -> None:
        self._pulse.disable_monitor()
        self._monitor.close(linger=0)
        self._pulse.close()
        self.sock.close(linger=0 if self._offline else None)

    def _peer_events(self) -> None:
        """Take in connection events; raise :class:`LearnerLost` once the learner is gone."""
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_CONNECTED:
                self._connected = True
            elif event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self._answered = True
            elif event in (zmq.EVENT_HANDSHAKE_FAILED_AUTH, zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL):
                self._lose("the learner refused this tracker's ZMTP handshake (CURVE keys "
                           "missing, wrong or not in its allow-list?)")
            elif event == zmq.EVENT_DISCONNECTED:
                if self._connected and not self._offline:
                    self._lose("the connection to the learner closed (it exited, or answered "
                               f"no heartbeat for {HEARTBEAT_TIMEOUT_MS / 1000:.0f} s)")
                self._connected = self._answered = False
        if self._offline:
            raise LearnerLost(self._offline)

    def _lose(self, why: str) -> None:
        if self._offline:
            return
        # What the learner sent before it went may still be arriving on the data connection:
        # take it in, so that the last acknowledged frame is what the learner did acknowledge.
        while self.sock.poll(LOSS_GRACE_MS):
            self._take(self.sock.recv_multipart(copy=False))
        self._offline = why
        self.stats.lost, self.stats.lost_after_frame = why, self.frame
        self.stats.events.append({"event": "lost", "seq": self.seq or "", "frame": self.frame,
                                  "acked": self._last_ack, "why": why})
        self._fresh = False
        then = ("will wait for a restarted one" if self.reconnect_wait
                else "without learning")
        print(f"[tracker] learner lost after frame {self.frame} of {self.seq!r} (frame "
              f"{self._last_ack} was the last acknowledged): {why}; tracking goes on with the "
              f"weights in use, {then}", file=sys.stderr, flush=True)

    def _send(self, msg: P.Message, block: bool = True) -> bool:
        parts = P.encode(msg)
        deadline = time.monotonic() + self.timeout
        while True:
            self._peer_events()
            try:  # blocking sends wait in slices, so that a lost learner cannot hang them
                self.sock.send_multipart(parts, copy=False, flags=0 if block else zmq.NOBLOCK)
                break
            except zmq.Again:
                if not block:
                    return False
                if time.monotonic() > deadline:
                    raise LearnerError(f"could not send {msg.TYPE} within "
                                       f"{self.timeout:.0f}s") from None
        self.stats.bytes_sent += sum(P.part_view(p).nbytes for p in parts)
        if self.record:
            self.record("out", parts, self.seq or "", self.frame, self.model_version)
        return True

    def _receive(self, timeout_ms: int) -> bool:
        """Take in one message if one arrives within ``timeout_ms``; returns whether one did."""
        if self._offline:
            raise LearnerLost(self._offline)
        ready = dict(self._poller.poll(timeout_ms))
        if self._monitor in ready:
            self._peer_events()
        if self.sock not in ready:
            return False
        self._take(self.sock.recv_multipart(copy=False))
        return True

    def _take(self, parts: list) -> None:
        """Record, decode and act on one message from the learner."""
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
            return
        if isinstance(msg, P.Weights):
            self.stats.weights_received += 1
            if msg.model != self.hello.model:
                raise LearnerError(f"weights for {msg.model!r}, this stream runs "
                                   f"{self.hello.model!r}")
            if self.policy.newest_weights_only:
                self._weights.clear()
            self._weights[msg.version] = msg
            self._arrived[msg.version] = time.perf_counter()
        elif isinstance(msg, P.Ack):
            if msg.seq == self.seq:
                self._acks[msg.frame] = msg.model_version
                self._last_ack = max(self._last_ack, msg.frame)
                for f in [f for f in self._unacked if f <= msg.frame]:
                    del self._unacked[f]
        elif isinstance(msg, P.SeqDone):
            # A late summary of an earlier sequence (async waits only briefly) is not this one's.
            if msg.seq == self.seq:
                self._done = msg
        elif isinstance(msg, P.Welcome):
            self.welcome = msg
        elif isinstance(msg, P.Error):
            self.stats.refused += 1
            self._end_refused |= msg.about == P.SeqEnd.TYPE  # no seq_done will come
            self.stats.errors.append(f"{msg.code}: {msg.message}")
            if self.policy.errors_fatal:
                raise LearnerError(f"the learner refused {msg.about or 'a message'}: "
                                   f"{msg.message}")

    def _wait(self, ready: Callable[[], bool], what: str, within: _Wait | None = None,
              idle: Callable[[], bool] | None = None) -> bool:
        """Take in messages until ``ready()``, for at most ``within.limit`` seconds (default:
        the link's timeout, required); then raise :class:`LearnerError` naming ``what`` or, if
        the answer was not required, return False. ``idle``: a piece of the caller's work
        between looks at the socket, while it returns True (work left)."""
        limit, required, renew = within or _Wait(self.timeout, required=True)
        deadline = time.monotonic() + limit
        while not ready():
            left = deadline - time.monotonic()
            if left <= 0:
                if required:
                    raise LearnerError(f"no {what} from the learner within {limit:.0f}s")
                return False
            busy = idle is not None and idle()
            if busy:
                left = 0.0  # a look, not a wait: more work to do
            if self._receive(int(min(left, 1.0) * 1000) + (0 if busy else 1)) and renew:
                deadline = time.monotonic() + limit
        return True

    def _drain(self) -> None:
        """Take in whatever has arrived; nothing while offline (what was taken in stays)."""
        while not self._offline and self._receive(0):
            pass

    def _try_reconnect(self, frame: int) -> bool:
        """Reconnect to a restarted learner by the policy's rule (module docstring); returns
        whether the link is online again. ``frame``: the frame boundary it happens at."""
        if not self.reconnect_wait or self._gave_up:
            return False
        if not self._fresh:  # the dead learner's connections go; new ones retry by themselves
            self._shut()
            self._open()
            self._fresh = True
        blocking = self.policy.reconnect_blocking
        deadline = time.monotonic() + (self.reconnect_wait if blocking else 0.0)
        while not self._answered:
            with contextlib.suppress(LearnerLost):  # offline until the handshake is redone
                self._peer_events()
            left = deadline - time.monotonic()
            if self._answered:
                break
            if left <= 0:
                if blocking:
                    self._give_up(f"no learner answered within {self.reconnect_wait:.0f} s")
                return False
            self._monitor.poll(int(min(left, 1.0) * 1000) + 1)
        acked, resend = self._last_ack, sorted(self._unacked)
        self._offline, self._fresh = "", False
        self._acks, self._weights, self._arrived = {}, {}, {}
        self._stale = True  # versions continue from the checkpoint: numbers may repeat
        self._held = -1
        self.welcome, errors = None, len(self.stats.errors)
        try:
            self._send(self.hello, block=blocking)
            if blocking:
                left = max(deadline - time.monotonic(), 1.0)
                self._wait(lambda: self.welcome is not None or len(self.stats.errors) > errors,
                           "welcome", _Wait(left, required=False))
                if self.welcome is None:
                    self._give_up("the restarted learner sent no welcome"
                                  + (f" ({self.stats.errors[-1]})"
                                     if len(self.stats.errors) > errors else ""))
                    return False
            else:  # async: the current weights now, not at the next step's push
                self._send(P.GetWeights(stream=self.hello.stream), block=False)
            if self.seq is not None:
                self._send(P.SeqStart(stream=self.hello.stream, seq=self.seq, reset=False,
                                      buffer_length=self._buffer_length), block=blocking)
                if blocking:
                    self._wait(lambda: 0 in self._acks, "acknowledgement of seq_start",
                               _Wait(max(deadline - time.monotonic(), 1.0), required=True))
                    for f in resend:  # the frames the lost learner never acknowledged
                        self._send(self._frame_message(f, *self._unacked[f]))
                        self.stats.resent += 1
        except LearnerLost:
            self._give_up("the restarted learner was lost during the handshake")
            return False
        except LearnerError as exc:
            if not blocking:
                return False
            self._give_up(str(exc))
            return False
        self.stats.reconnects += 1
        event = {"event": "reconnected", "seq": self.seq or "", "frame": frame,
                 "resent_from": resend[0] if resend else None,
                 "model_version": self.welcome.model_version if self.welcome else None,
                 "digest": self.welcome.digest if self.welcome else ""}
        self.stats.events.append(event)
        print(f"[tracker] reconnected to a restarted learner at frame {frame} of {self.seq!r}"
              + (f": its version {event['model_version']}, digest {event['digest'][:16]}"
                 if self.welcome else "")
              + (f"; frames {resend[0]}..{resend[-1]} after the last acknowledged ({acked}) "
                 "sent again" if resend else ""), file=sys.stderr, flush=True)
        return True

    def _give_up(self, why: str) -> None:
        """Deterministic mode: no reconnection for the rest of this sequence."""
        if not self._offline:
            self._offline = why
        self._gave_up, self._unacked = True, {}
        print(f"[tracker] no reconnection in {self.seq!r}: {why}; the rest of the sequence "
              "goes on without learning", file=sys.stderr, flush=True)

    # ------------------------------------------------------------ protocol

    def connect(self) -> P.Welcome | None:
        """Handshake; raises :class:`LearnerError` when the learner refuses it.

        Deterministic mode also fails when no welcome comes within ``timeout``. Async mode waits
        at most ``HANDSHAKE_WAIT`` seconds and then goes on without one: the hello is queued
        ahead of every frame, so a learner that is merely slow or stopped still serves the
        stream in order once it runs, and the tracker never waits on it. A learner lost during
        the handshake leaves the link offline (returns None).
        """
        try:
            return self._connect()
        except LearnerLost:
            return None

    def _connect(self) -> P.Welcome | None:
        self._send(self.hello)
        wait = self.policy.handshake_wait(self.timeout)
        answered = self._wait(lambda: self.welcome is not None or bool(self.stats.errors),
                              "welcome", wait)
        if self.stats.errors:
            raise LearnerError(f"the learner refused the handshake: {self.stats.errors[-1]}")
        if not answered:
            print(f"[tracker] no welcome from the learner within {wait.limit:.0f}s; going on "
                  f"without it ({self.policy.name})", file=sys.stderr, flush=True)
        return self.welcome

    # Each call below survives the learner's loss: from then on the link is offline, frames are
    # counted as dropped, no weights are due and no summary comes (stats.lost says why), until
    # a reconnection (_try_reconnect).

    def start_sequence(self, seq: str, reset: bool = True, buffer_length: int = 0) -> None:
        """Open sequence ``seq`` (``seq_start``; ``buffer_length``: its field, 0 for the
        learner's own), asked again of a restarted learner."""
        self._gave_up, self._unacked = False, {}
        self._buffer_length = buffer_length
        if self._offline:  # a sequence boundary: outside any sequence, a new session
            self.seq = None
            self._try_reconnect(0)
        self.seq, self._acks, self._done, self.frame = seq, {}, None, 0
        self._last_ack, self._held = -1, -1
        try:
            self._send(P.SeqStart(stream=self.hello.stream, seq=seq, reset=reset,
                                  buffer_length=buffer_length),
                       block=self.policy.blocking_sends)
            wait = self.policy.seq_start_wait(self.timeout)
            if wait is not None:
                self._wait(lambda: 0 in self._acks, "acknowledgement of seq_start", wait)
        except LearnerLost:
            pass

    @property
    def takes_descriptors(self) -> bool:
        """Whether the learner answering took this stream's offer of descriptors (its
        welcome said so): :meth:`send_frame` then sends them with the patches."""
        return bool(self.hello.descriptors and self.welcome and self.welcome.descriptors)

    def send_frame(self, frame: int, boxes: np.ndarray, patches: np.ndarray,
                   labels: Labels | None = None, descriptors: Described | None = None,
                   ) -> bool:
        """Stream one frame's patches; returns False when it was dropped (async mode, a full
        queue; any mode, the learner lost). ``labels``: ``(frame, ids)``, the tracker's
        identities of an earlier frame's patches; ``descriptors``: ``(descriptors, model
        version)``, the tracker's own, sent where the learner takes them
        (:class:`shared.protocol.Frame`)."""
        self.frame = frame
        if self.policy.reconnect_blocking and self.reconnect_wait and not self._gave_up:
            # Until acknowledged (a restart resends).
            self._unacked[frame] = (boxes, patches, labels, descriptors)
        try:
            ok = not self._offline and self._send(
                self._frame_message(frame, boxes, patches, labels, descriptors),
                block=self.policy.blocking_sends)
        except LearnerLost:
            ok = False
        if ok:
            self.stats.sent += 1
        else:
            self.stats.dropped += 1
        return ok

    def _frame_message(self, frame: int, boxes: np.ndarray, patches: np.ndarray,
                       labels: Labels | None, descriptors: Described | None) -> P.Frame:
        desc, version = descriptors if descriptors and self.takes_descriptors else (None, 0)
        return P.Frame(stream=self.hello.stream, seq=self.seq, frame=frame, boxes=boxes,
                       patches=patches, labels_frame=labels[0] if labels else 0,
                       labels=tuple(labels[1]) if labels else None, descriptors=desc,
                       descriptors_version=version)

    def weights_due(self, frame: int, idle: Callable[[], bool] | None = None,
                    ) -> P.Weights | None:
        """The weights to use from frame ``frame`` on, or None to keep the current ones.

        Deterministic: blocks until frame ``frame - lag`` (or the sequence start) is
        acknowledged and returns the version named there; while it waits, ``idle`` is called
        again and again, each call a short piece of the caller's work, until it returns False
        (nothing left). Async: the newest weights received. A lost learner is reconnected to
        here, by the policy's rule (module docstring).
        """
        if self._offline and not self.policy.reconnect_blocking:
            self._try_reconnect(frame)
        # Deterministic: what arrived before the loss is used first (noticing the loss takes
        # in what was arriving, so once more); only what never came needs a new learner.
        for attempt in ("as usual", "with what arrived", "reconnected"):
            if attempt == "reconnected" and not (self.policy.reconnect_blocking
                                                 and self._try_reconnect(frame)):
                return None
            try:
                return self.policy.weights_due(self, frame, idle)
            except LearnerLost:
                pass
        return None

    def fetch_weights(self, wait: float = 10.0) -> P.Weights | None:
        """The learner's current weights, asked for now (``get_weights``), or None when it is
        lost or has not answered within ``wait`` seconds. What the tracker uses is unchanged:
        the answer is kept where pushed weights wait, so the policy may still apply it later
        (async: as the newest; deterministic: only when an ack names its version)."""
        if self._offline:
            return None
        # The answer holds the version of the moment it is read, at least the newest acked.
        floor = max(self._acks.values(), default=self.model_version)
        received = self.stats.weights_received
        try:
            self._send(P.GetWeights(stream=self.hello.stream))
            self._wait(lambda: self.stats.weights_received > received
                       and max(self._weights, default=-1) >= floor,
                       "weights", _Wait(wait, required=False))
        except LearnerLost:
            return None
        newest = max(self._weights, default=-1)
        return self._weights[newest] if newest >= floor else None

    def end_sequence(self, frames: int, wait: float | None = None) -> P.SeqDone | None:
        """Close the sequence; returns the learner's summary, or None if it did not come in
        time or the learner is lost.

        Async mode does not drop the ``seq_end`` on a full queue: it waits for room, and then
        for the summary, each while the learner keeps answering (no silence longer than the
        link's timeout), or at most ``wait`` seconds when given.
        """
        end = P.SeqEnd(stream=self.hello.stream, seq=self.seq, frames=frames)
        self._end_refused = False
        try:
            within = self.policy.seq_done_wait(self.timeout, wait, self._answered)
            if self.policy.blocking_sends:
                sent = self._send(end)
            else:  # each try either sends or takes in what the learner answered meanwhile
                sent = self._wait(lambda: self._send(end, block=False), "room for seq_end",
                                  within)
            if sent:
                self._wait(lambda: self._done is not None or self._end_refused, "seq_done",
                           within)
        except LearnerLost:
            pass
        done, self.seq = self._done, None
        return done

    def close(self) -> None:
        """Say bye and close. The bye waits for room in the queue, and what is queued for
        leaving, up to the policy's linger each; a link with its own context waits for that by
        terminating it."""
        linger = _Wait(self.policy.linger_ms / 1000, required=False)
        try:
            if not self._offline:
                bye = P.Bye(stream=self.hello.stream)
                self._wait(lambda: self._send(bye, block=False), "room for bye", linger)
        except LearnerError:  # lost, or an answer taken in meanwhile: nothing left to say
            pass
        finally:
            self._shut()
            if self._own_context:
                self._ctx.term()
