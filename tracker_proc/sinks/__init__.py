"""What a run writes as it goes, one room each behind one interface (:class:`Sink`):

- :mod:`tracker_proc.sinks.online`: each frame's online rows, appended as they are decided;
- :mod:`tracker_proc.sinks.annotate`: the frames with their tracks drawn, to an MP4 or PNGs;
- :mod:`tracker_proc.sinks.plots`: what the learner did, as pictures, once the sequence ends;
- :mod:`tracker_proc.sinks.recording`: every message on the wire (called by the learner link).

The end-of-sequence results (``SEQ.txt``, :func:`tracker_proc.motformat.write_results`), the
metrics and ``run.json`` are the loop's own (:mod:`tracker_proc.run`). Sinks only look: nothing
they do changes the results.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


@dataclass
class FrameView:
    """One tracked frame, as the loop hands it to its sinks.

    Attributes
    ----------
    frame : 1-based frame number
    image : (H, W, 3) uint8 RGB
    boxes : (N, 4) 1-based ``x, y, w, h`` of the frame's detections that were described
    ids : (N,) the id of the confirmed track each joined (0: none, or one not confirmed yet)
    online : (M, 6) the frame's online rows, ``x, y, w, h, id, detection`` (``FrameTracks``)
    costs : (K,) cosine costs of the frame's matches (track to detection), as gated
    fps : the tracker's frames per second so far
    version : learner model version in use (0: pretrained)
    steps : learner optimisation steps in the weights in use, since the sequence began
    """

    frame: int
    image: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray
    online: np.ndarray
    costs: np.ndarray
    fps: float
    version: int
    steps: int


class Sink(Protocol):
    """Gets every tracked frame, then the end of the sequence."""

    def on_frame(self, view: FrameView) -> None:
        ...

    def close(self, report: Any | None) -> None:
        """The sequence ended: ``report`` is its :class:`~tracker_proc.run.SequenceReport`
        once its files are written, None when the run failed or was stopped (whatever was
        written so far is kept)."""
        ...
