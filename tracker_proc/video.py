"""Video files and cameras as sequences: the interface of :class:`tracker_proc.motio.Sequence`
(``name``, ``num_frames``, ``gt_path``, ``info``, ``read_frame``, ``frame_detections``) over
``cv2.VideoCapture``.

A video has no random access: frames are decoded in order, 1, 2, 3 ..., and asking for any other
frame is an error. Detections come from a MOT-format file, or from a built-in detector
(:mod:`tracker_proc.detector`) run on each frame as it is decoded.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from tracker_proc.detector import DETECTORS, Detector
from tracker_proc.motio import MotFormatError, SequenceInfo, load_detections, read_mot_file

UNBOUNDED = sys.maxsize  # num_frames of a camera: it runs until stopped


def source_name(source: str | int) -> str:
    """The name a video's or camera's outputs take: the file's stem, or ``camera<N>``."""
    return f"camera{source}" if isinstance(source, int) else Path(source).stem


def video_sources(args: argparse.Namespace) -> list[str | int]:
    """The ``--video`` files, then the ``--camera``, in the order they are tracked."""
    return [*(args.video or []), *([] if args.camera is None else [args.camera])]


class VideoSequence:
    """A video file or camera, decoded in order.

    Parameters
    ----------
    source : a file path (anything OpenCV reads) or a camera index
    detections : frame -> ``(N, 5)`` rows (from a ``--det`` file), or None to run ``detector``
    detector : called on every frame's RGB image when ``detections`` is None
    gt_path : ground truth in MOT format, if any
    gt : its rows (:func:`~tracker_proc.motio.read_mot_file`); default: read from ``gt_path``
    skipped, notes : what vetting the ``--det`` file left out, and its warnings
        (:func:`~tracker_proc.motio.load_detections`), as :class:`~tracker_proc.motio.Sequence`
    name : default: the file's stem, or ``camera<N>``

    Attributes
    ----------
    live : True for a camera: its length is unknown, and Ctrl-C ends it like the end of a file
    detects : True when a detector runs (its time is a stage of its own)
    """

    def __init__(self, source: str | int, detections: dict[int, np.ndarray] | None = None,
                 detector: Detector | None = None, gt_path: Path | None = None,
                 name: str | None = None, gt: np.ndarray | None = None,
                 skipped: dict[str, int] | None = None, notes: list[str] | None = None,
                 ) -> None:
        if detections is None and detector is None:
            raise ValueError("a video needs detections or a detector")
        self.source = source
        self.live = isinstance(source, int)
        self.cap = cv2.VideoCapture(source)
        where = f"camera {source}" if self.live else str(source)
        if not self.cap.isOpened():
            raise MotFormatError(f"{where}: OpenCV cannot open it")
        count = 0 if self.live else int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.info = SequenceInfo(
            name=name or source_name(source),
            im_dir="", frame_rate=fps if 0 < fps < 1000 else 30.0,
            # Containers may not know their length (count 0): read until the stream ends.
            length=count if count > 0 else UNBOUNDED,
            width=int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), im_ext="")
        self.where = where
        self.detections = detections
        self.detector = detector
        self.detects = detections is None
        self.gt_path = gt_path
        self.gt = gt if gt is not None or gt_path is None else read_mot_file(gt_path)
        self.skipped, self.notes = dict(skipped or {}), list(notes or [])
        self._next = 1
        self._image: np.ndarray | None = None

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def num_frames(self) -> int:
        return self.info.length

    def read_frame(self, frame: int) -> np.ndarray | None:
        """Frame ``frame`` (the one after the last read) as RGB uint8, or None when the stream
        has ended (a file's frame count is the container's estimate, a camera may close)."""
        if frame != self._next:
            raise MotFormatError(f"{self.where}: frame {frame} asked for after frame "
                                 f"{self._next - 1}; a video is read in order")
        ok, image = self.cap.read()
        if not ok or image is None:
            self._image = None
            return None
        self._next += 1
        self._image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return self._image

    def frame_detections(self, frame: int) -> np.ndarray:
        """The frame's ``(N, 5)`` detections: from the file, or the detector's on the frame
        just read."""
        if self.detections is not None:
            return self.detections.get(frame, np.zeros((0, 5), dtype=np.float64))
        if self._image is None or frame != self._next - 1:
            raise MotFormatError(f"{self.where}: detections of frame {frame} asked for before "
                                 "the frame was read")
        return self.detector(self._image)

    def close(self) -> None:
        self.cap.release()


# ------------------------------------------------------------------ command line


def add_video_args(p: argparse.ArgumentParser) -> None:
    """Flags for video and camera sources, shared by ``python -m tracker_proc`` and
    ``launch.py``."""
    g = p.add_argument_group("video and camera input")
    g.add_argument("--video", nargs="+", action="extend", metavar="FILE",
                   help="video file(s) (anything OpenCV reads), tracked in order after --seq")
    g.add_argument("--camera", type=int, metavar="N",
                   help="camera index N; runs until Ctrl-C (or --max-frames), then writes results")
    g.add_argument("--det", metavar="FILE",
                   help="detections for the (single) video in MOT format; without it the "
                        "built-in --detector runs on every frame")
    g.add_argument("--gt", metavar="FILE", help="ground truth for the (single) video, MOT format")
    g.add_argument("--detector", default="motion", choices=DETECTORS,
                   help="built-in detector: motion (default: background subtraction, static "
                        "cameras, offline), hog (OpenCV 4's HOG people detector), torchvision "
                        "(Faster R-CNN, COCO weights fetched once)")
    g.add_argument("--min-person", type=float, metavar="PX",
                   help="smallest person height to detect, in source pixels (default: motion "
                        "1/24 of the frame height; hog 96, the frame at its own size)")
    g.add_argument("--detector-weights", metavar="PATH",
                   help="local copy of the torchvision detector's .pth")


def video_flags(args: argparse.Namespace) -> list[str]:
    """The video flags of ``args`` as a command line (``launch.py`` passes them on)."""
    flags: list[str] = []
    if args.video:
        flags += ["--video", *(str(Path(v).resolve()) for v in args.video)]
    if args.camera is not None:
        flags += ["--camera", str(args.camera)]
    for opt in ("det", "gt", "detector_weights"):
        if getattr(args, opt):
            flags += [f"--{opt.replace('_', '-')}", str(Path(getattr(args, opt)).resolve())]
    flags += ["--detector", args.detector]
    if args.min_person is not None:
        flags += ["--min-person", str(args.min_person)]
    return flags


def check_video_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the video flags, if anything (for ``parser.error``)."""
    n = len(args.video or []) + (args.camera is not None)
    if (args.det or args.gt) and n != 1:
        return "--det and --gt name the detections of exactly one --video or --camera"
    for opt in ("det", "gt"):
        path = getattr(args, opt)
        if path and not os.path.isfile(path):
            return f"--{opt} {path}: no such file"
    for v in args.video or []:
        if not os.path.isfile(v):
            return f"--video {v}: no such file"
    return None


def open_videos(args: argparse.Namespace, device: str = "cpu",
                log=print) -> list:
    """One opener per ``--video`` and ``--camera``: each returns a fresh :class:`VideoSequence`
    (with a fresh detector, whose state belongs to one stream)."""
    from tracker_proc.detector import make_detector

    # Vetted as a folder's det.txt; the length is unknown (the container's is an estimate), so
    # rows after the last frame are not counted.
    dets, skipped, notes = load_detections(Path(args.det), None) if args.det else (None, {}, [])
    gt_path = Path(args.gt) if args.gt else None
    gt = read_mot_file(gt_path) if gt_path else None  # a malformed line stops before tracking
    sources = video_sources(args)

    def opener(src: str | int):
        def open_one() -> VideoSequence:
            detector = None if dets is not None else make_detector(
                args.detector, args.min_person, device, args.detector_weights, log=log)
            return VideoSequence(src, dets, detector, gt_path, gt=gt, skipped=skipped,
                                 notes=notes)
        return open_one

    return [opener(s) for s in sources]
