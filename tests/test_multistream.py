"""One learner, several streams: two real trackers at once, silent streams, names freed by bye.

The learner is a real ``python -m learner_proc`` subprocess. Its model is shared by every
stream: triplets from all streams fill one batch, and every new version is pushed to every
stream. What two concurrent deterministic trackers are guaranteed to see is therefore:

* the same digest for the same version (one model);
* the weights of every version published while both were connected (one push per stream);
* the learner's final version in the ``seq_done`` of whichever stream ended last.

Which versions each tracker *applies* is not shared: each applies the version its own acks
name, ``lag`` frames late, so the two swap lists sample the one version sequence at different
points and need not intersect. And only the first ``seq_start`` resets the shared model: the
second stream's reset arrives while the first is mid-sequence and is ignored (the learner logs
it), so that stream is not thrown back to the pretrained weights.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zmq

from shared import protocol as P
from shared.archs import arch_spec
from shared.digest import state_digest
from shared.weights import load_pretrained
from tools.synth import make_sequence
from tracker_proc.sinks.recording import read_recording

ROOT = Path(__file__).resolve().parent.parent
SPEC = arch_spec("alexnet3")
FRAMES = 36
# A clean detector, so that 36 frames of 5 objects fill buffers of 19 and train a few batches.
SEQS = {"cam-a": dict(name="SYN-A", seed=0), "cam-b": dict(name="SYN-B", seed=1)}
REPLY_MS = 60_000  # covers the learner's start (torch import, weights, model)


def env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


@pytest.fixture
def short_dir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="dms-"))  # ipc paths are limited to ~100 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


def start_learner(endpoint: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--threads", "1",
         *extra], cwd=ROOT, env=env(), stdout=subprocess.DEVNULL, stderr=log.open("w"))


def stop(proc: subprocess.Popen, timeout: float = 20) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


@pytest.fixture(scope="module")
def pretrained_digest() -> str:
    return state_digest(load_pretrained("alexnet3", log=lambda _m: None))


# ------------------------------------------------------------------------------- two trackers


@pytest.mark.slow
def test_two_trackers_share_one_learner(short_dir, pretrained_digest):
    data = short_dir / "data"
    for spec in SEQS.values():
        make_sequence(data, num_frames=FRAMES, num_objects=5, det_miss_rate=0.0,
                      false_positive_rate=0.0, **spec)
    endpoint = f"ipc://{short_dir}/learner.sock"
    learner_log = short_dir / "learner.log"
    learner = start_learner(endpoint, learner_log, "--once")
    trackers = {}
    try:
        for stream, spec in SEQS.items():
            out = short_dir / stream
            cmd = [sys.executable, "-m", "tracker_proc", "--seq", str(data / spec["name"]),
                   "--out", str(out), "--endpoint", endpoint, "--stream", stream,
                   "--mode", "deterministic", "--threads", "1",
                   # swaps at once: staged 8 frames, the 36 frames' weights may come too late
                   "--hybrid-swap-spread", "0",
                   "--record", str(short_dir / f"{stream}.rec")]
            trackers[stream] = subprocess.Popen(cmd, cwd=ROOT, env=env(),
                                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                text=True)
        outputs = {s: p.communicate(timeout=400) for s, p in trackers.items()}
        learner_rc = learner.wait(60)  # --once: exits when the last stream said bye
    finally:
        for p in [*trackers.values(), learner]:
            if p.poll() is None:
                p.kill()
                p.wait()
    log = learner_log.read_text()
    for stream, p in trackers.items():
        assert p.returncode == 0, f"{stream}: exit {p.returncode}\n{outputs[stream][1][-3000:]}"
    assert learner_rc == 0, log[-3000:]

    runs = {}
    for stream, spec in SEQS.items():
        out = short_dir / stream
        results = out / f"{spec['name']}.txt"
        assert results.is_file() and results.stat().st_size > 0, stream
        runs[stream] = json.loads((out / f"{spec['name']}.run.json").read_text())
        assert runs[stream]["frames"] == FRAMES and runs[stream]["tracks"] >= 1
    final_version, final_batches = map(int, re.search(
        r"stopped: version (\d+), (\d+) batches, 0 refused", log).groups())
    assert final_batches >= 2, log[-2000:]

    # Exactly one reset: the second seq_start found the other stream mid-sequence.
    assert log.count("reset ignored") == 1, log[-3000:]
    assert final_version == final_batches + 1

    by_version: dict[int, str] = {}
    for stream, run in runs.items():
        done = run["learner"]
        assert done is not None, f"{stream}: no seq_done"
        assert (done["stream"], done["frames"]) == (stream, FRAMES)
        assert done["triplets"] >= 1 and done["batches"] >= 1, done
        assert done["model_version"] <= final_version
        trained = [s for s in run["swaps"] if s["digest"] != pretrained_digest]
        assert trained, f"{stream} never applied trained weights: {run['swaps']}"
        versions = [s["version"] for s in run["swaps"]]
        assert versions == sorted(versions) and max(versions) <= final_version
        for s in run["swaps"]:
            # one model: a version means the same weights whichever stream applied it
            assert by_version.setdefault(s["version"], s["digest"]) == s["digest"], s
    # The stream that ended last saw the learner's final version.
    assert max(r["learner"]["model_version"] for r in runs.values()) == final_version

    # Both were pushed the same trained weights (every version is pushed to every stream).
    pushed = {}
    for stream in SEQS:
        _, records = read_recording(short_dir / f"{stream}.rec")
        got = set()
        for rec in records:
            msg = P.decode(rec.parts) if rec.direction == "l2t" else None
            if isinstance(msg, P.Weights):  # decode has checked the digest
                got.add((msg.version, msg.digest))
        pushed[stream] = {vd for vd in got if vd[1] != pretrained_digest}
        applied = {(s["version"], s["digest"]) for s in runs[stream]["swaps"]}
        # what a tracker applied it had received (pushed, or fetched with get_weights)
        assert {vd for vd in applied if vd[1] != pretrained_digest} <= pushed[stream], stream
    shared = pushed["cam-a"] & pushed["cam-b"]
    assert shared, f"no trained weights reached both streams: {pushed}"
    common_swaps = ({s["digest"] for s in runs["cam-a"]["swaps"]}
                    & {s["digest"] for s in runs["cam-b"]["swaps"]})
    print(f"\n[multistream] version {final_version}, {final_batches} batches; "
          f"{len(shared)} trained versions pushed to both, {len(common_swaps)} applied by both")


# ------------------------------------------------------------------------- async stream ends

ASYNC_FRAMES = 120
ASYNC_SEQS = {"cam-0": dict(name="ASYNC-0", seed=2), "cam-1": dict(name="ASYNC-1", seed=3)}


def start_async_trackers(short_dir: Path, endpoint: str, frames: dict[str, int],
                         ) -> dict[str, subprocess.Popen]:
    """One async hybrid tracker per stream of ``ASYNC_SEQS``, started together, on a clean
    sequence of ``frames[stream]`` frames; stderr goes to ``<stream>.err``."""
    data = short_dir / "data"
    for stream, spec in ASYNC_SEQS.items():
        make_sequence(data, num_frames=frames[stream], num_objects=3, det_miss_rate=0.0,
                      false_positive_rate=0.0, **spec)
    return {stream: subprocess.Popen(
        [sys.executable, "-m", "tracker_proc", "--seq", str(data / spec["name"]), "--out",
         str(short_dir / stream), "--endpoint", endpoint, "--stream", stream,
         "--tracker", "hybrid", "--mode", "async", "--max-frames", str(frames[stream]),
         "--threads", "1"], cwd=ROOT, env=env(), stdout=subprocess.DEVNULL,
        stderr=(short_dir / f"{stream}.err").open("w")) for stream, spec in ASYNC_SEQS.items()}


def kill_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def late_messages(log: str) -> int:
    return int(re.search(r"stopped: .*?, (\d+) late messages dropped", log).group(1))


def check_summary(short_dir: Path, stream: str, log: str) -> dict:
    """The stream's run.json holds the learner's seq_done, which counts every frame the
    tracker sent, and the learner logged the sequence's line."""
    name = ASYNC_SEQS[stream]["name"]
    run = json.loads((short_dir / stream / f"{name}.run.json").read_text())
    done = run["learner"]
    assert done is not None, f"{stream}: no seq_done in run.json"
    assert (done["stream"], done["seq"]) == (stream, name)
    assert run["sent"] >= 1 and done["frames"] == run["sent"], (run["sent"], done)
    assert f"{stream}/{name}: {done['frames']} frames, " in log, log[-3000:]
    return run


@pytest.mark.slow
def test_two_async_streams_end_with_every_message_handled(short_dir):
    """Two async trackers started together on one learner: what each had queued when its
    sequence ended, its seq_end and its bye included, is handled before its session ends."""
    endpoint = f"ipc://{short_dir}/learner.sock"
    learner_log = short_dir / "learner.log"
    learner = start_learner(endpoint, learner_log, "--once")
    trackers = start_async_trackers(short_dir, endpoint, dict.fromkeys(ASYNC_SEQS, ASYNC_FRAMES))
    try:
        codes = {s: p.wait(600) for s, p in trackers.items()}
        learner_rc = learner.wait(120)  # --once: the last session ended by its bye
    finally:
        kill_all([*trackers.values(), learner])
    log = learner_log.read_text()
    for stream, rc in codes.items():
        assert rc == 0, f"{stream}: exit {rc}\n{(short_dir / f'{stream}.err').read_text()[-3000:]}"
    assert learner_rc == 0, log[-3000:]
    assert late_messages(log) == 0, log[-3000:]
    for stream in ASYNC_SEQS:
        check_summary(short_dir, stream, log)
        assert f"stream {stream!r} closed" in log


@pytest.mark.slow
def test_a_killed_async_stream_is_released_and_the_other_unaffected(short_dir):
    """The same, with cam-1's tracker SIGKILLed mid-sequence (its sequence is longer, so that
    it surely is): its session is released, cam-0 ends as if alone."""
    endpoint = f"ipc://{short_dir}/learner.sock"
    learner_log, trace = short_dir / "learner.log", short_dir / "trace.jsonl"
    learner = start_learner(endpoint, learner_log, "--trace", str(trace))
    trackers = start_async_trackers(short_dir, endpoint, {"cam-0": ASYNC_FRAMES, "cam-1": 400})

    def observed(stream: str) -> int:
        text = trace.read_text() if trace.exists() else ""
        return sum(json.loads(line)["stream"] == stream for line in text.splitlines()
                   if line.endswith("}"))

    try:
        deadline = time.monotonic() + 300
        while observed("cam-1") < 10:  # the learner has seen some of its frames
            assert time.monotonic() < deadline and trackers["cam-1"].poll() is None, \
                learner_log.read_text()[-3000:]
            time.sleep(0.2)
        trackers["cam-1"].send_signal(signal.SIGKILL)
        trackers["cam-1"].wait(10)
        rc = trackers["cam-0"].wait(600)
        deadline = time.monotonic() + 60
        while "stream 'cam-1' closed" not in learner_log.read_text():
            assert time.monotonic() < deadline, learner_log.read_text()[-3000:]
            time.sleep(0.2)
        learner_rc = stop(learner)
    finally:
        kill_all([*trackers.values(), learner])
    log = learner_log.read_text()
    assert rc == 0, (short_dir / "cam-0.err").read_text()[-3000:]
    assert learner_rc == 0, log[-3000:]
    check_summary(short_dir, "cam-0", log)
    assert "stream 'cam-1': its connection closed" in log
    # killed before its seq_end: no sequence line (other lines may name it, e.g. a reset ignored)
    assert not re.search(rf"cam-1/{ASYNC_SEQS['cam-1']['name']}: \d+ frames, ", log), log[-3000:]
    assert late_messages(log) == 0, log[-3000:]


# ------------------------------------------------------------------------------- stream cleanup


class Client:
    """A bare DEALER speaking the protocol, for the cleanup tests."""

    def __init__(self, ctx: zmq.Context, endpoint: str) -> None:
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def ask(self, msg: P.Message, timeout_ms: int = 10_000) -> P.Message:
        self.sock.send_multipart(P.encode(msg))
        assert self.sock.poll(timeout_ms, zmq.POLLIN), f"no answer to {msg.TYPE}"
        return P.decode(self.sock.recv_multipart())

    def hello(self, stream: str, timeout_ms: int = 10_000) -> P.Message:
        return self.ask(P.Hello(stream=stream, model="alexnet3", patch_size=SPEC.patch_size,
                                norm=SPEC.norm, weights=False), timeout_ms)

    def has_session(self, stream: str) -> bool:
        """A probe that is refused either way, telling whether this connection has a session
        (and, when it has, a sign of life for it)."""
        reply = self.ask(P.SeqEnd(stream=stream, seq="probe", frames=0))
        assert isinstance(reply, P.Error) and reply.code == "bad_call", reply
        return "before hello" not in reply.message


@pytest.fixture
def zctx() -> Iterator[zmq.Context]:
    ctx = zmq.Context()
    yield ctx
    ctx.destroy(linger=0)


def test_silent_stream_is_dropped_and_bye_frees_the_name(short_dir, zctx):
    endpoint = f"ipc://{short_dir}/learner.sock"
    log = short_dir / "learner.log"
    learner = start_learner(endpoint, log, "--stream-timeout", "1")
    try:
        quiet, busy = Client(zctx, endpoint), Client(zctx, endpoint)
        assert isinstance(quiet.hello("cam-a", REPLY_MS), P.Welcome)
        assert isinstance(busy.hello("cam-b"), P.Welcome)
        rival = Client(zctx, endpoint)
        taken = rival.hello("cam-a")
        assert isinstance(taken, P.Error) and "already connected" in taken.message

        # cam-a goes silent while cam-b keeps talking: the learner is never idle, yet cam-a
        # must be dropped after its timeout, and cam-b, which spoke all along, must not be.
        deadline = time.monotonic() + 3.5
        while time.monotonic() < deadline:
            assert busy.has_session("cam-b")
            time.sleep(0.05)
        welcome = rival.hello("cam-a")
        assert isinstance(welcome, P.Welcome), welcome  # the silent stream's name is free
        assert not quiet.has_session("cam-a")  # and its connection must hello again
        assert busy.has_session("cam-b")

        # A stream that says bye frees its name at once for a new connection.
        other = Client(zctx, endpoint)
        taken = other.hello("cam-b")
        assert isinstance(taken, P.Error) and "already connected" in taken.message
        busy.sock.send_multipart(P.encode(P.Bye(stream="cam-b")))
        assert not busy.has_session("cam-b")  # bye was handled (one connection is in order)
        assert isinstance(other.hello("cam-b"), P.Welcome)
        assert other.has_session("cam-b")
    finally:
        rc = stop(learner)
    text = log.read_text()
    assert rc == 0, text[-2000:]
    assert "stream 'cam-a' silent for 1s: dropped" in text
    assert "stream 'cam-b' silent" not in text
    assert "stream 'cam-b' closed" in text


def test_once_learner_outlives_a_stream_that_timed_out_and_exits_on_bye(short_dir, zctx):
    endpoint = f"ipc://{short_dir}/learner.sock"
    log = short_dir / "learner.log"
    learner = start_learner(endpoint, log, "--once", "--stream-timeout", "1")
    try:
        client = Client(zctx, endpoint)
        assert isinstance(client.hello("cam-a", REPLY_MS), P.Welcome)
        # Silent past the timeout (a stalled tracker): dropped, but the learner stays, for the
        # tracker may come back (launch.py restarts no learner that exited 0).
        deadline = time.monotonic() + 15
        while "silent for 1s: dropped" not in log.read_text():
            assert learner.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        time.sleep(1.5)
        assert learner.poll() is None, log.read_text()[-2000:]
        assert isinstance(client.hello("cam-a"), P.Welcome)  # back: served again
        client.sock.send_multipart(P.encode(P.Bye(stream="cam-a")))
        rc = learner.wait(15)
    finally:
        if learner.poll() is None:
            learner.kill()
            learner.wait()
    text = log.read_text()
    assert rc == 0, text[-2000:]
    assert "stream 'cam-a' silent for 1s: dropped" in text and "stopped:" in text
