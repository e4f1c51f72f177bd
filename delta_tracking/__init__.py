"""DELTA: multi-object tracking whose appearance descriptor learns online, by self-labelled
triplets, while it tracks.

    from delta_tracking import Tracker

    with Tracker() as tracker:                       # the hybrid tracker, learning
        for frame in frames:                         # H x W x 3 uint8, BGR
            dets = my_detector(frame)                # (N, 4|5|6) x1, y1, x2, y2[, score[, class]]
            tracks = tracker.update(dets, frame)     # (M, 8) x1, y1, x2, y2, id, score, class, det
        rows = tracker.results()                     # the end-of-sequence rows, smoothed

:class:`Tracker` is the loop's end; :class:`Learner` a learner process several trackers share;
:class:`HybridConfig` and :class:`TrackerConfig` the hybrid tracker's and the paper's rules;
:func:`make_detector` the built-in person detectors. ``delta-track`` (``launch.py``) runs the
same on MOTChallenge folders, videos and cameras, ``delta-learner`` a learner service.
"""

from __future__ import annotations

from delta_tracking.learner import Learner
from delta_tracking.tracker import RESULT_COLUMNS, TRACK_COLUMNS, Tracker
from shared.config import HybridConfig, TrackerConfig

__all__ = ["RESULT_COLUMNS", "TRACK_COLUMNS", "HybridConfig", "Learner", "Tracker",
           "TrackerConfig", "make_detector"]


def make_detector(name: str = "motion", min_person: float | None = None, device: str = "cpu",
                  weights: str | None = None, rgb: bool = False):
    """A built-in person detector (``"motion"``, ``"hog"`` or ``"torchvision"``; ``launch.py``'s
    ``--detector``) as a function from a frame (BGR; ``rgb=True``: RGB) to the ``(N, 5)``
    ``x1, y1, x2, y2, score`` rows :meth:`Tracker.update` takes (score -1: none)."""
    import cv2
    import numpy as np

    from delta_tracking.tracker import mot_to_xyxy
    from tracker_proc.sources.detectors import make_detector as make

    detect = make(name, min_person, device, weights)

    def detector(frame):
        image = frame if rgb else cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        mot = detect(image)
        return np.column_stack([mot_to_xyxy(mot[:, :4]), mot[:, 4]])

    return detector
