"""Where frames and detections come from, one room each behind one interface (:class:`Source`):

- :mod:`tracker_proc.sources.folder`: MOTChallenge sequence folders (``img1/``, ``det.txt``);
- :mod:`tracker_proc.sources.video`: video files and cameras, with detections from a file or
  from a built-in detector (:mod:`tracker_proc.sources.detectors`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np


@dataclass
class SequenceInfo:
    """What a source says of itself: a folder's ``seqinfo.ini`` (or what could be inferred from
    the folder), a video's container."""

    name: str
    im_dir: str = "img1"
    frame_rate: float = 30.0
    length: int = 0
    width: int = 0
    height: int = 0
    im_ext: str = ".jpg"


class Source(Protocol):
    """A sequence of frames and their detections, read in order from frame 1.

    Attributes
    ----------
    name : what its outputs are named after (``OUT/<name>.txt``)
    where : how messages name it (a folder, a file, ``camera 0``)
    info : :class:`SequenceInfo` (frame rate, size, length)
    num_frames : its length (``sys.maxsize`` when unknown: a camera, some containers)
    gt_path, gt : ground truth in MOT format and its rows, if any
    live : a camera: Ctrl-C ends it as the end of a file would
    detects : a built-in detector runs on its frames (timed as a stage of its own)
    random_access : frames may be read in any order (a folder; a video reads in order only)
    skipped, notes : detection rows left out when it was opened, by reason, and its warnings
    raw_scores : its detections' scores are not probabilities (the hybrid tracker calibrates
        them)
    """

    name: str
    where: str
    info: SequenceInfo
    num_frames: int
    gt_path: Path | None
    gt: np.ndarray | None
    live: bool
    detects: bool
    random_access: bool
    skipped: dict[str, int]
    notes: list[str]
    raw_scores: bool

    def read_frame(self, frame: int) -> np.ndarray | None:
        """Frame ``frame`` as an RGB uint8 image, or None when the stream has ended."""
        ...

    def frame_detections(self, frame: int) -> np.ndarray:
        """The frame's ``(N, 5)`` detections: 1-based ``x, y, w, h`` and a score (a probability,
        or -1 for none)."""
        ...

    def close(self) -> None:
        """Let go of what it holds open (a capture device)."""
        ...
