"""A single track: its boxes, and the last patch and descriptor it is matched against."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Track:
    """One object hypothesis.

    Attributes
    ----------
    track_id : int
        Positive id, unique within a sequence.
    frames, boxes : list
        Every frame the track was matched in and its 1-based ``x, y, w, h`` box there.
    descriptor : (D,) float32
        Descriptor of the most recent patch: what new detections are compared with.
    patch : (S, S, 3) uint8
        The most recent patch, kept so the descriptor can be recomputed after a weight swap.
    misses : int
        Consecutive frames without a match.
    """

    track_id: int
    descriptor: np.ndarray
    patch: np.ndarray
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

    def add(self, frame: int, box: np.ndarray, descriptor: np.ndarray, patch: np.ndarray) -> None:
        self.frames.append(frame)
        self.boxes.append(np.asarray(box[:4], dtype=np.float64))
        self.descriptor = descriptor
        self.patch = patch
        self.misses = 0
