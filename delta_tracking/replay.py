"""Deterministic replay of a recording (see :mod:`tracker_proc.sinks.recording`).

``learner`` side: a fresh learner process is driven with the recorded tracker-to-learner
messages, one at a time, and every message it answers with must be byte-identical to the
recorded one (so every weight digest, acknowledged version and loss matches).

``tracker`` side: a fresh tracker process runs the recorded command against a stand-in learner
that answers with the recorded messages; every message the tracker sends must be byte-identical
to the recorded one, and its results files must have the recorded digests. This needs a
recording of a deterministic-mode run (in async mode the tracker's behaviour depends on timing).

``--what-if FLAGS``: the tracker side again, with tracker flags changed (another association
rule, say), its results kept in ``--out``. The learner's answers depend only on the messages it
receives, so while every message the changed tracker sends is still byte-identical to the
recorded one, the recorded answers are exactly what the learner would have sent, and the
results are exactly those of a live run with these flags, at the speed of a run without
learning. That holds for rules that decide association only, in a recording without the track
labels (``--no-hybrid-label-tracks``; the labels are the tracks, so almost any such rule changes
them) and without ``--hybrid-share-descriptors``; at the first message that differs the replay
stops, as a live run is then needed.

Exit status 0 only on an exact match; otherwise a report of the first divergence::

    delta-track --replay RUN.rec [--seq DIR ...]
    python -m delta_tracking.replay RUN.rec [--side learner|tracker|both] [--seq DIR ...]
    python -m delta_tracking.replay RUN.rec --what-if="--hybrid-gate-k 2" --out DIR

The replay starts the processes as subprocesses and imports neither of their packages.
"""

from __future__ import annotations

import argparse
import hashlib
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zmq

from delta_tracking.learner import child_env
from shared.protocol import part_bytes
from tracker_proc.sinks.recording import (
    Record,
    RecordingError,
    fingerprint,
    read_header,
    read_recording,
)

# Replies that close the answer to one request; weights pushed before an ack do not.
_CLOSES = {"hello": {"welcome"}, "seq_start": {"ack"}, "frame": {"ack"}, "seq_end": {"seq_done"},
           "get_weights": {"weights"}, "describe": {"descriptors"}, "bye": set()}


class Divergence(Exception):
    """The replay did not reproduce the recording; the message says where, ``fields`` which
    header fields of the first differing message differ (empty: not known)."""

    def __init__(self, message: str, fields: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.fields = fields


class TrackerExited(Divergence):
    """The replayed tracker exited before it had sent what the recording holds, or failed."""


def message_type(parts: list[bytes]) -> str:
    try:
        head = msgpack.unpackb(parts[0], raw=False)
        return str(head.get("type", "?"))
    except Exception:
        return "?"


def _header(parts: list[bytes]) -> dict:
    try:
        head = msgpack.unpackb(parts[0], raw=False)
    except Exception:
        return {"undecodable header": parts[0][:32].hex() if parts else ""}
    if isinstance(head, dict) and head.get("type") == "weights":
        head.pop("tensors", None)
    return head if isinstance(head, dict) else {"header": repr(head)[:80]}


def group_replies(requests: list[Record], replies: list[Record]) -> list[list[Record]]:
    """Split the learner's messages into the answer to each request, in order.

    The learner answers requests one at a time and ZeroMQ keeps one pipe's order, so the replies
    to request ``k`` are the run of messages up to the one that closes it (an ``error`` closes
    any request).
    """
    groups: list[list[Record]] = []
    i = 0
    for req in requests:
        closes = _CLOSES.get(message_type(req.parts), set()) | {"error"}
        group: list[Record] = []
        if message_type(req.parts) != "bye":
            while i < len(replies):
                group.append(replies[i])
                i += 1
                if message_type(group[-1].parts) in closes:
                    break
        groups.append(group)
    if i != len(replies):
        raise RecordingError(f"{len(replies) - i} learner messages answer no recorded request")
    return groups


def _where(rec: Record) -> str:
    return (f"record {rec.index} ({rec.direction}, sequence {rec.seq!r}, frame {rec.frame}, "
            f"model version {rec.model_version}, {message_type(rec.parts)})")


def _differs(what: str, rec: Record, got: list | None) -> Divergence:
    if got is None:
        return Divergence(f"first divergence at {_where(rec)}: {what} sent nothing "
                          f"(recorded {_header(rec.parts)})")
    got_b = [part_bytes(p) for p in got]
    want, have = _header(rec.parts), _header(got_b)
    diff = {k: (want.get(k), have.get(k)) for k in sorted(set(want) | set(have))
            if want.get(k) != have.get(k)}
    detail = (", ".join(f"{k}: recorded {a!r}, replayed {b!r}" for k, (a, b) in diff.items())
              or "headers equal, buffers differ")
    return Divergence(f"first divergence at {_where(rec)}: {detail}", tuple(diff))


def _replace(argv: list[str], flag: str, values: list[str] | None) -> list[str]:
    """``argv`` with ``flag`` and its values removed, then re-added with ``values``."""
    out, skip = [], False
    for a in argv:
        if a == flag:
            skip = True
            continue
        if skip and not a.startswith("--"):
            continue
        skip = False
        out.append(a)
    return out + ([flag, *values] if values is not None else [])


def _load(path: str) -> tuple[dict, list[Record], list[Record], list[Record]]:
    header, records = read_recording(path)
    recs = list(records)
    return (header, [r for r in recs if r.direction == "t2l"],
            [r for r in recs if r.direction == "l2t"], [r for r in recs if r.direction == "result"])


def replay_learner(path: str, timeout: float = 600.0, log=print) -> int:
    """Re-drive a fresh learner; returns the number of learner messages checked."""
    header, requests, replies, _ = _load(path)
    groups = group_replies(requests, replies)
    argv = header.get("meta", {}).get("learner")
    if not argv:
        raise RecordingError(f"{path}: the recording does not say how its learner was started")
    ctx = zmq.Context()
    with tempfile.TemporaryDirectory(prefix="delta-replay-") as tmp:
        endpoint = f"ipc://{tmp}/learner.sock"
        proc = subprocess.Popen([sys.executable, "-m", "learner_proc",
                                 *_replace(argv, "--endpoint", [endpoint])], env=child_env())
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(endpoint)
        checked = 0
        try:
            for req, group in zip(requests, groups, strict=True):
                sock.send_multipart(req.parts)
                for want in group:
                    if not sock.poll(int(timeout * 1000)):
                        raise _differs("the learner", want, None)
                    got = sock.recv_multipart(copy=False)
                    if fingerprint(got) != want.fingerprint():
                        raise _differs("the learner", want, got)
                    checked += 1
            if sock.poll(1000):
                extra = [bytes(p) for p in sock.recv_multipart()]
                raise Divergence(f"the learner sent a message the recording does not have: "
                                 f"{_header(extra)}")
        finally:
            sock.close()
            ctx.term()
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    log(f"learner replay: {len(requests)} requests, {checked} answers byte-identical, "
        f"{sum(message_type(r.parts) == 'weights' for r in replies)} weight digests reproduced")
    return checked


def _poll_while_alive(sock: zmq.Socket, proc: subprocess.Popen, timeout: float) -> bool:
    """Whether a message came within ``timeout`` seconds; gives up as soon as ``proc`` has
    exited with nothing left to read (a tracker refusing its flags exits at once)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sock.poll(200):
            return True
        if proc.poll() is not None:
            return bool(sock.poll(200))
    return False


def replay_tracker(path: str, seq_dirs: list[str] | None = None, timeout: float = 600.0,
                   log=print, flags: list[str] | None = None, out: str | None = None) -> int:
    """Re-run the tracker against the recorded learner; returns messages checked.

    With ``flags`` (the what-if replay, module doc), they are added to the recorded tracker
    command and its results go to ``out``, not compared with the recorded ones; the messages
    the tracker sends still must be byte-identical."""
    header, requests, replies, results = _load(path)
    groups = group_replies(requests, replies)
    argv = header.get("meta", {}).get("tracker")
    if not argv:
        raise RecordingError(f"{path}: the recording does not say how its tracker was started")
    if "async" in argv:
        raise RecordingError(f"{path}: a tracker replay needs a deterministic-mode recording")
    ctx = zmq.Context()
    with tempfile.TemporaryDirectory(prefix="delta-replay-") as tmp:
        endpoint = f"ipc://{tmp}/learner.sock"
        out_dir = Path(out) if out else Path(tmp) / "out"
        cmd = _replace(_replace(_replace(argv, "--endpoint", [endpoint]),
                                "--out", [str(out_dir)]), "--record", None)
        cmd = _replace(cmd, "--record-meta", None)
        if seq_dirs:
            cmd = _replace(cmd, "--seq", seq_dirs)
        # Appended: argparse takes the last value of a flag given twice.
        cmd += flags or []
        sock = ctx.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.bind(endpoint)
        proc = subprocess.Popen([sys.executable, "-m", "tracker_proc", *cmd], env=child_env())
        checked = 0
        try:
            for want, group in zip(requests, groups, strict=True):
                if not _poll_while_alive(sock, proc, timeout):
                    if proc.poll() is not None:
                        raise TrackerExited(f"the replayed tracker exited with status "
                                            f"{proc.returncode} before {_where(want)}")
                    raise _differs("the tracker", want, None)
                ident, *got = sock.recv_multipart(copy=False)
                if fingerprint(got) != want.fingerprint():
                    raise _differs("the tracker", want, got)
                checked += 1
                for rep in group:
                    sock.send_multipart([ident.bytes, *rep.parts])
            rc = proc.wait(timeout)
            if rc != 0:
                raise TrackerExited(f"the replayed tracker exited with status {rc}")
        finally:
            if proc.poll() is None:
                proc.kill()
            sock.close()
            ctx.term()
        if flags is not None:
            log(f"what-if replay: {checked} tracker messages byte-identical, so the results in "
                f"{out_dir} are exactly a live run's with {' '.join(flags)}")
            return checked
        for rec in results:
            name = out_dir / f"{rec.seq}.txt"
            digest = hashlib.sha256(name.read_bytes()).hexdigest() if name.exists() else "missing"
            if digest != rec.parts[0].decode():
                raise Divergence(f"results of {rec.seq!r} differ: recorded sha256 "
                                 f"{rec.parts[0].decode()}, replayed {digest}")
    log(f"tracker replay: {checked} tracker messages byte-identical, "
        f"{len(results)} results files identical")
    return checked


def platform_note(header: dict) -> str | None:
    """Why an exact replay is not to be expected here, or None when it is.

    A recording replays bit for bit only on the float platform that made it: other float
    kernels move weights, losses and descriptors in their last bits (docs/PROTOCOL.md §12).
    """
    recorded = header.get("meta", {}).get("platform")
    if not isinstance(recorded, dict):
        return "the recording does not name the float platform that made it"
    import torch

    from shared.runtime import float_platform

    on_gpu = recorded.get("device", "cpu") != "cpu" and torch.cuda.is_available()
    here = float_platform("cuda" if on_gpu else "cpu")
    diff = [f"{k} {recorded.get(k)!r}, here {here.get(k)!r}" for k in sorted(here)
            if recorded.get(k) != here.get(k)]
    if not diff:
        return None
    return ("recorded on another float platform (" + "; ".join(diff) + "): float payloads "
            "are not expected to replay bit for bit")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m delta_tracking.replay",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("recording")
    p.add_argument("--side", default="both", choices=["learner", "tracker", "both"])
    p.add_argument("--seq", nargs="+", help="where the recorded sequences are now, if moved")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="seconds to wait for any one message")
    p.add_argument("--what-if", metavar="FLAGS",
                   help="tracker side only, with these tracker flags added (one string: "
                        "--what-if='--hybrid-gate-k 2'): "
                        "exactly a live run's results with them, while the tracker's messages "
                        "stay byte-identical (module doc); needs --out")
    p.add_argument("--out", metavar="DIR", help="where the --what-if run's results go")
    args = p.parse_args(argv)
    what_if = args.what_if is not None
    if what_if and not args.out:
        p.error("--what-if needs --out DIR")
    note = None
    try:
        note = platform_note(read_header(args.recording))
        if note:
            print(f"replay: note: {note}", file=sys.stderr)
        if what_if:
            replay_tracker(args.recording, args.seq, args.timeout,
                           flags=shlex.split(args.what_if), out=args.out)
            return 0
        if args.side in ("learner", "both"):
            replay_learner(args.recording, args.timeout)
        if args.side in ("tracker", "both"):
            replay_tracker(args.recording, args.seq, args.timeout)
    except (Divergence, RecordingError) as exc:
        # A what-if's divergence is no error of the recording: those flags need a live run.
        hint = ("; the learner could have answered otherwise from there, so these flags need a "
                "live run" if what_if and isinstance(exc, Divergence)
                and not isinstance(exc, TrackerExited) else "")
        if hint and "labels" in exc.fields:
            hint += ("; the learner is told the tracks (labels), so rules of association "
                     "are screened on a run recorded with --no-hybrid-label-tracks, replayed "
                     "without them")
        print(f"{'what-if ' if what_if else ''}replay FAILED: {exc}{hint}"
              + (f" ({note})" if note else ""), file=sys.stderr)
        return 1
    print("replay OK: exact match")
    return 0


if __name__ == "__main__":
    sys.exit(main())
