"""The paper's tracker: appearance-only association frame to frame, no motion model.

Each live track is compared with the most recent patch it was matched to (cosine distance);
Hungarian assignment; matches costing more than ``max_cost`` are discarded; a track that finds
no match may survive ``max_misses`` frames, then ends; every detection left unmatched starts a
track. Tracks shorter than ``min_length`` patches are erased from the results, so a track is
confirmed, and takes its id, at its ``min_length``-th patch.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from shared.config import TrackerConfig
from shared.distance import cosine_distance_np
from tracker_proc.trackers import FrameTracks, Row, frame_tracks
from tracker_proc.trackers.association import min_cost_matching


@dataclass
class PaperTrack:
    """One object hypothesis.

    Attributes
    ----------
    descriptor : (D,) float32
        Descriptor of the most recent patch: what new detections are compared with.
    patch : (S, S, 3) uint8
        The most recent patch, kept so the descriptor can be recomputed after a weight swap.
    key : int
        Its tracker's key for that patch and descriptor (:meth:`PaperTracker.kept`).
    track_id : int
        Its id once confirmed (``min_length`` patches), unique within a sequence; 0 before.
    frames, boxes : list
        Every frame the track was matched in and its 1-based ``x, y, w, h`` box there.
    misses : int
        Consecutive frames without a match.
    """

    descriptor: np.ndarray
    patch: np.ndarray
    key: int = 0
    track_id: int = 0
    frames: list[int] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    misses: int = 0

    def __len__(self) -> int:
        return len(self.frames)

    def end(self) -> None:
        """Let go of the patch and descriptor, which only a live track is matched with: an
        ended track is kept for the results only, and its patch (a view that holds its whole
        frame's patches) would otherwise grow the tracker's memory with every track ever made."""
        self.patch = self.patch[:0].copy()
        self.descriptor = self.descriptor[:0].copy()

    def add(self, frame: int, box: np.ndarray, descriptor: np.ndarray, patch: np.ndarray,
            key: int) -> None:
        self.frames.append(frame)
        self.boxes.append(np.asarray(box[:4], dtype=np.float64))
        self.descriptor, self.patch, self.key = descriptor, patch, key
        self.misses = 0


class PaperTracker:
    """Associates each frame's detections with live tracks by the paper's rules (module doc);
    an :class:`~tracker_proc.trackers.OnlineTracker`.

    Parameters
    ----------
    config : TrackerConfig
    """

    smoothing_noise = None  # its results are the detections' own boxes
    score_calibration = None  # its rules use no score
    swap_spread = 0  # the paper's rule: re-described at once (one patch a track)

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.live: list[PaperTrack] = []
        self.ended: list[PaperTrack] = []
        self._next_id = 1
        self._keys = itertools.count(1)

    def update(self, frame: int, boxes: np.ndarray, descriptors: np.ndarray,
               patches: np.ndarray, scores: np.ndarray | None = None) -> FrameTracks:
        """Associate one frame. ``scores`` are ignored: the paper's tracker associates every
        detection alike. The online rows are the detections' boxes."""
        tracks = np.stack([t.descriptor for t in self.live]) if self.live else np.zeros((0, 0))
        cost = cosine_distance_np(tracks, descriptors, normalize=True)
        matches, unmatched_tracks, unmatched_dets = min_cost_matching(cost, self.config.max_cost)
        survivors: list[PaperTrack] = []
        for i, track in enumerate(self.live):
            if i in unmatched_tracks:
                track.misses += 1
                if track.misses > self.config.max_misses:
                    track.end()
                    self.ended.append(track)
                    continue
            survivors.append(track)
        joined = [(self.live[t], d) for t, d in matches]
        for d in unmatched_dets:
            track = PaperTrack(descriptors[d], patches[d])
            survivors.append(track)
            joined.append((track, d))
        ids = [0] * len(boxes)
        online = []
        for track, d in sorted(joined, key=lambda j: j[1]):
            track.add(frame, boxes[d], descriptors[d], patches[d], next(self._keys))
            if not track.track_id and len(track) >= self.config.min_length:
                track.track_id, self._next_id = self._next_id, self._next_id + 1
            if track.track_id:
                ids[d] = track.track_id
                online.append((boxes[d], track.track_id, d))
        self.live = survivors
        return frame_tracks(len(boxes), online, ids, [cost[t, d] for t, d in matches])

    def kept(self, lasting: int = 0) -> tuple[list[int], list[np.ndarray]]:
        """Each live track's last patch, what it is compared with, in track order (none with
        ``lasting``: the next match replaces it)."""
        live = self.live if not lasting else []
        return [t.key for t in live], [t.patch for t in live]

    def refresh(self, descriptors: Mapping[int, np.ndarray]) -> None:
        """Each live track's descriptor replaced (after a weight swap, the paper's rule)."""
        for track in self.live:
            if track.key in descriptors:
                track.descriptor = descriptors[track.key]

    def tracks(self) -> list[PaperTrack]:
        """Every confirmed track so far, ended and live, in id order."""
        return sorted((t for t in self.ended + self.live if t.track_id), key=lambda t: t.track_id)

    def results(self, final: bool = True) -> list[Row]:
        """MOT result rows ``(frame, id, x, y, w, h)`` of the tracks long enough to keep
        (confirmed ones), their detections' boxes."""
        return [(f, track.track_id, *map(float, b)) for track in self.tracks()
                for f, b in zip(track.frames, track.boxes, strict=True)]
