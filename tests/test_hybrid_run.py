"""The hybrid tracker end to end on a generated sequence with an occlusion: where the paper's
tracker breaks the hidden object's identity, the hybrid one keeps it; with learning it swaps
weights, re-describes its memories and stays deterministic."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tools.synth import make_sequence
from tracker_proc.boxes import box_iou
from tracker_proc.motformat import read_mot_file

ROOT = Path(__file__).resolve().parent.parent
NAME = "SYNTH-OCC"
HIDDEN = range(20, 28)  # frames in which one object gets no detection: 8 > the paper's 1 miss

pytestmark = pytest.mark.slow


def _run(*args: str, launcher: str = "tracker_proc") -> subprocess.CompletedProcess:
    cmd = ([sys.executable, "-m", "tracker_proc"] if launcher == "tracker_proc"
           else [sys.executable, str(ROOT / "launch.py")])
    proc = subprocess.run([*cmd, "--precision", "fp32", "--threads", "1", *args],
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def occluded(tmp_path_factory) -> tuple[Path, int]:
    """A clean sequence in which the object seen longest loses its detections in HIDDEN."""
    seq = make_sequence(tmp_path_factory.mktemp("occ"), name=NAME, num_frames=45,
                        num_objects=4, seed=1, det_miss_rate=0.0, false_positive_rate=0.0)
    gt = read_mot_file(seq / "gt" / "gt.txt")
    ids, counts = np.unique(gt[:, 1], return_counts=True)
    hidden = int(ids[np.argmax(counts)])
    det_path = seq / "det" / "det.txt"
    lines = det_path.read_text().splitlines()
    dets = read_mot_file(det_path)
    keep = []
    for row in dets:
        box = gt[(gt[:, 0] == row[0]) & (gt[:, 1] == hidden), 2:6]
        covers = len(box) and box_iou(row[2:6], box)[0, 0] > 0.5
        keep.append(not (int(row[0]) in HIDDEN and covers))
    assert keep.count(False) == len(HIDDEN)
    det_path.write_text("".join(f"{ln}\n" for ln, k in zip(lines, keep, strict=True) if k))
    return seq, hidden


def _ids_of(gt_id: int, seq: Path, results: Path) -> set[int]:
    """Result ids that cover ground-truth object ``gt_id`` (IoU >= 0.5) in any frame."""
    gt = read_mot_file(seq / "gt" / "gt.txt")
    res = read_mot_file(results)
    found = set()
    for frame, _, x, y, w, h in gt[gt[:, 1] == gt_id][:, :6]:
        rows = res[res[:, 0] == frame]
        if len(rows):
            iou = box_iou([x, y, w, h], rows[:, 2:6])[0]
            if iou.max() >= 0.5:
                found.add(int(rows[np.argmax(iou), 1]))
    return found


def test_hybrid_keeps_the_identity_the_paper_tracker_breaks(occluded, tmp_path):
    seq, hidden = occluded
    _run("--seq", str(seq), "--out", str(tmp_path / "paper"), "--tracker", "paper")
    _run("--seq", str(seq), "--out", str(tmp_path / "hybrid"), "--tracker", "hybrid")
    paper = _ids_of(hidden, seq, tmp_path / "paper" / f"{NAME}.txt")
    hybrid = _ids_of(hidden, seq, tmp_path / "hybrid" / f"{NAME}.txt")
    assert len(paper) >= 2, paper  # a new identity after the gap
    assert len(hybrid) == 1, hybrid
    m = json.loads((tmp_path / "hybrid" / f"{NAME}.metrics.json").read_text())
    assert m["IDSW"] == 0
    # The smoothing's noise was fitted to the tracks: run.json says what it came to.
    noise = json.loads((tmp_path / "hybrid" / f"{NAME}.run.json").read_text())["smoothing_noise"]
    assert noise["process_scale"] != 1.0 and noise["measurement_scale"] != 1.0
    assert json.loads((tmp_path / "paper" / f"{NAME}.run.json").read_text())[
        "smoothing_noise"] is None


def test_hybrid_learns_swaps_and_is_deterministic(occluded, tmp_path):
    """Swaps are staged and put in use swap_spread (4 here) frames later, the memory
    re-described in the background meanwhile, and two runs are byte for byte the same; with
    swap_spread 0 the memory is re-described at the swap, before the frame the weights came
    at. (A lag of 2 and a spread of 4: at the defaults, 8 and 8, the first weights come too
    near the end of these 45 frames to be put in use.)"""
    seq, _ = occluded
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        _run("--seq", str(seq), "--out", str(out), "--tracker", "hybrid", "--lag", "2",
             "--hybrid-swap-spread", "4", launcher="launch")
    report = json.loads((outs[0] / f"{NAME}.run.json").read_text())
    swaps = [s for s in report["swaps"] if s["version"] > 0]
    assert swaps  # learned weights in use
    assert all(s["frame"] == s["staged"] + 4 for s in swaps)
    assert report["stage_ms"]["stage"] > 0 and "redescribe" not in report["stage_ms"]
    assert ((outs[0] / f"{NAME}.txt").read_bytes() == (outs[1] / f"{NAME}.txt").read_bytes())
    _run("--seq", str(seq), "--out", str(tmp_path / "c"), "--tracker", "hybrid", "--lag", "2",
         "--hybrid-swap-spread", "0", launcher="launch")
    at_once = json.loads((tmp_path / "c" / f"{NAME}.run.json").read_text())
    assert at_once["stage_ms"]["redescribe"] > 0
    # The same weights came at the same frame: put in use there at once.
    first = next(s for s in at_once["swaps"] if s["version"] > 0)
    assert first["frame"] == swaps[0]["staged"]


def test_the_learner_self_labels_from_confirmed_tracks(occluded, tmp_path):
    """Track labels (the default, --hybrid-label-tracks): the tracker sends its identities
    with the next frame, and the learner makes triplets of them where its own buffers broke
    (the occlusion), deterministic as any run; --no-hybrid-label-tracks sends none."""
    seq, _ = occluded
    outs = [tmp_path / "a", tmp_path / "b"]
    logs = [_run("--seq", str(seq), "--out", str(out), "--tracker", "hybrid",
                 launcher="launch").stderr for out in outs]
    labelled = re.search(r"(\d+) triplets \((\d+) of the tracker's identities\)", logs[0])
    assert labelled and int(labelled[2]) > 0, logs[0][-2000:]
    assert ((outs[0] / f"{NAME}.txt").read_bytes() == (outs[1] / f"{NAME}.txt").read_bytes())
    plain = json.loads((tmp_path / "a" / f"{NAME}.run.json").read_text())
    assert plain["learner"]["triplets"] == int(labelled[1])
    off = _run("--seq", str(seq), "--out", str(tmp_path / "off"), "--tracker", "hybrid",
               "--no-hybrid-label-tracks", launcher="launch").stderr
    assert "triplets" in off and "of the tracker's identities" not in off, off[-2000:]


def test_a_slow_camera_asks_the_learner_for_shorter_buffers(occluded, tmp_path):
    """At 3 frames/s the paper's 19 patches would span 6 s: the hybrid run asks (seq_start's
    buffer_length) for the 8 patches that span its 2.7 s (--hybrid-buffer-s), and the learner
    fills its buffers with that many."""
    seq, _ = occluded
    slow = tmp_path / NAME
    shutil.copytree(seq, slow)
    info = slow / "seqinfo.ini"
    info.write_text(re.sub(r"frameRate=\d+", "frameRate=3", info.read_text()))
    log = _run("--seq", str(slow), "--out", str(tmp_path / "out"), "--tracker", "hybrid",
               launcher="launch").stderr
    assert "from buffers of 8 patches" in log, log[-2000:]
    report = json.loads((tmp_path / "out" / f"{NAME}.run.json").read_text())
    assert report["learner_buffer"] == 8


def test_a_paced_run_redescribes_in_the_wait_for_the_camera(occluded, tmp_path):
    """``--realtime`` with learning: a staged swap is re-described while the loop waits for the
    camera's next frame (``idle_work``), not on a worker thread beside the frames nor on the
    frame's path (``redescribe``)."""
    seq, _ = occluded
    slow = tmp_path / NAME
    shutil.copytree(seq, slow)
    info = slow / "seqinfo.ini"
    # 3 frames/s: 15 s for the learner's first steps to come back, even on a slow CPU in fp32
    info.write_text(re.sub(r"frameRate=\d+", "frameRate=3", info.read_text()))
    _run("--seq", str(slow), "--out", str(tmp_path / "out"), "--tracker", "hybrid",
         "--mode", "async", "--realtime", launcher="launch")
    report = json.loads((tmp_path / "out" / f"{NAME}.run.json").read_text())
    assert [s for s in report["swaps"] if s["version"] > 0]  # learned weights in use
    stages = report["stage_ms"]
    assert stages["idle_work"] > 0 and stages["stage"] > 0
    assert "redescribe" not in stages
