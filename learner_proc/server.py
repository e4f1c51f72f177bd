"""The learner's ZeroMQ loop: validates every message, drives :class:`OnlineLearner`, answers.

One ROUTER socket serves every stream. Per stream the calls must come in the order
``hello → (seq_start → frame* → seq_end)* → bye``; anything else is answered with an
:class:`~shared.protocol.Error` and dropped without touching any state. ``describe`` and
``get_weights`` are allowed at any time after ``hello``.

Precedence (PROTOCOL.md §8): a message is first decoded on its own (:func:`shared.protocol.decode`;
any fault is ``bad_message``), and only a message that decodes is checked against its connection's
session (``bad_call``). ``bye`` is never answered when accepted; one from a connection without a
session is accepted and does nothing.
"""

from __future__ import annotations

import contextlib
import signal
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zmq
from zmq.utils.monitor import recv_monitor_message

from learner_proc import log as stderr_log
from learner_proc.checkpoint import Checkpointer
from learner_proc.learner import OnlineLearner
from shared import protocol as P
from shared.archs import arch_spec
from shared.weights import save_weights

MAX_STREAMS = 64
MAX_ERROR_CHARS = 1000  # an error reply never echoes a peer's huge value back in full
PROGRESS_EVERY = 1000  # frames of a stream between two progress lines in the log
# Connections whose session was released, remembered so that a message still arriving from one
# is dropped quietly (counted as late) instead of refused (routing ids are never reused).
MAX_GONE = 1024
# A connection that closed keeps its session until what it had queued is handled: until the
# socket has nothing to read, or until the other connections' messages went past it for this
# many rounds without one of its own (the ROUTER reads its connections in turn: fair queuing).
DRAIN_ROUNDS = 3
# Weights pushed to a stream that has sent nothing since (PROTOCOL.md §6). A stream's own frame
# causes at most one push before its ack (and a reset one), so only weights that other streams
# trained while this one is silent (stalled, SIGSTOPped) are held back beyond it: without a
# bound, every step queued a fresh message for it (~10 MB for AlexNet3, 59 MB for VGG16), up
# to SNDHWM (1000) of them. A client that comes back needs none of them: an async one applies
# the next push, a deterministic one asks get_weights for an ack's version it never received.
MAX_UNANSWERED_PUSHES = 4
LOG = Callable[[str], None]


def _is_bye(parts: list) -> bool:
    try:
        return isinstance(P.decode(parts), P.Bye)
    except Exception:  # a late message is dropped whatever it is
        return False


def _source_fd(part: zmq.Frame) -> int:
    """The file descriptor of the connection a message came in on (-1 when unknown: inproc,
    or a libzmq without the deprecated ``ZMQ_SRCFD``, where only bye, silence and unreachable
    sends end a session)."""
    try:
        return int(part.get(zmq.SRCFD))
    except (zmq.ZMQError, AttributeError, ValueError):
        return -1


@dataclass
class Session:
    """One connected stream as the learner sees it."""

    identity: bytes
    hello: P.Hello
    seq: str | None = None  # the sequence in progress, if any
    last_frame: int = 0
    last_seen: float = field(default_factory=time.monotonic)
    loss_mark: int = 0  # index into learner.losses where the current sequence began
    skip_mark: int = 0  # learner.skipped where the current sequence began
    fd: int | None = None  # the connection's file descriptor: its monitor events name it
    pushes: int = 0  # weights pushed since its last message (MAX_UNANSWERED_PUSHES)


@dataclass
class _Drain:
    """A session whose connection closed, while what it had queued is still being read."""

    passed: int = 0  # messages of other connections read since its last one
    others: set[bytes] = field(default_factory=set)  # the connections they came from


class LearnerServer:
    """Serves :class:`OnlineLearner` over one bound ROUTER socket.

    Parameters
    ----------
    learner : the model and its buffers
    endpoint : where to bind, e.g. ``tcp://127.0.0.1:5555`` or ``ipc:///tmp/delta.sock``
    once : exit when no stream is left and the last one to go said bye (how ``launch.py``
        runs it); a stream dropped for silence or a closed connection does not end it
    stream_timeout : seconds of silence after which a stream is dropped
    checkpointer : writes checkpoints as steps are taken and at each reset
        (:mod:`learner_proc.checkpoint`)
    save_weights : a folder: at each ``seq_end`` the weights go to ``<seq>.weights.npz`` with
        a digest sidecar (:func:`shared.weights.save_weights`), usable with ``--weights``
    trace : called with ``(stream, seq, frame, StepReport)`` after each observed frame (what
        ``--trace`` writes for plots); it sees, never changes
    curve : the learner's CURVE ``(public, secret)`` key pair: the socket is a CURVE server,
        and the context's ZAP handler (:func:`learner_proc.security.start_authenticator`)
        decides which clients get in
    """

    def __init__(self, learner: OnlineLearner, endpoint: str, *, once: bool = False,
                 stream_timeout: float = 600.0, log: LOG = stderr_log,
                 context: zmq.Context | None = None, checkpointer: Checkpointer | None = None,
                 save_weights: str | Path | None = None,
                 trace: Callable[..., None] | None = None,
                 curve: tuple[bytes, bytes] | None = None) -> None:
        self.learner = learner
        self.checkpointer = checkpointer
        self.save_weights = Path(save_weights) if save_weights else None
        self.trace = trace
        self.spec = arch_spec(learner.arch)
        self.once = once
        self.stream_timeout = stream_timeout
        self.log = log
        self.ctx = context or zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.ROUTER_MANDATORY, 1)  # unreachable peers raise, not vanish
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDHWM, 1000)
        self.sock.setsockopt(zmq.RCVHWM, 64)
        self.sock.setsockopt(zmq.MAXMSGSIZE, 1 << 30)
        if curve:
            self.sock.curve_server = True
            self.sock.curve_publickey, self.sock.curve_secretkey = curve
        self.sock.bind(endpoint)
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.sessions: dict[bytes, Session] = {}
        self.errors = 0
        self.dropped_sends = 0
        self.late_messages = 0  # from a connection whose session had ended: dropped
        self.after_close = 0  # read from a closed connection before its session ended: handled
        self.withheld_pushes = 0  # not sent to a stream silent for MAX_UNANSWERED_PUSHES
        self.write_failures: dict[str, int] = {}  # checkpoints, trace: failed writes (_write)
        # Most sessions, selective buffers of one stream, and triplets waiting for a batch seen.
        self.high_water = {"sessions": 0, "buffers": 0, "pending_triplets": 0}
        self._gone: OrderedDict[bytes, None] = OrderedDict()
        self._draining: dict[bytes, _Drain] = {}  # sessions whose connection closed
        self._stop = False
        # Whether the session that ended last ended by bye: only then does ``once`` exit. A
        # session released by its connection closing or by silence may be a tracker about to
        # reconnect (it closes its old connections first), and launch.py restarts no learner
        # that exited 0.
        self._bye_ended = False
        self._last_ended: bytes | None = None  # the connection of the session that ended last
        self._weights: tuple[int, P.Weights, list] | None = None

    # ---------------------------------------------------------------- loop

    def stop(self, *_: object) -> None:
        self._stop = True

    def serve(self) -> None:
        """Run until stopped (SIGTERM/SIGINT, or the last stream's bye with ``once``)."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            # Outside the main thread (tests run servers in threads) signals stay as they are.
            with contextlib.suppress(ValueError):
                signal.signal(sig, self.stop)
        self.log(f"serving {self.learner.arch} on {self.endpoint}")
        # A connection that closes (its tracker exited, was killed, or its connection broke)
        # ends its session once what it had queued is handled, not after the silence timeout:
        # see _peer_events.
        self._monitor = self.sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        poller = zmq.Poller()
        poller.register(self.sock, zmq.POLLIN)
        poller.register(self._monitor, zmq.POLLIN)
        next_expiry = time.monotonic() + 1.0
        while not self._stop:
            poller.poll(200)
            self._serve_one()
            # On a timer, not only when idle: a busy learner must still drop silent streams.
            if time.monotonic() >= next_expiry:
                self._expire_silent()
                next_expiry = time.monotonic() + 1.0
            if self.once and self._bye_ended and not self.sessions:
                break
        self.sock.disable_monitor()
        self._monitor.close(0)
        self.sock.close(0)
        self.log(f"stopped: version {self.learner.version}, {self.learner.batches} batches, "
                 f"{self.errors} refused messages, {self.dropped_sends} sends dropped, "
                 f"{self.late_messages} late messages dropped (after their session ended), "
                 f"{self.after_close} handled after their connection closed, "
                 f"{self.withheld_pushes} "
                 "weights pushes withheld from silent streams; high water: "
                 + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in self.high_water.items())
                 + "".join(f"; {n} failed writes of {what}"
                           for what, n in self.write_failures.items()))

    def _serve_one(self) -> None:
        """Take in connection events, then handle the next message queued, if any.

        A message a connection sent before it closed is still queued on the socket when its
        close event comes (libzmq passes a connection's messages on before its end), so a close
        only marks its session (:meth:`_closed`); the session ends by the bye among them, or
        once none of them is left (:meth:`_note_read`, :meth:`_release_drained`).
        """
        self._peer_events()
        if not self.sock.poll(0):
            self._release_drained()
            return
        parts = self.sock.recv_multipart(copy=False)
        # Again, now that the message is here: the events of its fd's earlier connection (its
        # close, this one's accept) came before it and may have come since the call above; read
        # later, they would be taken for this connection's once its fd is recorded.
        self._peer_events()
        identity, fd = parts[0].bytes, _source_fd(parts[0])
        self._note_read(identity)
        self.handle(identity, parts[1:])
        if identity in self.sessions and self.sessions[identity].fd is None:
            self.sessions[identity].fd = fd

    def _peer_events(self) -> None:
        """Mark the session of every connection that closed (:meth:`_closed`).

        libzmq's monitor names a connection by its file descriptor, which each message's
        ``SRCFD`` property also gives (recorded on the session's first message). A tracker
        that is killed or exits closes its connections at once, so its session and buffers go
        as soon as what it had queued is handled. A tracker that stalls, or whose host
        vanishes, keeps its connection open: the silence timeout (``stream_timeout``) releases
        it. ZMTP heartbeats on this socket would catch those too, but libzmq stops reading a
        connection whose queue is full (an async tracker ahead of a busy learner), so its
        heartbeats go unanswered and a healthy tracker would be cut off with its queued frames.
        """
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)
            fd = int(event["value"])
            for ident in [i for i, s in self.sessions.items()
                          if s.fd == fd and i not in self._draining]:
                # ACCEPTED on a session's fd: the fd was reused, so its connection closed too.
                self._closed(ident)

    def _closed(self, identity: bytes) -> None:
        """The connection of ``identity`` closed: its session ends once the messages it had
        queued are handled, in order with everyone else's."""
        s = self.sessions.get(identity)
        if s is None or identity in self._draining:
            return
        self._draining[identity] = _Drain()
        self.log(f"stream {s.hello.stream!r}: its connection closed (the tracker exited or its "
                 "connection broke); what it sent before is handled first")

    def _note_read(self, identity: bytes) -> None:
        """Count a message from ``identity`` for every closed connection's session.

        The ROUTER reads its connections in turn, so a closed connection with messages left is
        read within two rounds of the others: one that more than ``DRAIN_ROUNDS`` rounds went
        past has none left, and its session is released even while other streams keep the
        socket busy.
        """
        for ident, drain in list(self._draining.items()):
            if ident == identity:
                drain.passed, drain.others = 0, set()
                self.after_close += 1
                continue
            drain.passed += 1
            drain.others.add(identity)
            if drain.passed > DRAIN_ROUNDS * len(drain.others):
                self._release(ident)

    def _release_drained(self) -> None:
        """Nothing is queued on the socket: every closed connection's session ends."""
        for ident in list(self._draining):
            self._release(ident)

    def _release(self, identity: bytes) -> None:
        """End the session of a connection that closed; anything read from it later is dropped
        quietly as late (:meth:`handle`), not refused."""
        self._close(identity)
        self._forget(identity)

    def _forget(self, identity: bytes) -> None:
        self._gone[identity] = None
        while len(self._gone) > MAX_GONE:
            self._gone.popitem(last=False)

    def _expire_silent(self) -> None:
        now = time.monotonic()
        for ident, s in list(self.sessions.items()):
            if now - s.last_seen > self.stream_timeout:
                self.log(f"stream {s.hello.stream!r} silent for {self.stream_timeout:.0f}s: "
                         "dropped")
                self._close(ident)

    # ---------------------------------------------------------------- sending

    def send(self, identity: bytes, msg: P.Message | list) -> None:
        parts = msg if isinstance(msg, list) else P.encode(msg)
        try:
            self.sock.send_multipart([identity, *parts], copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped_sends += 1
        except zmq.ZMQError as exc:  # EHOSTUNREACH: the peer is gone
            if exc.errno != zmq.EHOSTUNREACH:
                raise
            self.dropped_sends += 1
            # Its connection closed before its close event was read: same as that event.
            self._closed(identity)

    def refuse(self, identity: bytes, code: str, message: str, about: str) -> None:
        self.errors += 1
        message = message if len(message) <= MAX_ERROR_CHARS else (
            message[:MAX_ERROR_CHARS] + " [truncated]")
        self.log(f"refused {about or 'message'}: {message}")
        self.send(identity, P.Error(code=code, message=message, about=about))

    def _current_weights(self, stream: str = "", seq: str = "", frame: int = 0,
                         ) -> tuple[P.Weights, list]:
        """The current weights, encoded once per version however many streams receive them;
        ``stream, seq, frame`` name what produced them when this is the first encoding."""
        if self._weights is None or self._weights[0] != self.learner.version:
            msg = P.weights_message(self.learner.arch, self.learner.version, self.learner.state(),
                                    stream=stream, seq=seq, frame=frame)
            self._weights = (self.learner.version, msg, P.encode(msg))
        return self._weights[1], self._weights[2]

    def weights_parts(self) -> list:
        return self._current_weights()[1]

    def weights_digest(self) -> str:
        return self._current_weights()[0].digest

    def publish(self, stream: str = "", seq: str = "", frame: int = 0) -> None:
        parts = self._current_weights(stream, seq, frame)[1]
        for ident, s in list(self.sessions.items()):
            if not s.hello.weights or ident in self._draining:  # closed: nobody to push to
                continue
            if s.pushes >= MAX_UNANSWERED_PUSHES:
                self.withheld_pushes += 1
                continue
            s.pushes += 1
            self.send(ident, parts)

    # ---------------------------------------------------------------- handling

    def handle(self, identity: bytes, parts: list) -> None:
        """Decode, validate and act on one message; never raises for a bad message."""
        if identity in self._gone:  # its session ended with its connection: truly late
            self.late_messages += 1
            if identity == self._last_ended and _is_bye(parts):
                # A bye read after its closed connection's session was released: the session
                # still ended by bye, so --once may exit.
                self._bye_ended = True
            return
        try:
            msg = P.decode(parts)
        except P.ProtocolError as exc:
            self.refuse(identity, "bad_message", str(exc), "")
            return
        except Exception as exc:  # a decoder bug must not take down every stream
            self.log(traceback.format_exc())
            self.refuse(identity, "bad_message", f"undecodable message ({type(exc).__name__})", "")
            return
        session = self.sessions.get(identity)
        if session is not None:
            session.last_seen, session.pushes = time.monotonic(), 0
        try:
            self._dispatch(identity, session, msg)
        except P.ProtocolError as exc:
            self.refuse(identity, "bad_call", str(exc), msg.TYPE)
        except Exception as exc:  # a bug must not take the learner down with every stream
            self.log(traceback.format_exc())
            self.refuse(identity, "internal", f"{type(exc).__name__}: {exc}", msg.TYPE)

    def _dispatch(self, identity: bytes, session: Session | None, msg: P.Message) -> None:
        if isinstance(msg, P.Hello):
            self._hello(identity, session, msg)
            return
        if session is None:
            if isinstance(msg, P.Bye):
                # Never said hello, or its session already ended (§9): nothing left to release.
                # bye is never answered, so this is not an error either.
                self.log(f"bye for {msg.stream!r} from a connection without a session: ignored")
                return
            raise P.ProtocolError(f"{msg.TYPE} before hello")
        if getattr(msg, "stream", session.hello.stream) != session.hello.stream:
            raise P.ProtocolError(f"{msg.TYPE}: stream {msg.stream!r} is not this connection's "
                                  f"stream {session.hello.stream!r}")
        if isinstance(msg, P.SeqStart):
            self._seq_start(identity, session, msg)
        elif isinstance(msg, P.Frame):
            self._frame(identity, session, msg)
        elif isinstance(msg, P.SeqEnd):
            self._seq_end(identity, session, msg)
        elif isinstance(msg, P.Describe):
            self._check_patches(msg.patches, msg.TYPE)
            self.send(identity, P.Descriptors(stream=session.hello.stream, request=msg.request,
                                              model_version=self.learner.version,
                                              descriptors=self.learner.describe(msg.patches)))
        elif isinstance(msg, P.GetWeights):
            self.send(identity, self.weights_parts())
        elif isinstance(msg, P.Bye):
            self._close(identity, bye=True)
        else:
            raise P.ProtocolError(f"{msg.TYPE} is sent by the learner, not to it")

    def _hello(self, identity: bytes, session: Session | None, msg: P.Hello) -> None:
        if session is not None:
            raise P.ProtocolError("hello: this connection already said hello")
        if msg.model != self.learner.arch:
            raise P.ProtocolError(f"hello: this learner serves {self.learner.arch!r}, "
                                  f"not {msg.model!r}")
        if msg.patch_size != self.spec.patch_size or msg.norm != self.spec.norm:
            raise P.ProtocolError(f"hello: {msg.model} takes {self.spec.patch_size}px patches "
                                  f"with {self.spec.norm!r} normalisation, not "
                                  f"{msg.patch_size}px {msg.norm!r}")
        for ident in [i for i in self._draining if self.sessions[i].hello.stream == msg.stream]:
            # Its tracker is back on a new connection (it closes the old one first): what the
            # old one still had queued is superseded, and dropped as late.
            self._release(ident)
        if any(s.hello.stream == msg.stream for s in self.sessions.values()):
            raise P.ProtocolError(f"hello: stream {msg.stream!r} is already connected")
        if len(self.sessions) >= MAX_STREAMS:
            raise P.ProtocolError(f"hello: already serving {MAX_STREAMS} streams")
        self.sessions[identity] = Session(identity, msg)
        self.send(identity, P.Welcome(
            stream=msg.stream, model=self.learner.arch, patch_size=self.spec.patch_size,
            norm=self.spec.norm, model_version=self.learner.version,
            digest=self.weights_digest(),
            batch_size=self.learner.config.batch_size,
            buffer_length=self.learner.config.buffer_length,
            descriptors=msg.descriptors))  # offered: taken (PROTOCOL.md §4 frame)
        self.log(f"stream {msg.stream!r} connected")

    def _seq_start(self, identity: bytes, s: Session, msg: P.SeqStart) -> None:
        if s.seq is not None:
            raise P.ProtocolError(f"seq_start: sequence {s.seq!r} has not ended")
        s.seq, s.last_frame = msg.seq, 0
        self.learner.start_sequence(s.hello.stream, msg.buffer_length)
        busy = [o.hello.stream for o in self.sessions.values() if o is not s and o.seq]
        if msg.reset and busy:
            # The model is shared: resetting it would wipe what the other streams are using.
            self.log(f"{s.hello.stream}/{msg.seq}: reset ignored, streams {busy} are mid-sequence")
        elif msg.reset:
            self.learner.reset()
            if self.checkpointer:  # else a crash before the next one resumes the old training
                self._write(self._checkpoint_what(), self.checkpointer.save, self.learner,
                            "reset")
            self.publish(s.hello.stream, msg.seq, 0)
        s.loss_mark, s.skip_mark = len(self.learner.losses), self.learner.skipped
        self.send(identity, P.Ack(stream=s.hello.stream, seq=msg.seq, frame=0,
                                  model_version=self.learner.version))

    def _check_patches(self, patches, about: str) -> None:
        if len(patches) and patches.shape[1] != self.spec.patch_size:
            raise P.ProtocolError(f"{about}: patches are {patches.shape[1]}px, "
                                  f"{self.learner.arch} takes {self.spec.patch_size}px")

    def _frame(self, identity: bytes, s: Session, msg: P.Frame) -> None:
        if s.seq is None or msg.seq != s.seq:
            raise P.ProtocolError(f"frame: sequence {msg.seq!r} was not started on this stream")
        if msg.frame <= s.last_frame:
            raise P.ProtocolError(f"frame: frame {msg.frame} does not follow frame {s.last_frame}")
        self._check_patches(msg.patches, "frame")
        if msg.descriptors is not None:
            if not s.hello.descriptors:
                raise P.ProtocolError("frame: descriptors from a stream whose hello did not "
                                      "offer them")
            if msg.descriptors.shape[1] != self.spec.dim:
                raise P.ProtocolError(f"frame: descriptors of {msg.descriptors.shape[1]} "
                                      f"dimensions, {self.learner.arch}'s have {self.spec.dim}")
        if s.hello.learn and msg.labels is not None:
            try:
                self.learner.label(s.hello.stream, msg.labels_frame, msg.labels)
            except ValueError as exc:
                raise P.ProtocolError(f"frame: labels of frame {msg.labels_frame}: "
                                      f"{exc}") from None
        s.last_frame = msg.frame
        if s.hello.learn:
            # The tracker's descriptors, where it sent them, spare describing the frame again.
            report = self.learner.observe(s.hello.stream, msg.frame, msg.patches,
                                          msg.descriptors)
            if report.skipped:
                self.log(f"{s.hello.stream}/{msg.seq} frame {msg.frame}: {report.skipped} "
                         f"step(s) skipped ({self.learner.last_skip}), the model kept as it "
                         f"was; {self.learner.skipped} skipped in all")
            if self.trace:
                self._write("the trace", self.trace, s.hello.stream, msg.seq, msg.frame, report)
            if report.trained:
                # Before the ack: a due checkpoint holds the version it names. Only every K-th
                # step is written, so a restart may resume up to K - 1 steps before the last
                # acked version (the tracker tells the weights by digest, PROTOCOL.md §6).
                if self.checkpointer:
                    self._write(self._checkpoint_what(), self.checkpointer.after_steps,
                                self.learner)
                self.publish(s.hello.stream, msg.seq, msg.frame)
        self._note_high_water(s, msg.frame)
        self.send(identity, P.Ack(stream=s.hello.stream, seq=msg.seq, frame=msg.frame,
                                  model_version=self.learner.version))

    def _seq_end(self, identity: bytes, s: Session, msg: P.SeqEnd) -> None:
        if s.seq is None or msg.seq != s.seq:
            raise P.ProtocolError(f"seq_end: sequence {msg.seq!r} was not started on this stream")
        st = self.learner.stream(s.hello.stream)
        losses = self.learner.losses[s.loss_mark:]
        if self.save_weights:
            self._save_weights(s, msg.seq)
        self.send(identity, P.SeqDone(stream=s.hello.stream, seq=msg.seq, frames=st.frames,
                                      triplets=st.triplets, batches=len(losses),
                                      model_version=self.learner.version, losses=losses,
                                      skipped=self.learner.skipped - s.skip_mark))
        labelled = f" ({st.labelled} of the tracker's identities)" if st.labelled else ""
        if st.buffer_length:
            labelled += f" from buffers of {self.learner.buffer_length(s.hello.stream)} patches"
        self.log(f"{s.hello.stream}/{msg.seq}: {st.frames} frames, {st.triplets} triplets"
                 f"{labelled}, "
                 f"{len(losses)} batches, {st.gaps} gaps, version {self.learner.version}; "
                 f"describe {1000 * st.describe_s / max(st.frames, 1):.1f} ms/frame, "
                 f"train {1000 * st.train_s / max(st.steps, 1):.0f} ms/step, "
                 f"{st.step_patches / max(st.steps, 1):.1f} patches/step "
                 f"({st.describe_s + st.train_s:.1f} s busy)")
        s.seq = None
        self.learner.start_sequence(s.hello.stream)

    def _save_weights(self, s: Session, seq: str) -> None:
        # A stream's name may hold anything; a file name only what is safe everywhere.
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in seq).lstrip(".")
        path = self.save_weights / f"{name or 'seq'}.weights.npz"
        try:
            digest = save_weights(path, self.learner.arch, self.learner.state(),
                                  version=self.learner.version, stream=s.hello.stream, seq=seq,
                                  batches=self.learner.batches)
        except OSError as exc:  # a full disk must not cost the stream its seq_done
            self.log(f"could not save weights to {path}: {exc}")
            return
        self.log(f"{s.hello.stream}/{seq}: weights of version {self.learner.version} saved to "
                 f"{path} (digest {digest[:16]})")

    def _checkpoint_what(self) -> str:
        return f"a checkpoint in {self.checkpointer.folder}"

    def _write(self, what: str, write: Callable[..., object], *args: object) -> None:
        """``write(*args)``, a write to disk after a step was taken; an OSError there (a full
        disk, EIO, a folder made read-only) must not turn this ack and every later one into an
        ``internal`` error: the first failure of ``what`` is logged, later ones are counted
        (in the log line at the end) and the stream goes on."""
        try:
            write(*args)
        except OSError as exc:
            failed = self.write_failures[what] = self.write_failures.get(what, 0) + 1
            if failed == 1:
                self.log(f"could not write {what}: {exc}; going on without it (later "
                         "failures are counted, not logged)")

    def _note_high_water(self, s: Session, frame: int) -> None:
        buffers = len(self.learner.stream(s.hello.stream).buffers)
        for key, value in (("sessions", len(self.sessions)), ("buffers", buffers),
                           ("pending_triplets", len(self.learner.pending))):
            self.high_water[key] = max(self.high_water[key], value)
        if frame % PROGRESS_EVERY == 0:
            self.log(f"{s.hello.stream}/{s.seq}: frame {frame}, version {self.learner.version}, "
                     f"{buffers} buffers, {len(self.learner.pending)} triplets pending, "
                     f"{len(self.sessions)} streams")

    def _close(self, identity: bytes, bye: bool = False) -> None:
        if self._draining.pop(identity, None) is not None and bye:
            self._forget(identity)  # its connection is closed: nothing may follow its bye
        s = self.sessions.pop(identity, None)
        if s is not None:
            self._bye_ended, self._last_ended = bye, identity
            self.learner.drop_stream(s.hello.stream)
            self.log(f"stream {s.hello.stream!r} closed")
