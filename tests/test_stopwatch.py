"""The tracker's stage timing: per-stage milliseconds per frame and frame-time percentiles."""

from __future__ import annotations

import time

from tracker_proc.stopwatch import Stopwatch


def test_stages_add_up_per_frame_and_frames_are_lapped():
    watch = Stopwatch()
    for _ in range(4):
        with watch("describe"):
            time.sleep(0.004)
        with watch("associate"):
            pass
        watch.lap(marked=len(watch.frame_ms) == 2)
    summary = watch.summary()
    assert set(summary["stage_ms"]) == {"describe", "associate"}
    assert 4 <= summary["stage_ms"]["describe"] < 50
    assert summary["stage_ms"]["associate"] < summary["stage_ms"]["describe"]
    frames = summary["frame_ms"]
    assert len(watch.frame_ms) == 4 and frames["p50"] >= 4
    assert frames["p50"] <= frames["p90"] <= frames["p99"] <= frames["max"]
    assert watch.marked == [2] and frames["marked_p50"] == round(watch.frame_ms[2], 3)
    assert "unmarked_p50" in frames


def test_waits_are_left_out_of_a_frames_own_time():
    watch = Stopwatch(waits=("learner_wait",))
    with watch("learner_wait"):
        time.sleep(0.05)
    with watch("describe"):
        time.sleep(0.002)
    watch.lap()
    assert watch.seconds["learner_wait"] >= 0.05
    assert 2 <= watch.frame_ms[0] < 40


def test_work_done_inside_a_wait_is_left_out_once():
    """The loop's work in the learner's wait (idle_work inside learner_wait): each stage adds
    up its own time, and the frame's own time loses the wait once, not twice."""
    watch = Stopwatch(waits=("learner_wait", "idle_work"))
    with watch("describe"):
        time.sleep(0.03)
    with watch("learner_wait"):
        with watch("idle_work"):
            time.sleep(0.02)
        time.sleep(0.02)
    watch.lap()
    assert watch.seconds["idle_work"] >= 0.02 and watch.seconds["learner_wait"] >= 0.04
    assert 30 <= watch.frame_ms[0] < 60  # the describing only


def test_a_stage_that_raises_is_still_timed():
    watch = Stopwatch()
    try:
        with watch("decode"):
            raise OSError("unreadable")
    except OSError:
        pass
    assert "decode" in watch.seconds and watch.last == watch.seconds["decode"]
    assert Stopwatch().summary()["frame_ms"]["max"] == 0.0
