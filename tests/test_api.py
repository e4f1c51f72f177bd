"""The library: ``delta_tracking.Tracker`` in a user's own loop, boxmot's layout, ids that count
objects, the learner process started and always reaped, rows equal to the command line's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from delta_tracking import HybridConfig, Learner, Tracker, TrackerConfig
from delta_tracking.tracker import detections_to_mot, mot_to_xyxy
from tools.synth import make_sequence
from tracker_proc.motformat import format_rows, read_mot_file
from tracker_proc.sources.folder import load_sequence

ROOT = Path(__file__).resolve().parent.parent
# A clean detector so that buffers fill quickly (as tests/test_integration.py's run).
SEQ_ARGS = {"name": "SYNTH-API", "num_frames": 40, "num_objects": 6, "seed": 3,
            "det_miss_rate": 0.0, "false_positive_rate": 0.0}


def quarter_pixels(seq_dir: Path) -> None:
    """Round the det file's boxes to quarter pixels, where the API's box conversions
    (``x1 = x - 1``, ``x2 = x1 + w`` and back) are exact in floating point."""
    det = seq_dir / "det" / "det.txt"
    rows = read_mot_file(det)
    rows[:, 2:6] = np.round(rows[:, 2:6] * 4) / 4
    det.write_text("".join(f"{int(r[0])},-1,{r[2]:g},{r[3]:g},{r[4]:g},{r[5]:g},{r[6]:g},"
                           "-1,-1,-1\n" for r in rows))


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    seq = make_sequence(tmp_path_factory.mktemp("data"), **SEQ_ARGS)
    quarter_pixels(seq)
    return seq


def frames_and_dets(seq_dir: Path, n: int | None = None):
    """The sequence as a user's loop sees it: BGR frames (OpenCV) and ``x1, y1, x2, y2, score``
    rows."""
    seq = load_sequence(seq_dir)
    for f in range(1, (n or seq.num_frames) + 1):
        mot = seq.frame_detections(f)
        dets = np.column_stack([mot_to_xyxy(mot[:, :4]), mot[:, 4]])
        yield f, cv2.imread(str(seq.frame_path(f))), dets


def learner_alive(pid: int) -> bool:
    """Whether ``pid`` runs, and is a learner (not a reused pid, nor a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            state = fh.read().rsplit(")", 1)[1].split()[0]
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return state != "Z" and b"learner_proc" in cmd


def wait_gone(pid: int, within: float = 20.0) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if not learner_alive(pid):
            return True
        time.sleep(0.2)
    return False


def test_box_layout_conversions_round_trip():
    dets = np.array([[10.0, 20.0, 50.0, 100.0, 0.9, 2.0], [0.0, 0.0, 4.5, 8.25, 0.3, 0.0]])
    mot = detections_to_mot(dets)
    assert mot.tolist() == [[11.0, 21.0, 40.0, 80.0, 0.9], [1.0, 1.0, 4.5, 8.25, 0.3]]
    assert mot_to_xyxy(mot[:, :4]).tolist() == dets[:, :4].tolist()
    assert detections_to_mot(dets[:, :4])[:, 4].tolist() == [-1.0, -1.0]  # no score


def test_update_returns_boxmot_rows_and_ids_that_count_objects(seq_dir):
    """Without learning: (M, 8) rows in boxmot's column order, confirmed tracks only, ids
    1, 2, ... in order of confirmation, the score and class of the detection each row
    names."""
    seen: set[int] = set()
    # 10 frames/s: the results keep tracks matched for a second (report_min_s), 10 frames.
    with Tracker(learning=False, threads=1, precision="fp32", frame_rate=10) as t:
        for f, frame, dets in frames_and_dets(seq_dir, 25):
            dets = np.column_stack([dets, np.full(len(dets), 7.0)])  # a class column
            tracks = t.update(dets, frame)
            assert tracks.shape[1] == 8 and tracks.dtype == np.float64
            if f < 3:  # confirmed at the third match (min_hits)
                assert len(tracks) == 0
            idx = tracks[:, 7].astype(int)
            assert len(set(idx)) == len(idx)
            assert (tracks[:, 5] == dets[idx, 4]).all() and (tracks[:, 6] == 7).all()
            # Boxes near the detection each names (the Kalman filter's, after the match).
            assert np.abs(tracks[:, :4] - dets[idx, :4]).max(initial=0) < 8
            seen |= set(tracks[:, 4].astype(int))
        assert t.frames == 25 and t.version == 0 and t.steps == 0 and t.fps > 0
        rows = t.results()
    assert sorted(seen) == list(range(1, len(seen) + 1)) and len(seen) >= 5
    assert rows.shape[1] == 6 and set(rows[:, 1].astype(int)) == seen
    assert (np.diff(rows[:, 0]) >= 0).all()


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="tracker must be one of hybrid, paper"):
        Tracker("sort")
    with pytest.raises(ValueError, match="takes a HybridConfig, not TrackerConfig"):
        Tracker(config=TrackerConfig())
    with pytest.raises(ValueError, match="mode must be one of"):
        Tracker(mode="fast")
    t = Tracker(learning=False)
    with pytest.raises(ValueError, match=r"\(N, 4\), \(N, 5\) or \(N, 6\).*shape \(2, 3\)"):
        t.update(np.zeros((2, 3)), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="detection 1 is not finite"):
        t.update([[0, 0, 5, 5], [0, np.nan, 5, 5]], np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="H x W x 3 uint8 image, got float64"):
        t.update(np.zeros((0, 4)), np.zeros((10, 10, 3)))
    t.close()
    with pytest.raises(RuntimeError, match="closed"):
        t.update(np.zeros((0, 4)), np.zeros((10, 10, 3), np.uint8))


def test_paper_tracker_through_the_api_keeps_its_rules(seq_dir):
    with Tracker("paper", learning=False, threads=1, precision="fp32") as t:
        first = None
        for f, frame, dets in frames_and_dets(seq_dir, 14):
            tracks = t.update(dets, frame)
            if len(tracks) and first is None:
                first = f
        assert first == 12  # tracks under 12 patches are erased, so none is confirmed before
        assert set(t.results()[:, 1].astype(int)) == set(range(1, len(tracks) + 1))


@pytest.mark.slow
def test_deterministic_api_rows_equal_the_command_lines(seq_dir, tmp_path):
    """Same frames and detections, deterministic, learning: the API's end-of-sequence rows are
    byte for byte the command line's SEQ.txt, and what update returned frame by frame is its
    SEQ.online.txt."""
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, str(ROOT / "launch.py"), "--seq", str(seq_dir),
                           "--out", str(out), "--threads", "1", "--precision", "fp32"],
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    name = SEQ_ARGS["name"]
    online: list[tuple] = []
    with Tracker(threads=1, precision="fp32", frame_rate=load_sequence(seq_dir).info.frame_rate,
                 name=name) as t:
        for f, frame, dets in frames_and_dets(seq_dir):
            for x1, y1, x2, y2, tid, *_ in t.update(dets, frame):
                online.append((f, int(tid), x1 + 1, y1 + 1, x2 - x1, y2 - y1))
        t.save_results(tmp_path / "api.txt")
        assert t.version > 0 and t.steps > 0
        swaps = t.report["swaps"]
    cli = json.loads((out / f"{name}.run.json").read_text())
    assert cli["tracker"] == "hybrid" and swaps == cli["swaps"]
    assert (tmp_path / "api.txt").read_bytes() == (out / f"{name}.txt").read_bytes()
    assert format_rows(online) == (out / f"{name}.online.txt").read_text()
    assert online  # the comparison compared something


@pytest.mark.slow
def test_async_learning_swaps_and_close_reaps_the_learner(seq_dir, tmp_path):
    t = Tracker(mode="async", threads=1, precision="fp32")
    with t:
        for _f, frame, dets in frames_and_dets(seq_dir):
            t.update(dets, frame)
        pid = t._own_learner.pid
        assert learner_alive(pid)
        deadline = time.monotonic() + 120  # async: the learner's steps come when they come
        while t.version == 0 and time.monotonic() < deadline:
            for _f, frame, dets in frames_and_dets(seq_dir, 20):
                t.update(dets, frame)
        assert t.version > 0
        digest = t.save_weights(tmp_path / "refined.npz")
    assert not learner_alive(pid)  # reaped by close(): no zombie either
    assert t.report["learner"] is not None  # async waits for the summary too
    from shared.weights import load_pretrained

    assert len(load_pretrained("alexnet3", tmp_path / "refined.npz")) and len(digest) == 64


def _script(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "user.py"
    path.write_text(textwrap.dedent("""
        import sys, time
        import numpy as np
        from delta_tracking import Tracker
        rng = np.random.default_rng(0)
        frame = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        dets = np.array([[10, 10, 40, 90, 0.9], [100, 20, 130, 100, 0.9]], float)
        t = Tracker(mode="async", threads=1)
        t.update(dets, frame)
        print(t._own_learner.pid, flush=True)
    """) + textwrap.dedent(body))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("how", ["sigkill", "exit", "exception"])
def test_no_learner_outlives_its_parent(tmp_path, how):
    """SIGKILLed (its lifeline closes), a plain exit without close() (atexit), an exception
    out of the with block: the learner goes every time."""
    body = {"sigkill": "time.sleep(600)\n",
            "exit": "sys.exit(0)\n",
            "exception": "with t:\n    raise RuntimeError('user code failed')\n"}[how]
    proc = subprocess.Popen([sys.executable, str(_script(tmp_path, body))],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = int(proc.stdout.readline())
    if how == "sigkill":
        assert learner_alive(pid)
        proc.send_signal(signal.SIGKILL)
    proc.wait(120)
    assert wait_gone(pid), f"learner {pid} outlived its parent ({how})"
    if how == "exception":
        assert proc.returncode == 1 and "user code failed" in proc.stderr.read()


@pytest.mark.slow
def test_two_trackers_share_one_learner(seq_dir):
    with Learner(threads=1, precision="fp32") as learner:
        cams = [Tracker(learner=learner, stream=f"cam-{i}", threads=1, precision="fp32")
                for i in range(2)]
        for _f, frame, dets in frames_and_dets(seq_dir):
            for t in cams:
                t.update(dets, frame)
        for t in cams:
            t.close()
        assert learner.running  # shared: it outlives its trackers
        pid = learner.pid
        reports = [t.report["learner"] for t in cams]
    assert not learner_alive(pid)
    assert all(r and r["frames"] == SEQ_ARGS["num_frames"] for r in reports)
    assert any(t.version > 0 for t in cams)


@pytest.mark.slow
def test_a_remote_learner_with_curve_keys(seq_dir, tmp_path):
    keys = tmp_path / "keys"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-m", "learner_proc", "keygen", str(keys), "--client", "cam"],
                   env=env, check=True, capture_output=True)
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    learner = subprocess.Popen(
        [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--threads", "1",
         "--precision", "fp32", "--curve-secret", str(keys / "server.key_secret"),
         "--curve-allow", str(keys / "allowed")], env=env, stderr=subprocess.PIPE, text=True)
    try:
        with Tracker(learner=endpoint, curve_server_key=keys / "server.key",
                     curve_client_secret=keys / "cam.key_secret", threads=1,
                     precision="fp32") as t:
            for _f, frame, dets in frames_and_dets(seq_dir, 12):
                t.update(dets, frame)
        assert t.report["learner"]["frames"] == 12 and t.report["sent"] == 12
    finally:
        learner.terminate()
        learner.wait(30)
    with pytest.raises(ValueError, match="for a learner named by its endpoint"):
        Tracker(curve_server_key=keys / "server.key")


def test_supervision_detections_get_tracker_ids(seq_dir):
    sv = pytest.importorskip("supervision")
    with Tracker(learning=False, threads=1, precision="fp32") as t:
        for _f, frame, dets in frames_and_dets(seq_dir, 6):
            detections = sv.Detections(xyxy=dets[:, :4], confidence=dets[:, 4],
                                       class_id=np.zeros(len(dets), int))
            tracked = t.update_with_detections(detections, frame)
    assert isinstance(tracked, sv.Detections) and len(tracked) >= 5
    assert tracked.tracker_id.dtype.kind == "i" and (tracked.tracker_id > 0).all()
    # The detections' own boxes, as sv.ByteTrack returns them.
    assert all((row == dets[:, :4]).all(axis=1).any() for row in tracked.xyxy)


def test_the_hybrid_config_reaches_the_tracker(seq_dir):
    with Tracker(learning=False, config=HybridConfig(min_hits=1), threads=1) as t:
        _f, frame, dets = next(frames_and_dets(seq_dir, 1))
        assert len(t.update(dets, frame)) == len(dets)  # confirmed at the first match


@pytest.mark.slow
def test_the_track_video_example_runs(seq_dir, tmp_path):
    from tools.render_video import render_sequence

    video = tmp_path / "in.mp4"
    render_sequence(seq_dir, video)
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "track_video.py"),
                           str(video), str(tmp_path / "out.mp4"), "--max-frames", "30"],
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("30 frames at ")
    cap = cv2.VideoCapture(str(tmp_path / "out.mp4"))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 30
    assert len((ROOT / "examples" / "track_video.py").read_text().splitlines()) <= 45
