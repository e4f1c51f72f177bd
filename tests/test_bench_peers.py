"""bench_trackers.py --peers and peers.py: what they feed the trackers, without boxmot."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from tracker_proc.motformat import read_mot_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # bench_trackers imports its neighbours


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load("bench_trackers")
peers = _load("peers")


def _det(scores) -> np.ndarray:
    rows = np.full((len(scores), 10), -1.0)
    rows[:, 0] = np.arange(1, len(scores) + 1)
    rows[:, 2:6] = [10, 20, 30, 60]
    rows[:, 6] = scores
    return rows


def test_scores_are_probabilities_only_within_0_1_or_minus_1():
    assert bench.probabilities(_det([0.0, 0.5, 1.0, -1.0]))
    assert not bench.probabilities(_det([0.2, 1.3]))
    assert not bench.probabilities(_det([-0.5, 0.7]))


def test_rescaled_copy_maps_scores_onto_0_1_and_links_the_frames(tmp_path):
    src = tmp_path / "SEQ"
    for d in ("img1", "gt", "det"):
        (src / d).mkdir(parents=True)
    (src / "img1" / "000001.jpg").write_bytes(b"x")
    np.savetxt(src / "det" / "det.txt", _det([-0.5, 69.75, 140.0]), delimiter=",", fmt="%.3f")
    (src / "seqinfo.ini").write_text("[Sequence]\nname=SEQ\n")
    dst = bench.rescaled_copy(src, tmp_path / "copy" / "SEQ")
    np.testing.assert_allclose(read_mot_file(dst / "det" / "det.txt")[:, 6], [0, 0.5, 1])
    assert (dst / "img1").is_symlink() and (dst / "img1" / "000001.jpg").read_bytes() == b"x"
    assert (dst / "seqinfo.ini").read_text() == "[Sequence]\nname=SEQ\n"


def test_post_processing_scaled_or_at_the_papers_frame_counts():
    frames = [*range(1, 11), *range(21, 31)]  # a gap of 10 missing frames
    rows = _det(np.ones(len(frames)))
    rows[:, 0], rows[:, 1] = frames, 1
    assert len(bench.postprocessed(rows, 7.0, "raw")) == 20
    assert len(bench.postprocessed(rows, 7.0, "LI")) == 20  # 7 frames/s: 4 frames at most
    assert len(bench.postprocessed(rows, 7.0, "LI@30")) == 30  # 18 frames at most
    assert len(bench.postprocessed(rows, 7.0, "GSI@30")) == 30


def test_peers_get_corner_boxes_and_only_the_options_they_take():
    boxes = peers.as_xyxy(_det([0.9]))
    np.testing.assert_allclose(boxes, [[10, 20, 40, 80, 0.9, 0]], rtol=1e-6)
    assert peers.options("bytetrack", 7.0) == {"frame_rate": 7.0}
    assert peers.options("botsort", 7.0) == {"frame_rate": 7.0, "use_embeddings": False}
    assert peers.options("ocsort", 7.0) == {}
    assert peers.options("deepocsort", 7.0) == {"use_embeddings": False}


def test_precision_reaches_every_own_run(tmp_path, monkeypatch):
    seq = tmp_path / "SEQ"
    (seq / "det").mkdir(parents=True)
    np.savetxt(seq / "det" / "det.txt", _det([0.9]), delimiter=",", fmt="%.3f")
    flags_run = []

    def fake_run(seq_dir, out, flags, name=None):
        flags_run.append(flags)
        return {"metrics": dict.fromkeys(("MOTA", "IDF1", "HOTA", "IDSW", "FP", "FN"), 0),
                "frame_ms": {}, "stage_ms": {}, "fps": 0.0}

    monkeypatch.setattr(bench, "run", fake_run)
    monkeypatch.setattr(sys, "argv", ["bench_trackers.py", "--seq", str(seq), "--out",
                                      str(tmp_path / "out"), "--precision", "fp32"])
    assert bench.main() == 0
    assert len(flags_run) == len(bench.ROWS)
    assert all(f[-2:] == ["--precision", "fp32"] for f in flags_run)
    flags_run.clear()
    monkeypatch.setattr(sys, "argv", ["bench_trackers.py", "--seq", str(seq), "--out",
                                      str(tmp_path / "out")])
    assert bench.main() == 0
    assert not any("--precision" in f for f in flags_run)  # launch.py's own default
