"""Selective buffers: short, high-confidence tracklets grown by mutual nearest neighbours.

A buffer is extended by a detection only when each is the other's nearest neighbour in
descriptor space; a buffer that is not extended in a frame is deleted, and every detection that
extended nothing starts a buffer. This is deliberately stricter than the tracker's association:
the buffers feed the self-labelling, so precision matters more than recall.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.distance import cosine_distance_np, mutual_nearest_neighbours


@dataclass
class Buffer:
    """Up to ``maxlen`` consecutive patches believed to show one object (oldest first)."""

    patches: deque = field(repr=False)
    descriptor: np.ndarray = field(repr=False)  # of the newest patch
    started: int = 0  # frame of the first patch ever added

    @classmethod
    def start(cls, patch: np.ndarray, descriptor: np.ndarray, frame: int, maxlen: int) -> Buffer:
        return cls(deque([patch], maxlen=maxlen), descriptor, frame)

    def __len__(self) -> int:
        return len(self.patches)

    @property
    def full(self) -> bool:
        return len(self.patches) == self.patches.maxlen


def update_buffers(buffers: list[Buffer], descriptors: np.ndarray, patches: np.ndarray,
                   frame: int, maxlen: int) -> tuple[list[Buffer], list[int]]:
    """One frame of buffer maintenance.

    Parameters
    ----------
    buffers : live buffers from the previous frame
    descriptors : (N, D) unit descriptors of this frame's detections
    patches : (N, S, S, 3) their patches
    frame : frame number, recorded on new buffers
    maxlen : L, the most patches a buffer holds (the oldest falls out)

    Returns
    -------
    buffers : the new list: extended buffers (in their old order), then new ones
    newest : for each returned buffer, the index of the detection it now ends with
    """
    if buffers and len(descriptors):
        dist = cosine_distance_np(np.stack([b.descriptor for b in buffers]), descriptors)
        pairs = mutual_nearest_neighbours(dist)
    else:
        pairs = []
    kept: list[Buffer] = []
    newest: list[int] = []
    used = set()
    for b, d in pairs:
        buf = buffers[b]
        buf.patches.append(patches[d])
        buf.descriptor = descriptors[d]
        kept.append(buf)
        newest.append(d)
        used.add(d)
    for d in range(len(descriptors)):
        if d not in used:
            kept.append(Buffer.start(patches[d], descriptors[d], frame, maxlen))
            newest.append(d)
    return kept, newest


def update_track_buffers(tracks: OrderedDict[int, deque], labels: Sequence[int],
                         patches: np.ndarray, maxlen: int, capacity: int,
                         ) -> list[tuple[deque, int]]:
    """Append each patch the tracker labelled (identity > 0) to its identity's buffer.

    The tracker's identities bridge what mutual nearest neighbours cannot: a missed detection
    or an occlusion breaks a selective buffer, not a track. Patches are copied (a patch is a
    view of its whole frame's array). Buffers are kept most recently labelled last, and the
    least recently labelled beyond ``capacity`` are forgotten (ended tracks are never told), but
    never one labelled in this frame: a crowd of more than ``capacity`` keeps them all.

    Returns
    -------
    list of (buffer, index) : every buffer that holds ``maxlen`` patches after this frame, with
        the index of the patch it now ends with; an identity given twice counts once.
    """
    full: list[tuple[deque, int]] = []
    seen: set[int] = set()
    for i, k in enumerate(labels):
        if k == 0 or k in seen:
            continue
        seen.add(k)
        buf = tracks.pop(k, None) or deque(maxlen=maxlen)
        buf.append(patches[i].copy())
        tracks[k] = buf
        if len(buf) == maxlen:
            full.append((buf, i))
    for k in list(tracks):  # least recently labelled first
        if len(tracks) <= capacity:
            break
        if k not in seen:
            del tracks[k]
    return full
