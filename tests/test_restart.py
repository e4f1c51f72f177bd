"""A learner SIGKILLed mid-sequence is restarted by launch.py, resumes from its checkpoint, and
the tracker reconnects and goes on learning, deciding exactly as an uninterrupted run up to the
fault (deterministic mode, both real processes, a generated sequence)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_integration import launch

from delta_tracking.supervisor import LearnerSupervisor, backoff_delay
from shared.digest import state_digest
from shared.weights import load_pretrained
from tools.synth import make_sequence

# Enough frames after the restart for the resumed learner's fresh buffers (L = 19) to fill and
# train, and for its weights to be due (lag 8) before the end.
SEQ_ARGS = {"name": "SYNTH-R", "num_frames": 64, "num_objects": 5, "seed": 3,
            "det_miss_rate": 0.0, "false_positive_rate": 0.0}
FAULT, LAG = 26, 8
# The paper's tracker: rows before the fault are its detections' own, equal to the whole run's
# (the hybrid one smooths each track over frames after the fault too).
FLAGS = ("--tracker", "paper", "--precision", "fp32", "--checkpoint-every", "1")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path, str]:
    data = tmp_path_factory.mktemp("data")
    seq = make_sequence(data, **SEQ_ARGS)
    whole, faulted = tmp_path_factory.mktemp("whole"), tmp_path_factory.mktemp("faulted")
    launch("--seq", str(seq), "--out", str(whole), *FLAGS)
    proc = launch("--seq", str(seq), "--out", str(faulted), *FLAGS,
                  "--learner-fault", f"{FAULT}:KILL", "--save-weights", str(faulted / "w"))
    return whole, faulted, proc.stderr


def run_json(out: Path) -> dict:
    return json.loads((out / f"{SEQ_ARGS['name']}.run.json").read_text())


def rows(out: Path, last: int) -> list[str]:
    lines = (out / f"{SEQ_ARGS['name']}.txt").read_text().splitlines()
    return [r for r in lines if int(r.split(",")[0]) <= last]


def test_launch_restarts_the_learner_from_its_checkpoint(runs):
    _, _, stderr = runs
    assert "restarting the learner (1 of 3)" in stderr
    assert stderr.count("[launch] restarting") == 1  # the fault fired in the first learner only
    assert "resumed from checkpoint" in stderr


def test_tracker_reconnects_by_the_deterministic_rule(runs):
    _, faulted, _ = runs
    report = run_json(faulted)
    lost, back = report["learner_events"]
    # Killed once frame FAULT was observed, before its ack: FAULT - 1 was the last acknowledged.
    assert lost["event"] == "lost" and lost["acked"] == FAULT - 1
    assert report["learning_stopped_at"] == lost["frame"] >= FAULT
    # Reconnected at the first frame whose weights the lost learner never acknowledged, the
    # frames after its last acknowledgement resent.
    assert back["event"] == "reconnected" and back["frame"] == FAULT + LAG
    assert report["learning_resumed_at"] == FAULT + LAG and back["resent_from"] == FAULT
    assert report["resent"] == FAULT + LAG - (FAULT - 1)
    assert report["sent"] + report["dropped"] == report["frames"]


def test_restarted_learner_resumes_the_checkpoint_and_publishes_again(runs):
    whole, faulted, _ = runs
    report, base = run_json(faulted), run_json(whole)
    back = report["learner_events"][1]
    pretrained = state_digest(load_pretrained("alexnet3"))
    # It resumed the weights the tracker was using (checkpointed at the last step before the
    # fault, which the uninterrupted run also applied), not the pretrained ones.
    assert back["digest"] != pretrained and back["model_version"] > 0
    assert {"version": back["model_version"], "digest": back["digest"]} in [
        {"version": s["version"], "digest": s["digest"]} for s in base["swaps"]]
    # ... and trained on: weights it published after the restart were applied.
    later = [s for s in report["swaps"] if s["frame"] > FAULT + LAG]
    assert later and all(s["version"] > back["model_version"] for s in later)
    assert all(s["digest"] not in {b["digest"] for b in base["swaps"]} for s in later)
    # The summary is the restarted learner's: the frames it observed, resent ones included.
    assert report["learner"]["frames"] == SEQ_ARGS["num_frames"] - FAULT + 1
    assert report["learner"]["batches"] >= 1


def test_results_complete_and_identical_up_to_the_fault(runs):
    whole, faulted, _ = runs
    report, base = run_json(faulted), run_json(whole)
    assert report["frames"] == SEQ_ARGS["num_frames"] and report["metrics"]
    assert max(int(r.split(",")[0]) for r in rows(faulted, 10**9)) == SEQ_ARGS["num_frames"]
    # Exactly the uninterrupted run's weights at every frame up to FAULT - 1 + LAG (the acked
    # ones), so the same decisions there; rows of frames before the fault are identical.
    upto = FAULT - 1 + LAG
    assert [s for s in report["swaps"] if s["frame"] <= upto] == \
        [s for s in base["swaps"] if s["frame"] <= upto]
    assert rows(faulted, FAULT - 1) == rows(whole, FAULT - 1) and rows(whole, FAULT - 1)


def test_saved_weights_are_the_sequence_end_state_and_load(runs):
    _, faulted, _ = runs
    path = faulted / "w" / f"{SEQ_ARGS['name']}.weights.npz"
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["version"] == run_json(faulted)["learner"]["model_version"]
    assert state_digest(load_pretrained("alexnet3", path, log=print)) == meta["digest"]


def test_backoff_doubles():
    assert [backoff_delay(i, 1.0) for i in range(4)] == [1.0, 2.0, 4.0, 8.0]


class DeadLearner:
    """A learner process that has exited with ``code``."""

    def __init__(self, code: int) -> None:
        self.code = code

    def poll(self) -> int:
        return self.code


@pytest.mark.parametrize("signalled", ["before the death", "while the restart is due"])
def test_no_restart_once_the_run_is_being_stopped(signalled):
    spawned, logs, stopping = [], [], [False]

    def spawn(cmd, env):
        spawned.append(cmd)
        return DeadLearner(-15)  # killed by launch.py's SIGTERM before its handler was set

    sup = LearnerSupervisor(["learner"], {}, restarts=3, backoff=0.0, spawn=spawn,
                            stopping=lambda: stopping[0], log=logs.append)
    if signalled == "while the restart is due":
        sup.poll()  # the death noticed, a restart due at once
        assert "restarting it in 0 s" in logs[-1]
    stopping[0] = True
    for _ in range(3):
        sup.poll()
    assert spawned == [["learner"]] and sup.restarted == 0
    assert not [line for line in logs if line.startswith("restarting the learner")]
    stopping[0] = False  # without the stop, the same learner is restarted
    sup.poll()
    sup.poll()
    assert spawned[-1] == ["learner"] and sup.restarted == 1


def test_a_restarted_learner_appends_to_the_trace(tmp_path):
    from learner_proc.__main__ import _open_trace, _trace_writer
    from learner_proc.learner import StepReport
    from tracker_proc.sinks.plots import read_trace

    path = tmp_path / "learner_trace.jsonl"
    path.write_text("stale line of an earlier run\n")

    def trace(resume: bool, frames: range) -> None:
        fh = _open_trace(path, resume)
        write = _trace_writer(fh)
        for f in frames:
            write("s", "q", f, StepReport(triplets=f, trained=False))
        fh.close()

    trace(False, range(1, 4))  # the first learner: a fresh trace
    with open(path, "a") as fh:
        fh.write('{"stream": "s", "seq": "q", "fra')  # killed mid-line
    trace(True, range(3, 6))  # restarted: frame 3 resent
    assert read_trace(path, "q") == {f: f for f in range(1, 6)}
    assert "stale" not in path.read_text()
