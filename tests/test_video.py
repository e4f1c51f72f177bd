"""Video input, the built-in detectors, the annotated video and the plots."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.config import HybridConfig
from shared.weights import load_pretrained
from tools.render_video import render_sequence
from tools.synth import make_sequence
from tracker_proc.boxes import box_iou
from tracker_proc.describer import HotSwapDescriber
from tracker_proc.motformat import MotFormatError, read_mot_file
from tracker_proc.run import track_sequence
from tracker_proc.sinks import FrameView
from tracker_proc.sinks.annotate import Annotator, id_colour
from tracker_proc.sources import detectors as D
from tracker_proc.sources.folder import load_sequence
from tracker_proc.sources.video import VideoSequence

ROOT = Path(__file__).resolve().parents[1]
FRAMES, W, H = 60, 480, 320
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A generated sequence and the same frames as an MP4."""
    root = tmp_path_factory.mktemp("video")
    seq_dir = make_sequence(root / "data", name="synth", num_frames=FRAMES, seed=0)
    video = root / "synth.mp4"
    assert render_sequence(seq_dir, video) == FRAMES
    return seq_dir, video


def test_video_is_read_in_order_and_ends(synth):
    seq_dir, video = synth
    seq = VideoSequence(str(video), detections={}, gt_path=None)
    assert (seq.name, seq.num_frames, seq.info.width, seq.info.height) == ("synth", FRAMES, W, H)
    ref = load_sequence(seq_dir).read_frame(1)
    first = seq.read_frame(1)
    assert first.shape == ref.shape and first.dtype == np.uint8
    # mp4v is lossy, but it is the same picture (RGB order kept).
    assert np.abs(first.astype(int) - ref.astype(int)).mean() < 8
    with pytest.raises(MotFormatError, match="read in order"):
        seq.read_frame(5)
    for f in range(2, FRAMES + 1):
        assert seq.read_frame(f) is not None
    assert seq.read_frame(FRAMES + 1) is None  # the end of the stream, not an error
    seq.close()


def test_motion_detector_finds_the_moving_figures(synth):
    seq_dir, video = synth
    gt = read_mot_file(seq_dir / "gt" / "gt.txt")
    seq = VideoSequence(str(video), detector=D.MotionDetector())
    hits = total = 0
    for f in range(1, FRAMES + 1):
        seq.read_frame(f)
        dets = seq.frame_detections(f)
        assert dets.shape[1] == 5 and dets.dtype == np.float64
        if f <= D.MOTION_WARMUP:
            assert len(dets) == 0  # the background model is still learning
            continue
        assert (dets[:, :2] >= 1).all() and (dets[:, 0] + dets[:, 2] <= W + 1).all()
        assert (dets[:, 4] == -1).all()  # a blob's fill is not a probability: no score
        g = gt[gt[:, 0] == f][:, 2:6]
        total += len(g)
        if len(g) and len(dets):
            hits += int((box_iou(g, dets[:, :4]).max(axis=1) >= 0.5).sum())
    # Measured 0.64 on these figures (0.63 on PETS09); chance is near 0.
    assert hits / total > 0.4


def test_hog_needs_opencv4(monkeypatch):
    monkeypatch.delattr(cv2, "HOGDescriptor", raising=False)
    with pytest.raises(D.DetectorError, match=r"HOGDescriptor.*--detector motion"):
        D.make_detector("hog")


@pytest.mark.skipif(not hasattr(cv2, "HOGDescriptor"), reason="OpenCV 5 has no HOG detector")
def test_hog_boxes_are_people_inside_the_window(synth):
    _, video = synth
    seq = VideoSequence(str(video), detector=D.HogDetector(64))
    image = seq.read_frame(1)
    dets = seq.frame_detections(1)
    assert dets.shape[1] == 5 and image.shape == (H, W, 3)
    assert (dets[:, 4] == -1).all()  # an SVM margin is not a probability: no score


def test_torchvision_detector_without_weights_says_what_to_do(monkeypatch, tmp_path):
    import shared.weights as W_

    def offline(url, workdir):
        raise OSError("network unreachable")

    monkeypatch.setattr(W_, "download_torchvision_file", offline)
    with pytest.raises(D.DetectorError) as err:
        D.load_detection_weights(cache_dir=tmp_path)
    msg = str(err.value)
    assert "network unreachable" in msg and "--detector-weights" in msg and "not present" in msg


def test_torchvision_detector_returns_person_rows():
    from torchvision.models import detection

    state = detection.fasterrcnn_mobilenet_v3_large_fpn(
        weights=None, weights_backbone=None, num_classes=91).state_dict()
    det = D.TorchvisionDetector(state=state, score=0.0)
    det.model.transform.min_size, det.model.transform.max_size = (120,), 160  # fast, same code
    rows = det(np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8))
    assert rows.ndim == 2 and rows.shape[1] == 5  # untrained: any count, the layout is fixed


def _view(frame, boxes, ids):
    """Detection ``d`` with id ``ids[d]`` > 0 is an online row with the detection's box."""
    boxes = np.asarray(boxes, float)
    online = np.array([[*boxes[d], i, d] for d, i in enumerate(ids) if i]).reshape(-1, 6)
    return FrameView(frame, np.full((H, W, 3), 90, np.uint8), boxes, np.asarray(ids), online,
                     np.zeros(len(ids)), 7.5, 3, 2)


def test_annotated_video_has_every_frame(tmp_path):
    sink = Annotator(tmp_path / "a.mp4", tmp_path / "png", fps=10)
    for f in range(1, 21):
        sink.on_frame(_view(f, [[10 + 3 * f, 20, 40, 90], [300, 100, 50, 120]], [1, 2]))
    sink.close(None)
    cap = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    count = 0
    while cap.read()[0]:
        count += 1
    assert (count, size) == (20, (W, H))
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in pngs[:2]] == ["000001.png", "000002.png"] and len(pngs) == 20
    # A reported track is drawn in its own colour, with a trail and its id; a detection of no
    # reported track thin, in grey.
    last = cv2.imread(str(pngs[-1]))
    assert (last == id_colour(1)).all(axis=2).sum() > 100
    assert id_colour(1) != id_colour(2)
    sink = Annotator(None, tmp_path / "thin", fps=10)
    sink.on_frame(_view(1, [[10, 20, 40, 90]], [0]))
    img = cv2.imread(str(tmp_path / "thin" / "000001.png"))
    assert not (img == id_colour(1)).all(axis=2).any()
    assert (img == (160, 160, 160)).all(axis=2).sum() > 100


def test_a_live_source_stops_on_ctrl_c_with_results(synth, tmp_path):
    seq_dir, _ = synth
    seq = load_sequence(seq_dir)
    read = seq.read_frame

    def interrupted(frame):
        if frame == 15:
            raise KeyboardInterrupt
        return read(frame)

    seq.read_frame = interrupted
    seq.live = True
    describer = HotSwapDescriber("alexnet3", load_pretrained("alexnet3", log=lambda _m: None))
    # Every confirmed track reported: 14 frames at 30 frames/s are under report_min_s.
    report = track_sequence(seq, describer, tmp_path, progress=False,
                            config=HybridConfig(report_min_s=0))
    assert report.frames == 14
    rows = read_mot_file(tmp_path / f"{seq.name}.txt")
    assert len(rows) and rows[:, 0].max() <= 14
    assert json.loads((tmp_path / f"{seq.name}.run.json").read_text())["frames"] == 14
    assert not (tmp_path / f"{seq.name}.partial.txt").exists()


def test_video_run_with_detector_writes_results_video_and_plots(synth, tmp_path):
    pytest.importorskip("matplotlib")
    seq_dir, video = synth
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "tracker_proc", "--video", str(video), "--gt",
         str(seq_dir / "gt" / "gt.txt"), "--out", str(out), "--save-video", str(out / "a.mp4"),
         "--plots", "--max-frames", "30", "--threads", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "synth.run.json").read_text())
    assert report["frames"] == 30 and report["detections"] > 0
    assert {"decode", "detect", "crop", "describe", "associate", "sinks"} <= set(
        report["stage_ms"])
    assert report["metrics"]["GT_Dets"] > 0 and (out / "synth.txt").exists()
    cap = cv2.VideoCapture(str(out / "a.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    for name in ("synth.learning.png", "synth.metrics.png"):
        assert (out / name).read_bytes()[:8] == PNG


def test_plots_of_a_learning_run(tmp_path):
    pytest.importorskip("matplotlib")
    from tracker_proc.sinks.plots import cost_split, learning_figure, read_trace

    trace = tmp_path / "trace.jsonl"
    trace.write_text("".join(json.dumps({"stream": "s", "seq": "A", "frame": f,
                                         "triplets": f % 3, "loss": None}) + "\n"
                             for f in range(1, 50)) + '{"torn')
    triplets = read_trace(trace, "A", "s")
    assert len(triplets) == 49 and triplets[4] == 1 and read_trace(trace, "B") == {}
    costs = {f: np.full(2, 0.5 - f / 100) for f in range(1, 51)}
    first, last = cost_split(costs)
    assert len(first) == len(last) == 20 and first.mean() > last.mean()
    report = {"sequence": "A", "frames": 50, "learner": {"losses": [0.3, 0.2, 0.25],
                                                         "triplets": 49, "batches": 3},
              "swaps": [{"frame": 30, "version": 2}, {"frame": 40, "version": 4}]}
    learning_figure(report, costs, triplets, tmp_path / "A.learning.png")
    assert (tmp_path / "A.learning.png").read_bytes()[:8] == PNG


def test_launch_passes_the_video_flags_on(synth, tmp_path):
    from delta_tracking import launch
    from tracker_proc.options import output_flags, video_flags

    seq_dir, video = synth
    det = str(seq_dir / "det" / "det.txt")
    args = launch.parse_args(["--video", str(video), "--det", det, "--save-video",
                              str(tmp_path / "a.mp4"), "--plots", "--detector", "hog"])
    flags = video_flags(args) + output_flags(args)
    assert flags[flags.index("--det") + 1] == str(Path(det).resolve())
    assert {"--video", "--save-video", "--plots", "--detector", "hog"} <= set(flags)
    with pytest.raises(SystemExit):  # --det names one video's detections
        launch.parse_args(["--video", str(video), str(video), "--det", det])
    with pytest.raises(SystemExit):
        launch.parse_args(["--video", str(tmp_path / "missing.mp4")])


def _video_args(video, **kw):
    import argparse

    return argparse.Namespace(**{"video": [str(video)], "camera": None, "det": None, "gt": None,
                                 "detector": "motion", "min_person": None,
                                 "detector_weights": None, **kw})


def test_a_malformed_gt_of_a_video_stops_before_tracking(synth, tmp_path):
    from tracker_proc.options import open_videos

    _, video = synth
    gt = tmp_path / "gt.txt"
    gt.write_text("1,1,10,10,20,40,1,1,1\n2,1,10,oops,20,40,1,1,1\n")
    with pytest.raises(MotFormatError, match=rf"{gt}:2: not a number"):
        open_videos(_video_args(video, gt=str(gt)))


def test_an_unwritable_video_path_stops_before_tracking(synth, tmp_path):
    from tracker_proc.sinks.annotate import OutputError

    seq_dir, _ = synth
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match=r"file/a.mp4: cannot create its folder"):
        Annotator(tmp_path / "file" / "a.mp4")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq_dir), "--out", str(out),
         "--save-video", str(tmp_path / "annotated"), "--threads", "1", "--device", "cpu"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"error: {tmp_path / 'annotated'}: OpenCV cannot write an mp4v video" in proc.stderr
    assert not (out / "synth.txt").exists() and not (out / "synth.partial.txt").exists()
    assert not list(tmp_path.glob(".*probe*"))


def test_a_truncated_video_file_is_warned_and_recorded(tmp_path, capsys):
    path = tmp_path / "cut.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    rng = np.random.default_rng(0)
    for _ in range(50):
        writer.write(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    writer.release()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    seq = VideoSequence(str(path), detections={})
    assert seq.num_frames == 50  # the header still says 50
    describer = HotSwapDescriber("alexnet3", load_pretrained("alexnet3", log=lambda _m: None))
    report = track_sequence(seq, describer, tmp_path / "out", progress=False)
    seq.close()
    assert 0 < report.frames < 50 and report.frames_expected == 50
    saved = json.loads((tmp_path / "out" / "cut.run.json").read_text())
    assert (saved["frames"], saved["frames_expected"]) == (report.frames, 50)
    err = capsys.readouterr().err
    assert f"{path}: the stream ended after frame {report.frames}, before the 50 frames" in err


def test_a_videos_det_file_is_vetted_as_a_folders(synth, tmp_path):
    from tracker_proc.options import open_videos

    _, video = synth
    det = tmp_path / "det.txt"
    det.write_text("2,-1,10,10,20,40,0.9\n1,-1,10,10,20,40,0.9\n1,-1,30,10,-5,40,0.9\n"
                   "900,-1,10,10,20,40,0.9\n")
    seq = open_videos(_video_args(video, det=str(det)))[0]()
    assert seq.skipped == {"invalid_boxes": 1}  # frame 900: kept (the length is an estimate)
    assert len(seq.notes) == 2
    assert seq.notes[0].startswith(f"{det}:2: frame 1 after frame 2: rows are out of frame order")
    assert seq.notes[1].startswith(f"{det}:3: a box of zero or negative size (w -5, h 40)")
    assert len(seq.frame_detections(1)) == 1 and len(seq.frame_detections(900)) == 1
    seq.close()


def test_two_sources_of_one_name_are_refused_before_tracking(synth, tmp_path):
    import shutil

    from tracker_proc.__main__ import duplicate_name

    seq_dir, video = synth
    (tmp_path / "day2").mkdir()
    other = tmp_path / "day2" / video.name
    shutil.copy(video, other)
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "tracker_proc", "--video", str(video), str(other), "--out",
         str(out), "--threads", "1", "--device", "cpu"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert f"error: {video} and {other} are both named 'synth'" in proc.stderr
    assert not out.exists() or not list(out.iterdir())
    # A folder whose seqinfo.ini names it like a video (seqinfo's name, not the folder's).
    from tracker_proc.sources.folder import sequence_name
    assert sequence_name(seq_dir) == "synth"
    assert "are both named 'synth'" in duplicate_name([("synth", str(seq_dir)),
                                                       ("synth", str(video))])
    assert duplicate_name([("a", "x"), ("b", "y")]) is None


def test_a_missing_detector_fails_before_the_first_sequence(synth, tmp_path):
    import shutil

    seq_dir, video = synth
    video = Path(shutil.copy(video, tmp_path / "clip.mp4"))  # a name of its own
    out = tmp_path / "out"
    missing = tmp_path / "none.pth"
    proc = subprocess.run(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq_dir), "--video", str(video),
         "--detector", "torchvision", "--detector-weights", str(missing), "--out", str(out),
         "--threads", "1", "--device", "cpu"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"error: --detector-weights {missing}: no such file" in proc.stderr
    assert not (out / "synth.txt").exists()  # the folder before the video was not tracked
