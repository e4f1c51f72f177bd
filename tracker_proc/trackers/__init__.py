"""Association rules, one room each behind one interface (:class:`OnlineTracker`):

- :mod:`tracker_proc.trackers.paper`: the paper's appearance-only rules;
- :mod:`tracker_proc.trackers.hybrid`: the same descriptor with motion, occlusion handling and
  re-identification (with its parts: :mod:`.kalman`, :mod:`.noise_fit`, :mod:`.appearance`).

:mod:`.association` (Hungarian matching and gating) serves both. The loop
(:mod:`tracker_proc.run`), the library (:mod:`delta_tracking`) and every output deal with an
:class:`OnlineTracker` and never ask which one they hold.

Ids count objects: a track gets its id when it is *confirmed* (the paper's: its
``min_length``-th patch, the length below which its tracks are erased; the hybrid's:
``min_hits`` matches in a row), so the ids of a sequence run 1, 2, 3 ... in the order tracks
were confirmed, in the online rows, the results and the annotated frames alike. A track not
confirmed yet has id 0 and is never reported.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple, Protocol

import numpy as np

from shared.config import HybridConfig, TrackerConfig

Row = tuple[int, int, float, float, float, float]  # frame, id, x, y, w, h (1-based MOT box)
ONLINE_COLUMNS = ("x", "y", "w", "h", "id", "det")  # FrameTracks.online


class FrameTracks(NamedTuple):
    """What a tracker decided in one frame.

    Attributes
    ----------
    ids : (N,) int64
        Per detection, the id of the confirmed track it joined; 0 for one that joined a track
        not confirmed yet, or none.
    online : (M, 6) float64
        The frame's online rows, one per confirmed track matched in it that the tracker
        reports (the hybrid's: matched often enough so far, ``report_match_share``): its box
        ``x, y, w, h`` (1-based, as MOT files give them) as known now, its id and the index of
        its detection.
        Causal: later frames never change them (the results may, e.g. by smoothing).
    costs : (K,) float64
        Appearance cost of each match of the frame (for plots; never fed back).
    labels : list of int, or None
        Per detection, the identity the learner may self-label its patch with (0: none), or
        None when the tracker gives the learner none (PROTOCOL.md §4).
    """

    ids: np.ndarray
    online: np.ndarray
    costs: np.ndarray
    labels: list[int] | None = None


def frame_tracks(n: int, rows: list[tuple[np.ndarray, int, int]], ids: list[int],
                 costs: list[float], labels: list[int] | None = None) -> FrameTracks:
    """A :class:`FrameTracks` from per-detection ``ids`` and the online ``rows`` as
    ``(box, id, detection index)``, in detection order."""
    rows = sorted(rows, key=lambda r: r[2])
    online = np.array([[*map(float, box[:4]), tid, det] for box, tid, det in rows],
                      dtype=np.float64).reshape(-1, len(ONLINE_COLUMNS))
    return FrameTracks(np.asarray(ids, dtype=np.int64).reshape(n),
                       online, np.asarray(costs, dtype=np.float64), labels)


class OnlineTracker(Protocol):
    """What the loop needs of a tracker: associate a frame, say what a weight swap makes stale
    and take it back re-described, and give the end-of-sequence results."""

    def update(self, frame: int, boxes: np.ndarray, descriptors: np.ndarray,
               patches: np.ndarray, scores: np.ndarray | None = None) -> FrameTracks:
        """Associate frame ``frame`` (numbered 1, 2, 3 ...): ``(N, 4)`` 1-based ``x, y, w, h``
        boxes, their unit descriptors and patches, and scores (a probability, or outside
        ``[0, 1]`` for none)."""
        ...

    def kept(self, lasting: int = 0) -> tuple[list[int], list[np.ndarray]]:
        """The keys and patches of every descriptor the tracker keeps to compare detections
        with: what a weight swap makes stale. A key names one kept patch for as long as it is
        kept (keys grow with every patch kept). ``lasting``: only those it will still keep
        after that many more updates, whatever they bring (what a swap put in use then needs
        re-described)."""
        ...

    def refresh(self, descriptors: Mapping[int, np.ndarray]) -> None:
        """Put descriptors under new weights in place, by key (a kept one not given stays as
        it is), so that tracks and detections are compared in one descriptor space."""
        ...

    def results(self, final: bool = True) -> list[Row]:
        """The rows of every track that was confirmed, for the results file. ``final=False``:
        wanted at once (a stop), so without refinements that take seconds."""
        ...

    #: Frames a weight swap may be spread over (:mod:`tracker_proc.swap`); 0: at once.
    swap_spread: int

    @property
    def smoothing_noise(self) -> dict | None:
        """How the last :meth:`results` were smoothed (``run.json``), or None if not."""
        ...

    @property
    def score_calibration(self) -> dict | None:
        """How raw detection scores were turned into probabilities (``run.json``), or None."""
        ...


def redescribe(tracker: OnlineTracker, describe: Callable[[np.ndarray], np.ndarray]) -> None:
    """Re-describe everything ``tracker`` keeps with ``describe``, in one call (after a weight
    swap, before the next frame is associated)."""
    keys, patches = tracker.kept()
    if keys:
        tracker.refresh(dict(zip(keys, describe(np.stack(patches)), strict=True)))


def shares_descriptors(config: TrackerConfig | HybridConfig | None) -> bool:
    """Whether a tracker of this config offers the learner its own descriptors with each frame
    (the hybrid's ``share_descriptors``); the paper's never does: its learner describes every
    frame itself, as the paper's does."""
    return isinstance(config, HybridConfig) and config.share_descriptors


def learner_buffer(config: TrackerConfig | HybridConfig | None, frame_rate: float) -> int:
    """The patches a tracker of this config asks the learner's buffers to hold at
    ``frame_rate`` (``seq_start``'s ``buffer_length``; 0: the learner's own): the hybrid one's
    (the default, :meth:`~shared.config.HybridConfig.learner_buffer`); the paper's never asks."""
    if isinstance(config, TrackerConfig):
        return 0
    return (config or HybridConfig()).learner_buffer(frame_rate)


def make_tracker(config: TrackerConfig | HybridConfig | None, frame_rate: float,
                 raw_scores: bool | None = None) -> OnlineTracker:
    """The tracker a config is for: the paper's (:class:`~shared.config.TrackerConfig`) or the
    hybrid one (:class:`~shared.config.HybridConfig`, the default), which needs the sequence's
    frame rate and whether its scores are probabilities (``raw_scores``; None: it tells)."""
    if isinstance(config, TrackerConfig):
        from tracker_proc.trackers.paper import PaperTracker

        return PaperTracker(config)
    from tracker_proc.trackers.hybrid import HybridTracker

    return HybridTracker(config, frame_rate, raw_scores)
