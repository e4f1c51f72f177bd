import numpy as np
import pytest

from tools.synth import make_sequence
from tracker_proc.motformat import (
    MotFormatError,
    has_raw_scores,
    load_detections,
    read_mot_file,
    write_results,
)
from tracker_proc.patches import box_pixels, crop_patches
from tracker_proc.sources.folder import find_sequences, load_sequence


def test_read_mot_file_pads_and_parses(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("1,1,10,20,30,40,1,-1,-1,-1\n\n2, 3, 1.5, 2.5, 3, 4, 0, 1, 0.5\n")
    rows = read_mot_file(p)
    assert rows.shape == (2, 10)
    np.testing.assert_allclose(rows[1], [2, 3, 1.5, 2.5, 3, 4, 0, 1, 0.5, -1])


@pytest.mark.parametrize("line,match", [
    ("1,1,10,20", "expected 6 to 10"),
    ("1,1,10,20,abc,40,1", "not a number"),
    ("0,1,10,20,30,40,1", "positive integer"),
    ("1.5,1,10,20,30,40,1", "positive integer"),
    ("1,1,10,20,nan,40,1", "non-finite"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, match):
    p = tmp_path / "det.txt"
    p.write_text("1,-1,1,1,10,10,0.9,-1,-1,-1\n" + line + "\n")
    with pytest.raises(MotFormatError, match=match) as exc:
        read_mot_file(p)
    assert f"{p}:2:" in str(exc.value)


def test_load_sequence_and_unreadable_frame(tmp_path):
    root = make_sequence(tmp_path, num_frames=5, num_objects=2)
    seq = load_sequence(root)
    assert seq.num_frames == 5 and seq.gt_path is not None
    assert seq.read_frame(1).shape == (320, 480, 3)
    assert seq.frame_detections(99).shape == (0, 5)
    seq.frame_path(3).write_bytes(b"not a jpeg")
    with pytest.raises(MotFormatError, match=r"000003\.jpg: frame 3"):
        seq.read_frame(3)
    assert find_sequences([tmp_path]) == [root]
    with pytest.raises(MotFormatError, match="no such folder"):
        find_sequences([tmp_path / "missing"])


@pytest.mark.parametrize("scores,raw", [
    (["0.9", "0.05", "-1", "1"], False),  # probabilities, -1 meaning none
    (["0.9", "0.05", "2.31", "-0.4"], True),  # raw scores, kept for the tracker to calibrate
    (["-1", "-1", "-1", "-1"], False),
])
def test_scores_are_kept_and_raw_ones_noted(tmp_path, scores, raw):
    p = tmp_path / "det.txt"
    p.write_text("".join(f"{f},-1,1,1,10,10,{s},-1,-1,-1\n" for f, s in enumerate(scores, 1)))
    dets, skipped, notes = load_detections(p, None)
    assert [dets[f][0, 4] for f in range(1, 5)] == [float(s) for s in scores] and skipped == {}
    assert has_raw_scores(dets) is raw
    assert notes == ([f"{p}:3: score 2.31 is outside [0, 1] (2 such rows): the file's scores "
                      "are not probabilities; the hybrid tracker calibrates them from its own "
                      "tracks (run.json score_calibration)"] if raw else [])


def test_write_results_is_sorted_and_formatted(tmp_path):
    p = tmp_path / "r.txt"
    write_results(p, [(2, 1, 1, 2, 3, 4), (1, 5, 1.234, 2, 3, 4), (1, 2, 0, 0, 1, 1)])
    assert p.read_text().splitlines() == [
        "1,2,0.00,0.00,1.00,1.00,1,-1,-1,-1",
        "1,5,1.23,2.00,3.00,4.00,1,-1,-1,-1",
        "2,1,1.00,2.00,3.00,4.00,1,-1,-1,-1",
    ]



def test_write_results_is_durable_and_its_temporary_unique(tmp_path, monkeypatch):
    import os

    synced = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or fsync(fd))
    p = tmp_path / "r.txt"
    (tmp_path / "r.txt.tmp").mkdir()  # another writer's temporary under the old fixed name
    write_results(p, [(1, 2, 0, 0, 1, 1)])
    assert p.read_text() == "1,2,0.00,0.00,1.00,1.00,1,-1,-1,-1\n"
    assert synced  # flushed to disk before the rename (shared.files.atomic_write)


def test_boxes_are_one_based_and_clipped():
    assert box_pixels(np.array([1, 1, 10, 5]), 100, 100) == (0, 0, 10, 5)
    assert box_pixels(np.array([-20, 90, 30, 30]), 100, 100) == (0, 89, 9, 100)
    assert box_pixels(np.array([150, 10, 10, 10]), 100, 100) is None
    assert box_pixels(np.array([10, 10, 0, 10]), 100, 100) is None


def test_crop_patches_skips_empty_boxes():
    image = np.zeros((50, 60, 3), dtype=np.uint8)
    image[0:10, 0:10] = 255
    boxes = np.array([[1, 1, 10, 10, 1], [100, 100, 5, 5, 1], [5, 5, 20, 20, 1]])
    patches, kept = crop_patches(image, boxes, 16)
    assert patches.shape == (2, 16, 16, 3) and kept.tolist() == [0, 2]
    assert patches[0].min() == 255
