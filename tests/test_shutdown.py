"""Ctrl-C and SIGTERM on launch.py: both processes stop, the sequence in progress is kept in
``SEQ.partial.txt``, no process or socket file is left behind; a second Ctrl-C stops at once.

launch.py runs in a session of its own (as a shell runs a job), with ``TMPDIR`` pointing at a
folder of the test's, so that its private socket folder can be watched.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.synth import make_sequence

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 400  # far more than the test lets it track


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("data"), name="STOP", num_frames=FRAMES,
                         num_objects=3, width=320, height=240, seed=4, det_miss_rate=0.0,
                         false_positive_rate=0.0)


def children(pid: int) -> list[int]:
    return [int(c) for task in Path(f"/proc/{pid}/task").iterdir()
            for c in (task / "children").read_text().split()]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie has exited; it only waits for its parent to read its status.
    return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"


def start(seq_dir: Path, tmp_path: Path) -> tuple[subprocess.Popen, Path, Path]:
    tmp, log = tmp_path / "tmp", tmp_path / "log.txt"
    tmp.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmp), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "launch.py"), "--seq", str(seq_dir), "--out",
         str(tmp_path / "out"), "--threads", "1", "--precision", "fp32"],
        env=env, stdout=subprocess.DEVNULL, stderr=log.open("w"), start_new_session=True)
    deadline = time.monotonic() + 180
    while "connected" not in log.read_text():  # the learner greeted the tracker
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)
    return proc, tmp, log


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_both_and_keeps_what_was_tracked(sig, seq_dir, tmp_path):
    proc, tmp, log = start(seq_dir, tmp_path)
    kids = children(proc.pid)
    assert len(kids) == 2 and list(tmp.glob("delta-*/learner.sock"))
    time.sleep(10)  # some frames tracked: tracks of 12 patches need 12 frames
    proc.send_signal(sig)
    assert proc.wait(60) == 128 + sig
    text = log.read_text()
    assert not [k for k in kids if alive(k)]  # no orphan
    assert not list(tmp.glob("delta-*")) and not list(tmp.rglob("*.sock"))  # no socket left
    partial = tmp_path / "out" / "STOP.partial.txt"
    stopped = int(text.split("STOP: interrupted after frame ")[1].split(";")[0])
    assert 0 < stopped < FRAMES and partial.exists(), text
    rows = partial.read_text().splitlines()
    assert all(int(r.split(",")[0]) <= stopped for r in rows)
    assert bool(rows) == (stopped >= 12)
    assert not (tmp_path / "out" / "STOP.txt").exists()


def test_a_second_ctrl_c_stops_at_once(seq_dir, tmp_path):
    proc, tmp, _ = start(seq_dir, tmp_path)
    kids = children(proc.pid)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.2)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(10) == 130
    assert time.monotonic() - t0 < 5
    time.sleep(0.5)  # the killed children, reparented, are reaped
    assert not [k for k in kids if alive(k)]
    assert not list(tmp.glob("delta-*")) and not list(tmp.rglob("*.sock"))


def test_a_tracker_stopped_while_waiting_for_seq_done_keeps_its_results(tmp_path):
    """A learner that never answers seq_end: the tracker, stopped (SIGTERM) during that wait,
    has already written the sequence's results."""
    import threading

    import numpy as np
    import zmq

    from shared import protocol as P
    from shared.weights import expected_shapes, save_npz

    seq = make_sequence(tmp_path / "data", name="WAIT", num_frames=20, num_objects=3,
                        width=160, height=120, seed=4, det_miss_rate=0.0,
                        false_positive_rate=0.0)
    rng = np.random.default_rng(0)
    weights = tmp_path / "w.npz"
    save_npz(weights, {k: (0.05 * rng.standard_normal(s)).astype(np.float32)
                       for k, s in expected_shapes("alexnet3").items()})
    ctx = zmq.Context()
    endpoint = f"ipc://{tmp_path}/l.sock"
    router = ctx.socket(zmq.ROUTER)
    router.bind(endpoint)
    ended = threading.Event()

    def learner() -> None:  # welcome, acks of the pretrained version, no seq_done
        while router.poll(120_000):
            ident, *parts = router.recv_multipart()
            msg = P.decode(parts)
            if isinstance(msg, P.Hello):
                reply = P.Welcome(stream=msg.stream, model=msg.model, patch_size=msg.patch_size,
                                  norm=msg.norm, model_version=0, digest="", batch_size=20,
                                  buffer_length=19)
            elif isinstance(msg, (P.SeqStart, P.Frame)):
                reply = P.Ack(stream=msg.stream, seq=msg.seq,
                              frame=getattr(msg, "frame", 0), model_version=0)
            else:  # seq_end: never answered
                ended.set()
                return
            router.send_multipart([ident, *P.encode(reply)])

    thread = threading.Thread(target=learner, daemon=True)
    thread.start()
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq), "--out", str(out),
         "--endpoint", endpoint, "--weights", str(weights), "--threads", "1",
         "--precision", "fp32", "--device", "cpu", "--learner-timeout", "120",
         "--hybrid-report-min-s", "0"],  # 20 frames at 30 frames/s: every track is shorter
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True)
    try:
        assert ended.wait(180), "the tracker never ended its sequence"
        time.sleep(0.5)  # inside the wait for seq_done
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    rows = (out / "WAIT.txt").read_text().splitlines()
    assert rows and max(int(r.split(",")[0]) for r in rows) <= 20
    assert not (out / "WAIT.partial.txt").exists()
    assert json.loads((out / "WAIT.run.json").read_text())["frames"] == 20
    assert "stopped while waiting for the learner's summary" in err
    thread.join(5)
    router.close(0)
    ctx.term()


# ------------------------------------------------------------ unit level: which child is told


class FakeChild:
    """Stands in for a child :class:`subprocess.Popen`: records the signals it is sent."""

    def __init__(self, cmd: list[str], **_: object) -> None:
        self.name, self.signals = cmd[0], []

    def poll(self) -> int | None:
        return None

    def send_signal(self, sig: int) -> None:
        self.signals.append(sig)


@pytest.fixture
def shutdown_of(monkeypatch):
    """A ``launch._Shutdown`` whose children are :class:`FakeChild`; the test process's own
    signal handlers are put back afterwards."""
    from delta_tracking import launch, learner

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    monkeypatch.setattr(learner.subprocess, "Popen", FakeChild)
    yield launch._Shutdown
    for s, handler in saved.items():
        signal.signal(s, handler)


def spawn_with_a_restart(shutdown) -> dict[str, FakeChild]:
    """As launch.py spawns them when a learner was restarted: learner, tracker, learner."""
    first = shutdown.spawn(["learner-1"], {})
    tracker = shutdown.spawn(["tracker"], {}, tracker=True)
    second = shutdown.spawn(["learner-2"], {})
    return {"learner-1": first, "tracker": tracker, "learner-2": second}


def test_ctrl_c_of_a_camera_run_ends_the_tracker_after_a_learner_restart(shutdown_of):
    shutdown = shutdown_of(live=True)
    kids = spawn_with_a_restart(shutdown)
    shutdown._on_signal(signal.SIGINT, None)
    assert kids["tracker"].signals == [signal.SIGINT]
    assert kids["learner-1"].signals == kids["learner-2"].signals == []  # bye ends the learner


def test_a_signal_stops_the_tracker_first_after_a_learner_restart(shutdown_of):
    shutdown = shutdown_of(live=False)
    kids = spawn_with_a_restart(shutdown)
    told: list[str] = []
    for name, child in kids.items():
        child.send_signal = lambda sig, name=name: told.append((name, sig))
    shutdown._on_signal(signal.SIGTERM, None)
    assert told[0] == ("tracker", signal.SIGTERM)
    assert sorted(told[1:]) == [("learner-1", signal.SIGTERM), ("learner-2", signal.SIGTERM)]


def test_a_camera_run_stopped_before_its_tracker_started_stops_the_learner(shutdown_of):
    shutdown = shutdown_of(live=True)
    learner = shutdown.spawn(["learner-1"], {})
    shutdown._on_signal(signal.SIGINT, None)
    assert learner.signals == [signal.SIGTERM]
