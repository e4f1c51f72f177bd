"""Both real processes on generated sequences: learning, hot swaps, determinism, record/replay.

The golden file ``tests/golden/synth_run.json`` pins a summary of every message of one recorded
run (:mod:`tools.golden`): exact on any CPU where nothing is float, to a tolerance where
something is, byte for byte on the float platform it records. To refresh it on purpose (after an
intended change to the wire format or to the learning arithmetic)::

    DELTA_REFRESH_GOLDEN=1 .venv/bin/python -m pytest tests/test_integration.py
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

from delta_tracking.replay import message_type
from shared.digest import state_digest
from shared.weights import load_pretrained
from tools.golden import compare, summarize
from tools.synth import make_sequence
from tracker_proc.sinks.recording import read_recording

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden" / "synth_run.json"
# A clean detector so that buffers fill quickly: 6 objects x 22 full frames ~ 6 batches.
SEQ_ARGS = {"name": "SYNTH-G", "num_frames": 40, "num_objects": 6, "seed": 3,
            "det_miss_rate": 0.0, "false_positive_rate": 0.0}

pytestmark = pytest.mark.slow
PAPER_FP32 = ("--tracker", "paper", "--precision", "fp32")


def env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def launch(*args: str, check: bool = True, timeout: float = 600,
           threads: tuple[str, ...] = ("--threads", "1")) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(ROOT / "launch.py"), *threads, *args],
                          env=env(), capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"launch.py failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("data"), **SEQ_ARGS)


@pytest.fixture(scope="module")
def recorded_run(seq_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run1")
    # float32: the golden file is compared on any CPU, and bfloat16 is taken only on some. The
    # paper's tracker: its rows are the detections' own, so the results files it pins exactly
    # depend on the floats only through association (the wire is the same for both trackers;
    # the hybrid one's determinism: test_default_precision_runs_are_byte_identical,
    # tests/test_api.py).
    launch("--seq", str(seq_dir), "--out", str(out), "--record", str(out / "run.rec"),
           *PAPER_FP32)
    return out


def run_json(out: Path) -> dict:
    return json.loads((out / f"{SEQ_ARGS['name']}.run.json").read_text())


def test_learner_publishes_and_tracker_swaps_between_frames(recorded_run):
    report = run_json(recorded_run)
    pretrained = state_digest(load_pretrained("alexnet3"))
    assert report["learner"]["batches"] >= 2
    assert len(report["learner"]["losses"]) == report["learner"]["batches"]
    swaps = report["swaps"]
    assert len(swaps) >= 2
    assert all(s["digest"] != pretrained and s["version"] > 0 for s in swaps)
    frames = [s["frame"] for s in swaps]
    versions = [s["version"] for s in swaps]
    assert frames == sorted(frames) and versions == sorted(versions)
    # Deterministic mode: buffers fill at frame 19 at the earliest, so with lag 8 nothing can
    # be applied before frame 27; a swap is applied at the start of a frame, never mid-frame.
    assert min(frames) >= 19 + 8
    # Where the time went (machine-dependent, so only its shape is checked).
    assert len(report["swap_ms"]) == len(swaps) and len(report["swap_delay_ms"]) >= len(swaps)
    stages = set(report["stage_ms"])
    core = {"decode", "crop", "wire", "learner_wait", "swap", "redescribe", "describe",
            "associate", "sinks"}
    # The heap is trimmed after each swap in the next wait for the learner (idle_work), or on
    # the next frame when the learner was ahead and nothing was waited for (trim).
    trims = {"idle_work", "trim"}
    assert core <= stages <= core | trims and stages & trims
    assert {"p50", "p99", "marked_p50", "unmarked_p50"} <= set(report["frame_ms"])
    patches = report["detections"] - report["empty_boxes"]
    assert patches > 0 and report["wire_bytes"] > patches * 227 * 227 * 3
    assert (recorded_run / f"{SEQ_ARGS['name']}.metrics.json").exists()


def test_recording_holds_published_weights(recorded_run):
    header, records = read_recording(recorded_run / "run.rec")
    assert header["meta"]["learner"] and header["meta"]["tracker"]
    kinds = [(r.direction, message_type(r.parts)) for r in records]
    assert kinds[0] == ("t2l", "hello")
    assert ("l2t", "weights") in kinds and ("t2l", "seq_end") in kinds
    assert [k for k, _ in kinds].count("result") == 1
    assert kinds[-1] == ("t2l", "bye")


def test_two_deterministic_runs_are_byte_identical(recorded_run, seq_dir, tmp_path):
    launch("--seq", str(seq_dir), "--out", str(tmp_path), *PAPER_FP32)
    name = f"{SEQ_ARGS['name']}.txt"
    assert (tmp_path / name).read_bytes() == (recorded_run / name).read_bytes()
    assert run_json(tmp_path)["swaps"] == run_json(recorded_run)["swaps"]


def test_default_precision_runs_are_byte_identical(seq_dir, tmp_path):
    """The default path (bfloat16 where the CPU has bf16 units, training steps on every core)
    is deterministic too."""
    for out in ("a", "b"):
        launch("--seq", str(seq_dir), "--out", str(tmp_path / out), "--max-frames", "32",
               threads=())
    name = f"{SEQ_ARGS['name']}.txt"
    assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    a, b = run_json(tmp_path / "a"), run_json(tmp_path / "b")
    assert a["swaps"] == b["swaps"] and a["learner"] == b["learner"]
    assert a["precision"] == b["precision"] and a["learner"]["batches"] >= 1


def test_replay_reproduces_every_digest_and_the_results(recorded_run):
    proc = launch("--replay", str(recorded_run / "run.rec"))
    assert "replay OK" in proc.stdout
    assert "weight digests reproduced" in proc.stdout


def _corrupt_first_weights(src: Path, dst: Path) -> int:
    import msgpack
    header, records = read_recording(src)
    packer = msgpack.Packer(use_bin_type=True)
    target = None
    with open(dst, "wb") as fh:
        fh.write(packer.pack(header))
        for r in records:
            parts = list(r.parts)
            if target is None and r.direction == "l2t" and message_type(parts) == "weights" \
                    and r.index > 5:
                head = msgpack.unpackb(parts[0])
                head["digest"] = "0" * 64
                parts[0] = msgpack.packb(head)
                target = r.index
            fh.write(packer.pack({"i": r.index, "dir": r.direction, "seq": r.seq,
                                  "frame": r.frame, "model_version": r.model_version,
                                  "parts": parts}))
    assert target is not None
    return target


def test_corrupted_recording_reports_first_divergence(recorded_run, tmp_path):
    bad = tmp_path / "bad.rec"
    index = _corrupt_first_weights(recorded_run / "run.rec", bad)
    proc = subprocess.run([sys.executable, "-m", "delta_tracking.replay", str(bad), "--side",
                           "learner"], env=env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1
    assert f"first divergence at record {index} (l2t" in proc.stderr
    assert "digest: recorded '000000" in proc.stderr


WHAT_IF = "--no-hybrid-smooth --hybrid-min-hits 1"  # a rule and the boxes reported


def test_what_if_replay_gives_a_live_runs_results_with_other_tracker_flags(seq_dir, tmp_path):
    """The learner's answers depend only on what it receives, so a tracker whose messages stay
    byte-identical under changed flags gets exactly the answers a live learner would give."""
    rec, live, what_if = tmp_path / "rec", tmp_path / "live", tmp_path / "what_if"
    # Without the track labels: a rule that changes association changes them too (below).
    plain = ("--precision", "fp32", "--no-hybrid-label-tracks")
    launch("--seq", str(seq_dir), "--out", str(rec), "--record", str(rec / "run.rec"), *plain)
    launch("--seq", str(seq_dir), "--out", str(live), *plain, *WHAT_IF.split())
    name = f"{SEQ_ARGS['name']}.txt"
    assert (live / name).read_bytes() != (rec / name).read_bytes()  # the flags change rows
    proc = subprocess.run([sys.executable, "-m", "delta_tracking.replay", str(rec / "run.rec"),
                           f"--what-if={WHAT_IF}", "--out", str(what_if)],
                          env=env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "tracker messages byte-identical" in proc.stdout
    assert (what_if / name).read_bytes() == (live / name).read_bytes()
    assert run_json(what_if)["learner"] == run_json(live)["learner"]
    # A flag that changes what the learner is told cannot be answered from the recording.
    proc = subprocess.run([sys.executable, "-m", "delta_tracking.replay", str(rec / "run.rec"),
                           "--what-if=--hybrid-label-tracks", "--out", str(tmp_path / "no")],
                          env=env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1
    assert "first divergence at record" in proc.stderr and "labels" in proc.stderr
    assert "recorded with --no-hybrid-label-tracks" in proc.stderr  # the hint
    # A flag the tracker refuses ends the replay at once, not after --timeout.
    proc = subprocess.run([sys.executable, "-m", "delta_tracking.replay", str(rec / "run.rec"),
                           "--what-if=--hybrid-no-such-rule 1", "--out", str(tmp_path / "no"),
                           "--timeout", "500"], env=env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1 and "exited with status 2 before record 0" in proc.stderr


def summaries(rec: Path) -> tuple[dict, dict]:
    """The recording's float platform and the golden summary of its every message."""
    header, records = read_recording(rec)
    reference = load_pretrained("alexnet3")
    out: dict[str, list] = {"t2l": [], "l2t": [], "result": []}
    for r in records:
        out[r.direction].append(summarize(r, reference))
    return header["meta"]["platform"], out


def golden_json(golden: dict) -> str:
    """One message a line, so that a refreshed golden file diffs readably."""
    lines = ["{", f' "sequence": {json.dumps(golden["sequence"])},',
             f' "platform": {json.dumps(golden["platform"])},', ' "messages": {']
    for i, (direction, msgs) in enumerate(golden["messages"].items()):
        lines.append(f'  "{direction}": [')
        lines += [f"   {json.dumps(m)}," for m in msgs]
        lines[-1] = lines[-1].rstrip(",")
        lines.append("  ]" + ("," if i < len(golden["messages"]) - 1 else ""))
    return "\n".join([*lines, " }", "}", ""])


def test_golden_recording_matches(recorded_run):
    """Holds on any CPU: headers and every non-float byte exactly, weights and losses to the
    tolerances of :mod:`tools.golden`, whole messages byte for byte where the golden file was
    made on this float platform."""
    platform, messages = summaries(recorded_run / "run.rec")
    got = {"sequence": SEQ_ARGS, "platform": platform, "messages": messages}
    if os.environ.get("DELTA_REFRESH_GOLDEN") or not GOLDEN.exists():
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(golden_json(got))
        if not os.environ.get("DELTA_REFRESH_GOLDEN"):
            pytest.fail(f"{GOLDEN} did not exist and was written; commit it")
    want = json.loads(GOLDEN.read_text())
    assert want["sequence"] == got["sequence"]
    problems = compare(want["messages"], got["messages"],
                       bit_exact=want["platform"] == got["platform"])
    assert not problems, "\n".join(problems)


def test_golden_comparison_fails_on_a_learning_change(recorded_run):
    """The tolerances let other CPUs' float kernels through, not a change to the learning: the
    same run with its weight updates scaled by 2% fails."""
    _, messages = summaries(recorded_run / "run.rec")
    assert compare(messages, messages, bit_exact=True) == []
    changed = json.loads(json.dumps(messages))
    for m in changed["l2t"]:
        for f in m.get("floats", {}).values():
            if isinstance(f, dict):
                f["norm"] *= 1.02
                f["sketch"] = [1.02 * x for x in f["sketch"]]
    problems = compare(messages, changed, bit_exact=False)
    assert problems and "tolerance" in problems[0]


def test_no_learning_and_bad_inputs(seq_dir, tmp_path):
    out = tmp_path / "nl"
    proc = launch("--seq", str(seq_dir), "--out", str(out), "--no-learning")
    assert "MOTA" in proc.stdout
    assert run_json(out)["swaps"] == []
    metrics = json.loads((out / f"{SEQ_ARGS['name']}.metrics.json").read_text())
    assert set(metrics) >= {"MOTA", "MOTP", "IDF1", "HOTA", "IDSW", "FP", "FN"}

    broken = make_sequence(tmp_path / "broken", **SEQ_ARGS)
    det = broken / "det" / "det.txt"
    lines = det.read_text().splitlines()
    lines[4] = "5,-1,10,20,oops,40,0.9,-1,-1,-1"
    det.write_text("\n".join(lines) + "\n")
    proc = launch("--seq", str(broken), "--out", str(tmp_path / "b"), "--no-learning",
                  check=False)
    assert proc.returncode == 2 and f"{det}:5: not a number" in proc.stderr

    lines[4] = "5,-1,10,20,30,40,0.9,-1,-1,-1"
    det.write_text("\n".join(lines) + "\n")
    (broken / "img1" / "000012.jpg").write_bytes(b"\xff\xd8 truncated")
    proc = launch("--seq", str(broken), "--out", str(tmp_path / "b"), "--no-learning",
                  check=False)
    assert proc.returncode == 2 and "000012.jpg: frame 12" in proc.stderr
    partial = tmp_path / "b" / f"{SEQ_ARGS['name']}.partial.txt"
    assert partial.exists()  # what was tracked before the bad frame is kept


def test_async_run_finishes_with_learner_stopped(seq_dir, tmp_path):
    endpoint = f"ipc://{tmp_path}/l.sock"
    learner = subprocess.Popen([sys.executable, "-m", "learner_proc", "--endpoint", endpoint,
                                "--threads", "1"], env=env(), stderr=subprocess.PIPE, text=True)
    try:
        tracker = subprocess.Popen(
            [sys.executable, "-m", "tracker_proc", "--seq", str(seq_dir), "--out",
             str(tmp_path), "--endpoint", endpoint, "--mode", "async", "--threads", "1"],
            env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for line in learner.stderr:  # stop the learner as soon as the stream is connected
            if "connected" in line:
                break
        learner.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        _, err = tracker.communicate(timeout=300)
        assert tracker.returncode == 0, err
        report = run_json(tmp_path)
        assert report["frames"] == SEQ_ARGS["num_frames"]
        assert report["dropped"] > 0 and report["sent"] + report["dropped"] == report["frames"]
        assert report["learner"] is None and report["swaps"] == []
        assert time.monotonic() - t0 < 120
    finally:
        learner.kill()
        learner.wait()


def test_folder_of_sequences_runs_in_order_with_a_reset_between(tmp_path):
    data = tmp_path / "data"
    for name, seed in (("SEQ-A", 1), ("SEQ-B", 2)):
        make_sequence(data, **{**SEQ_ARGS, "name": name, "seed": seed, "num_frames": 32})
    out = tmp_path / "out"
    # A lag of 2 and swaps at once: at the defaults (8 and a swap staged 8 frames), A's weights
    # come too near its end to be put in use.
    launch("--seq", str(data), "--out", str(out), "--lag", "2", "--hybrid-swap-spread", "0")
    a = json.loads((out / "SEQ-A.run.json").read_text())
    b = json.loads((out / "SEQ-B.run.json").read_text())
    pretrained = state_digest(load_pretrained("alexnet3"))
    assert a["learner"]["batches"] >= 1 and b["learner"]["batches"] >= 1
    # Each sequence starts from the pretrained model: B's first entry is the tracker's own
    # reset away from A's trained weights, before any frame of B was described.
    assert b["swaps"][0] == {"frame": 1, "version": 0, "digest": pretrained}
    assert all(s["digest"] != pretrained for s in b["swaps"][1:])
    assert b["learner"]["frames"] == 32 and len(b["learner"]["losses"]) == b["learner"]["batches"]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"SEQ-A", "SEQ-B"}


@pytest.mark.parametrize("fault", ["KILL", "STOP"])
def test_tracker_survives_its_learner_at_a_chosen_frame(fault, recorded_run, seq_dir, tmp_path):
    """A learner killed (or stopped) when frame 25 arrives costs the sequence nothing: the
    tracker finishes it with the weights it uses, says from which frame learning stopped, and
    applies exactly the weights an uninterrupted run applies up to the fault."""
    endpoint = f"ipc://{tmp_path}/l.sock"
    learner = subprocess.Popen([sys.executable, "-m", "learner_proc", "--endpoint", endpoint,
                                "--threads", "1", "--precision", "fp32",
                                "--fault-at-frame", f"25:{fault}"], env=env(),
                               stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        tracker = subprocess.run(
            [sys.executable, "-m", "tracker_proc", "--seq", str(seq_dir), "--out",
             str(tmp_path), "--endpoint", endpoint, "--threads", "1", *PAPER_FP32],
            env=env(), capture_output=True, text=True, timeout=300)
        assert tracker.returncode == 0, tracker.stderr
        assert tracker.stderr.count("learner lost") == 1  # logged once
        assert time.monotonic() - t0 < 120  # a stall is noticed within the heartbeat timeout
    finally:
        learner.kill()
        learner.wait()
    report, whole = run_json(tmp_path), run_json(recorded_run)
    assert report["frames"] == SEQ_ARGS["num_frames"] and report["learner"] is None
    assert 25 <= report["learning_stopped_at"] <= SEQ_ARGS["num_frames"]
    assert report["learner_lost"]
    assert report["sent"] + report["dropped"] == report["frames"] and report["dropped"] > 0
    # Up to the fault the run is the uninterrupted one: the same swaps, the same rows.
    assert report["swaps"] == whole["swaps"][:len(report["swaps"])]
    name = f"{SEQ_ARGS['name']}.txt"
    rows = [r for r in (tmp_path / name).read_text().splitlines() if int(r.split(",")[0]) < 25]
    want = [r for r in (recorded_run / name).read_text().splitlines()
            if int(r.split(",")[0]) < 25]
    assert rows == want and rows
