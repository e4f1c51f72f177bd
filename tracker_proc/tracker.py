"""The DELTA multi-object tracker: appearance-only association frame to frame."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from shared.config import TrackerConfig
from shared.distance import cosine_distance_np
from tracker_proc.association import min_cost_matching
from tracker_proc.track import Track


class Tracker:
    """Associates each frame's detections with live tracks.

    Each live track is compared with the most recent patch it was matched to; a track that finds
    no match may survive ``max_misses`` frames, then ends. Every detection left unmatched starts a
    track.

    Parameters
    ----------
    config : TrackerConfig
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.live: list[Track] = []
        self.ended: list[Track] = []
        self._next_id = 1
        self.last_costs = np.zeros(0)  # cosine cost of each match of the last update

    def update(self, frame: int, boxes: np.ndarray, descriptors: np.ndarray,
               patches: np.ndarray, scores: np.ndarray | None = None) -> list[int]:
        """Associate one frame; returns the track id given to each detection, in order.

        ``scores`` are accepted for a common interface with the hybrid tracker and ignored: the
        paper's tracker associates every detection alike."""
        tracks = np.stack([t.descriptor for t in self.live]) if self.live else np.zeros((0, 0))
        cost = cosine_distance_np(tracks, descriptors, normalize=True)
        matches, unmatched_tracks, unmatched_dets = min_cost_matching(cost, self.config.max_cost)
        # For plots of how the descriptor's distances move; read only, never fed back.
        self.last_costs = np.array([cost[t, d] for t, d in matches], dtype=np.float64)
        ids = [0] * len(boxes)
        for t, d in matches:
            track = self.live[t]
            track.add(frame, boxes[d], descriptors[d], patches[d])
            ids[d] = track.track_id
        survivors: list[Track] = []
        for i, track in enumerate(self.live):
            if i in unmatched_tracks:
                track.misses += 1
                if track.misses > self.config.max_misses:
                    track.end()
                    self.ended.append(track)
                    continue
            survivors.append(track)
        for d in unmatched_dets:
            track = Track(self._next_id, descriptors[d], patches[d])
            track.add(frame, boxes[d], descriptors[d], patches[d])
            self._next_id += 1
            survivors.append(track)
            ids[d] = track.track_id
        self.live = survivors
        return ids

    def redescribe(self, describe: Callable[[np.ndarray], np.ndarray]) -> None:
        """Recompute every live track's descriptor from its last patch (after a weight swap), so
        that new detections and tracks are compared in the same descriptor space."""
        if self.live:
            fresh = describe(np.stack([t.patch for t in self.live]))
            for track, d in zip(self.live, fresh, strict=True):
                track.descriptor = d

    def tracks(self) -> list[Track]:
        """Every track so far, ended and live, in id order."""
        return sorted(self.ended + self.live, key=lambda t: t.track_id)

    def results(self) -> list[tuple[int, int, float, float, float, float]]:
        """MOT result rows ``(frame, id, x, y, w, h)`` of tracks long enough to keep."""
        rows = []
        for track in self.tracks():
            if len(track) < self.config.min_length:
                continue
            for f, b in zip(track.frames, track.boxes, strict=True):
                rows.append((f, track.track_id, *map(float, b)))
        return rows
