"""Tests of the synthetic sequence generator in :mod:`tools.synth`."""

from __future__ import annotations

import configparser
import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from tools.synth import main, make_sequence
from tracker_proc.boxes import box_iou
from tracker_proc.motformat import read_mot_file
from tracker_proc.sources.folder import load_sequence

W, H, T = 480, 320, 60


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def default_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("synth"))


@pytest.fixture(scope="module")
def gt(default_seq: Path) -> np.ndarray:
    return read_mot_file(default_seq / "gt" / "gt.txt")


@pytest.fixture(scope="module")
def det(default_seq: Path) -> np.ndarray:
    return read_mot_file(default_seq / "det" / "det.txt")


def test_loads_with_motio(default_seq: Path) -> None:
    seq = load_sequence(default_seq)
    assert default_seq.name == "SYNTH-01"
    assert seq.name == "SYNTH-01"
    assert seq.num_frames == T
    assert (seq.info.width, seq.info.height, seq.info.im_ext) == (W, H, ".jpg")
    assert seq.gt_path == default_seq / "gt" / "gt.txt"
    assert seq.read_frame(1).shape == (H, W, 3)
    assert seq.read_frame(T).dtype == np.uint8
    assert sorted(p.name for p in (default_seq / "img1").iterdir()) == [
        f"{i:06d}.jpg" for i in range(1, T + 1)
    ]
    assert set(seq.detections) <= set(range(1, T + 1))


def test_seqinfo_fields(default_seq: Path) -> None:
    parser = configparser.ConfigParser()
    parser.optionxform = str  # keep the camelCase keys as written
    parser.read(default_seq / "seqinfo.ini")
    assert dict(parser["Sequence"]) == {
        "name": "SYNTH-01", "imDir": "img1", "frameRate": "30", "seqLength": str(T),
        "imWidth": str(W), "imHeight": str(H), "imExt": ".jpg",
    }


def test_images_are_jpeg_of_declared_size(default_seq: Path) -> None:
    for i in (1, T // 2, T):
        data = (default_seq / "img1" / f"{i:06d}.jpg").read_bytes()
        assert data[:2] == b"\xff\xd8"
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (H, W, 3)


@pytest.mark.parametrize("which", ["gt", "det"])
def test_boxes_inside_image_and_one_based(which: str, gt: np.ndarray, det: np.ndarray) -> None:
    rows = gt if which == "gt" else det
    assert len(rows) > 0
    x, y, w, h = rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5]
    assert (w > 0).all() and (h > 0).all()
    # 1-based: the box covers pixels x .. x + w - 1, all within 1 .. W.
    assert (x >= 1).all() and (y >= 1).all()
    assert (x + w - 1 <= W + 1e-6).all() and (y + h - 1 <= H + 1e-6).all()
    assert set(np.unique(rows[:, 0]).astype(int)) <= set(range(1, T + 1))


def test_gt_columns(gt: np.ndarray) -> None:
    assert (gt[:, 1] >= 1).all() and (gt[:, 1] == gt[:, 1].astype(int)).all()
    assert (gt[:, 6] == 1).all() and (gt[:, 7:] == -1).all()
    # One box per id per frame.
    pairs = {(int(f), int(i)) for f, i in gt[:, :2]}
    assert len(pairs) == len(gt)


def test_det_columns(det: np.ndarray) -> None:
    assert (det[:, 1] == -1).all() and (det[:, 7:] == -1).all()
    assert (det[:, 6] >= 0.5).all() and (det[:, 6] <= 1.0).all()


def test_detections_track_visible_objects(gt: np.ndarray, det: np.ndarray) -> None:
    n_gt = np.bincount(gt[:, 0].astype(int), minlength=T + 1)[1:]
    n_det = np.bincount(det[:, 0].astype(int), minlength=T + 1)[1:]
    assert np.abs(n_det - n_gt).max() <= 2
    assert 0.85 <= n_det.sum() / n_gt.sum() <= 1.15
    # Most gt boxes have a detection that hugs them (jitter is a couple of pixels).
    matched = 0
    for f, _, *box in gt[:, :6]:
        cands = det[det[:, 0] == f, 2:6]
        matched += bool((box_iou(box, cands) > 0.7).any())
    assert matched / len(gt) >= 0.85


def test_some_objects_cross(gt: np.ndarray) -> None:
    best = 0.0
    for f in np.unique(gt[:, 0]):
        boxes = gt[gt[:, 0] == f, 2:6]
        for a in range(len(boxes)):
            for b in range(a + 1, len(boxes)):
                best = max(best, float(box_iou(boxes[a], boxes[b])[0, 0]))
    assert best > 0.3


def test_births_and_deaths(gt: np.ndarray) -> None:
    ids = np.unique(gt[:, 1]).astype(int)
    assert list(ids) == list(range(1, 6))
    firsts = [gt[gt[:, 1] == i, 0].min() for i in ids]
    lasts = [gt[gt[:, 1] == i, 0].max() for i in ids]
    assert max(firsts) > 1, "no object enters late"
    assert min(lasts) < T, "no object leaves early"


def test_objects_are_told_apart_by_colour(default_seq: Path, gt: np.ndarray) -> None:
    """A crude appearance check: colour histograms of unoccluded crops re-identify every object."""
    def hist(frame: int, box: np.ndarray) -> np.ndarray:
        img = cv2.imread(str(default_seq / "img1" / f"{frame:06d}.jpg"))
        x, y, w, h = (box - [1, 1, 0, 0]).astype(int)
        crop = np.ascontiguousarray(img[y : y + h, x : x + w])
        hst = cv2.calcHist([crop], [0, 1, 2], None, [8, 8, 8], [0, 256] * 3).ravel()
        return hst / hst.sum()

    def clear_frames(oid: int) -> list[int]:
        out = []
        for f, i, *box in gt[:, :6]:
            if i != oid:
                continue
            others = gt[(gt[:, 0] == f) & (gt[:, 1] != oid), 2:6]
            if (box_iou(box, others) == 0).all():
                out.append(int(f))
        return out

    ids = [int(i) for i in np.unique(gt[:, 1])]
    early, late = {}, {}
    for oid in ids:
        frames = clear_frames(oid)
        assert len(frames) >= 2
        for store, f in ((early, frames[0]), (late, frames[-1])):
            row = gt[(gt[:, 0] == f) & (gt[:, 1] == oid)][0]
            store[oid] = hist(f, row[2:6])
    for oid in ids:
        dist = {j: np.abs(early[oid] - late[j]).sum() for j in ids}
        assert min(dist, key=dist.get) == oid


def test_same_seed_is_byte_identical(tmp_path: Path) -> None:
    a = _hashes(make_sequence(tmp_path / "a", num_frames=20))
    b = _hashes(make_sequence(tmp_path / "b", num_frames=20))
    assert len(a) == 20 + 3
    assert a == b


def test_different_seed_differs(tmp_path: Path) -> None:
    a = _hashes(make_sequence(tmp_path / "a", num_frames=20, seed=0))
    b = _hashes(make_sequence(tmp_path / "b", num_frames=20, seed=1))
    assert a.keys() == b.keys()
    for key in ("img1/000001.jpg", "det/det.txt", "gt/gt.txt"):
        assert a[key] != b[key]
    assert a["seqinfo.ini"] == b["seqinfo.ini"]


def test_detection_noise_leaves_images_alone(tmp_path: Path) -> None:
    """The image stream is seeded apart from the detector, so det noise changes only det.txt."""
    a = _hashes(make_sequence(tmp_path / "a", num_frames=10))
    b = _hashes(make_sequence(tmp_path / "b", num_frames=10, det_miss_rate=0.5, box_jitter=5.0))
    assert a["det/det.txt"] != b["det/det.txt"]
    assert {k: v for k, v in a.items() if k != "det/det.txt"} == {
        k: v for k, v in b.items() if k != "det/det.txt"
    }


def test_rerun_with_fewer_frames_leaves_no_stale_images(tmp_path: Path) -> None:
    make_sequence(tmp_path, num_frames=12)
    root = make_sequence(tmp_path, num_frames=5)
    assert len(list((root / "img1").iterdir())) == 5
    assert load_sequence(root).num_frames == 5


def test_other_sizes_and_counts(tmp_path: Path) -> None:
    root = make_sequence(tmp_path, name="S2", num_frames=8, num_objects=2, width=160, height=96,
                         seed=3)
    seq = load_sequence(root)
    assert (seq.name, seq.num_frames, seq.info.width, seq.info.height) == ("S2", 8, 160, 96)
    assert seq.read_frame(8).shape == (96, 160, 3)
    rows = read_mot_file(root / "gt" / "gt.txt")
    assert set(rows[:, 1].astype(int)) == {1, 2}
    assert (rows[:, 2] + rows[:, 4] - 1 <= 160).all() and (rows[:, 3] + rows[:, 5] - 1 <= 96).all()

    empty = make_sequence(tmp_path, name="EMPTY", num_frames=3, num_objects=0)
    assert load_sequence(empty).detections == {}


@pytest.mark.parametrize(
    "kwargs",
    [{"num_frames": 0}, {"num_objects": -1}, {"width": 10}, {"det_miss_rate": 1.5},
     {"false_positive_rate": -0.1}, {"box_jitter": -1.0}],
)
def test_rejects_bad_arguments(tmp_path: Path, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        make_sequence(tmp_path, **kwargs)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path), "--frames", "4", "--objects", "3", "--seed", "5"]) == 0
    root = Path(capsys.readouterr().out.strip())
    assert root == tmp_path / "SYNTH-01"
    assert load_sequence(root).num_frames == 4
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--frames", "0"])
