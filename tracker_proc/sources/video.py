"""Video files and cameras as a :class:`~tracker_proc.sources.Source`, over
``cv2.VideoCapture``.

A video has no random access: frames are decoded in order, 1, 2, 3 ..., and asking for any other
frame is an error. Detections come from a MOT-format file, or from a built-in detector
(:mod:`tracker_proc.sources.detectors`) run on each frame as it is decoded.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from tracker_proc.motformat import MotFormatError, has_raw_scores, read_mot_file
from tracker_proc.sources import SequenceInfo
from tracker_proc.sources.detectors import Detector

UNBOUNDED = sys.maxsize  # num_frames of a camera: it runs until stopped


def source_name(source: str | int) -> str:
    """The name a video's or camera's outputs take: the file's stem, or ``camera<N>``."""
    return f"camera{source}" if isinstance(source, int) else Path(source).stem


class VideoSequence:
    """A video file or camera, decoded in order; a :class:`~tracker_proc.sources.Source`.

    Parameters
    ----------
    source : a file path (anything OpenCV reads) or a camera index
    detections : frame -> ``(N, 5)`` rows (from a ``--det`` file), or None to run ``detector``
    detector : called on every frame's RGB image when ``detections`` is None
    gt_path : ground truth in MOT format, if any
    gt : its rows (:func:`~tracker_proc.motformat.read_mot_file`); default: read from ``gt_path``
    skipped, notes : what vetting the ``--det`` file left out, and its warnings
        (:func:`~tracker_proc.motformat.load_detections`), as a folder's
    name : default: the file's stem, or ``camera<N>``

    Attributes
    ----------
    live : True for a camera: its length is unknown, and Ctrl-C ends it like the end of a file
    detects : True when a detector runs (its time is a stage of its own)
    random_access : False: decoded in order only
    raw_scores : the ``--det`` file's scores are not probabilities
        (:func:`~tracker_proc.motformat.has_raw_scores`); a built-in detector's are
    """

    random_access = False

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
        self.raw_scores = detections is not None and has_raw_scores(detections)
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
