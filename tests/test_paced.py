"""``--realtime``: a recorded source delivered at its own frame rate, frames that arrive while
the tracker is busy skipped, and the hybrid tracker's motion model run on across them."""

from __future__ import annotations

import numpy as np
import pytest

from shared.config import HybridConfig
from tracker_proc.sources.paced import Pace
from tracker_proc.trackers.hybrid import HybridTracker


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0
        self.now += seconds


def test_a_busy_tracker_gets_the_newest_frame_and_a_quick_one_waits():
    clock = FakeClock()
    pace = Pace(10.0, clock=clock, sleep=clock.sleep)  # a frame every 0.1 s
    frames = pace.frames(last=8)
    assert next(frames) == 1  # at once
    clock.now += 0.05  # quicker than the camera: waits for frame 2, at 0.1 s
    assert next(frames) == 2 and clock.now == pytest.approx(100.1)
    clock.now += 0.35  # busy 0.35 s: frames 3, 4 and 5 arrived; 5 is the newest
    assert next(frames) == 5
    clock.now += 0.1
    assert next(frames) == 6
    clock.now += 1.0  # the stream ended meanwhile: its last frame is the newest
    assert list(frames) == [8]
    assert pace.skipped == [(3, 4), (7, 7)] and pace.frames_skipped == 3


def test_pace_needs_a_frame_rate():
    with pytest.raises(ValueError, match="frame rate above 0"):
        Pace(0.0)


def test_the_hybrid_tracker_coasts_through_skipped_frames():
    """A walk at 4 px a frame, frames 6-8 skipped: the motion model predicts three frames on
    (not one), so the track is matched at frame 9, and its results fill the skipped frames."""
    tr = HybridTracker(HybridConfig(report_min_s=0), frame_rate=10)
    d = np.eye(8, dtype=np.float32)[:1]
    patch = np.zeros((1, 2, 2, 3), np.uint8)
    for f in [1, 2, 3, 4, 5, 9, 10]:
        out = tr.update(f, np.array([[10.0 + 4 * f, 50, 20, 40]]), d, patch)
        if f >= 3:
            assert out.ids.tolist() == [1]
        if f == 9:  # predicted 4 frames after frame 5: 16 px on, not 4
            assert out.online[0, 0] == pytest.approx(10 + 4 * 9, abs=1.5)
    rows = tr.results()
    assert [r[0] for r in rows] == list(range(1, 11))


def _realtime_run(tmp_path, name: str, num_frames: int, fps: float):
    """A ``--no-learning --realtime`` run of a synthetic sequence whose camera gives ``fps``
    frames a second: the finished process and the environment it ran in."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    from tools.synth import make_sequence

    root = Path(__file__).resolve().parent.parent
    seq = make_sequence(tmp_path / "data", name=name, num_frames=num_frames, seed=1)
    info = seq / "seqinfo.ini"
    info.write_text(re.sub(r"frameRate=\S+", f"frameRate={fps:g}", info.read_text()))
    env = dict(os.environ, PYTHONPATH=str(root))
    run = subprocess.run([sys.executable, str(root / "launch.py"), "--seq", str(seq), "--out",
                          str(tmp_path / "out"), "--no-learning", "--realtime", "--threads", "1"],
                         env=env, capture_output=True, text=True, timeout=600)
    return run, seq, env


@pytest.mark.slow
def test_a_realtime_run_says_which_frames_it_skipped(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    # a camera far quicker than the tracker: frames must be skipped
    run, seq, env = _realtime_run(tmp_path, "FAST", num_frames=40, fps=200)
    assert run.returncode == 0, run.stderr[-2000:]
    rep = json.loads((tmp_path / "out" / "FAST.run.json").read_text())
    assert rep["frames_skipped"] > 0 and rep["tracked"] + rep["frames_skipped"] == rep["frames"]
    assert sum(b - a + 1 for a, b in rep["skipped"]) == rep["frames_skipped"]
    assert rep["metrics"]["frames_skipped"] == rep["frames_skipped"]
    online = {int(r.split(",")[0]) for r in
              (tmp_path / "out" / "FAST.online.txt").read_text().splitlines()}
    skipped = {f for a, b in rep["skipped"] for f in range(a, b + 1)}
    assert not online & skipped  # nothing was decided in a frame the tracker never saw
    refused = subprocess.run([sys.executable, str(root / "launch.py"), "--seq", str(seq),
                              "--realtime"], env=env, capture_output=True, text=True,
                             timeout=120)
    assert refused.returncode == 2 and "needs --mode async" in refused.stderr


@pytest.mark.slow
def test_a_frame_waiting_for_the_camera_is_not_counted_as_its_own_time(tmp_path):
    import json

    # a camera far slower than the tracker: it waits 0.5 s a frame
    run, _, _ = _realtime_run(tmp_path, "SLOW", num_frames=6, fps=2)
    assert run.returncode == 0, run.stderr[-2000:]
    rep = json.loads((tmp_path / "out" / "SLOW.run.json").read_text())
    assert rep["frames_skipped"] == 0
    waited_ms = rep["stage_ms"]["camera_wait"] * rep["tracked"]
    assert waited_ms > 2000  # five waits of up to 500 ms, less the frames' own work
    assert rep["frame_ms"]["p50"] < 400  # the work, not the 500 ms between frames
