"""Self-labelled triplet mining from full selective buffers."""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from learner_proc.buffers import Buffer
from shared.distance import cosine_distance_np


@dataclass(frozen=True)
class Triplet:
    """Three patches: ``anchor`` and ``positive`` show one object, ``negative`` another."""

    anchor: np.ndarray
    positive: np.ndarray
    negative: np.ndarray


def mine_triplets(buffers: list[Buffer], newest: list[int], descriptors: np.ndarray,
                  patches: np.ndarray, *, easy_positives: bool = False,
                  random_negatives: bool = False,
                  rng: np.random.Generator | None = None) -> list[Triplet]:
    """One triplet per full buffer, taken right after this frame's update.

    Parameters
    ----------
    buffers, newest : as returned by :func:`~learner_proc.buffers.update_buffers`
    descriptors, patches : this frame's detections
    easy_positives : anchor is the patch one frame before the positive, not the oldest
    random_negatives : negative drawn uniformly from the frame's other detections (needs ``rng``)
        instead of the one nearest to the positive

    A triplet needs a second detection in the positive's frame; without one the buffer yields
    nothing this frame.
    """
    n = len(descriptors)
    if n < 2:
        return []
    if random_negatives and rng is None:
        raise ValueError("random_negatives needs an rng")
    triplets = []
    dist = None
    for buf, pos in zip(buffers, newest, strict=True):
        if not buf.full:
            continue
        others = [i for i in range(n) if i != pos]
        if random_negatives:
            neg = others[int(rng.integers(len(others)))]
        else:
            if dist is None:
                dist = cosine_distance_np(descriptors)
            neg = _nearest(dist, pos, others)
        anchor = buf.patches[-2] if easy_positives else buf.patches[0]
        triplets.append(Triplet(anchor, patches[pos], patches[neg]))
    return triplets


def mine_labelled_triplets(full: list[tuple[deque, int]], descriptors: np.ndarray,
                           patches: np.ndarray, exclude: set[int]) -> list[Triplet]:
    """One triplet per full track buffer (:func:`~learner_proc.buffers.update_track_buffers`),
    by the paper's rule: anchor its oldest patch, positive its newest, negative the positive
    frame's other detection nearest the positive. Positives in ``exclude`` (those a selective
    buffer already made a triplet of this frame) give none, so no pair is learned twice."""
    n = len(descriptors)
    full = [(buf, pos) for buf, pos in full if pos not in exclude]
    if n < 2 or not full:
        return []
    dist = cosine_distance_np(descriptors)
    return [Triplet(buf[0], patches[pos], patches[_nearest(dist, pos, [i for i in range(n)
                                                                       if i != pos])])
            for buf, pos in full]


def _nearest(dist: np.ndarray, pos: int, others: list[int]) -> int:
    """The detection of ``others`` nearest to ``pos`` (the lowest index on a tie)."""
    return others[int(np.argmin(dist[pos, others]))]


def batch_patches(batch: Sequence[Triplet]) -> tuple[np.ndarray, np.ndarray]:
    """The distinct patches of ``batch``, each once, and where each triplet's three are among
    them: ``index[0]`` the anchors' rows, ``index[1]`` the positives', ``index[2]`` the
    negatives'.

    A negative is the positive frame's detection nearest the positive, so when several buffers
    are full in one frame it is often another triplet's positive: a step that describes each
    patch once computes the same loss and gradients (the CNN's conv stack treats every patch on
    its own) for less work.
    """
    rows: list[np.ndarray] = []
    seen: dict[bytes, list[int]] = {}
    index = np.empty((3, len(batch)), dtype=np.intp)
    for i, t in enumerate(batch):
        for role, patch in enumerate((t.anchor, t.positive, t.negative)):
            patch = np.ascontiguousarray(patch)
            key = hashlib.blake2b(patch, digest_size=16).digest()
            same = seen.setdefault(key, [])
            # Equal digests are compared pixel by pixel: a collision must not merge two patches.
            row = next((r for r in same if np.array_equal(rows[r], patch)), None)
            if row is None:
                row = len(rows)
                rows.append(patch)
                same.append(row)
            index[role, i] = row
    return (np.stack(rows) if rows else np.zeros((0, 0, 0, 3), dtype=np.uint8)), index
