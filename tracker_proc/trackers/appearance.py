"""Appearance of a track over time: a memory of its last patches, and a gate that follows the
descriptor as it learns."""

from __future__ import annotations

from collections import deque

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to unit length (a zero vector stays zero)."""
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


class AppearanceMemory:
    """The last ``size`` patches of a track and their descriptors.

    The track's template is the normalised mean of the remembered descriptors: one occluded or
    badly cropped patch moves it by a ``1/size`` share only. Patches are kept, each under a key
    its tracker gives it, so that every descriptor can be recomputed after a weight swap
    (:meth:`set_descriptors`), and template and detections are always compared in one
    descriptor space.

    Parameters
    ----------
    size : int
        Patches remembered (>= 1); 1 is the paper's rule, the most recent patch only.
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"appearance memory size must be >= 1, got {size}")
        self.patches: deque[np.ndarray] = deque(maxlen=size)
        self.keys: deque[int] = deque(maxlen=size)  # one per patch, oldest first
        self.clear()

    def __len__(self) -> int:
        return len(self.patches)

    def clear(self) -> None:
        """Back to empty, as made: let go of the patches (each a view that holds its whole
        frame's patches) and the descriptors, e.g. when the track ends."""
        self.patches.clear()
        self.keys.clear()
        self._rows = np.zeros((0, 0), dtype=np.float32)  # (size, D) ring of unit descriptors
        self._next = 0  # the ring row the next descriptor goes to
        self.template = np.zeros(0, dtype=np.float32)

    def add(self, patch: np.ndarray, descriptor: np.ndarray, key: int = 0) -> None:
        d = unit(np.asarray(descriptor, dtype=np.float32))
        if not self._rows.size:
            self._rows = np.zeros((self.patches.maxlen, len(d)), dtype=np.float32)
        self.patches.append(patch)
        self.keys.append(key)
        self._rows[self._next] = d
        self._next = (self._next + 1) % len(self._rows)
        self._refresh()

    def descriptors(self) -> np.ndarray:
        """The remembered descriptors, oldest first (unit rows)."""
        n = len(self.patches)
        return np.roll(self._rows, -self._next, axis=0)[-n:] if n else self._rows[:0]

    def set_descriptors(self, descriptors: np.ndarray) -> None:
        """Replace every remembered descriptor (oldest first), e.g. after a weight swap."""
        n = len(self.patches)
        if len(descriptors) != n:
            raise ValueError(f"{len(descriptors)} descriptors for {n} patches")
        for k, d in enumerate(descriptors):
            self._rows[k] = unit(np.asarray(d, dtype=np.float32))
        self._next = n % len(self._rows)
        self._refresh()

    def _refresh(self) -> None:
        # A ring row not written yet is zero, so the sum is over the remembered ones only.
        self.template = unit(self._rows.sum(axis=0))


class AdaptiveGate:
    """An appearance gate relative to the costs true matches have now, not a constant.

    The gate is ``median + k * 1.4826 * MAD`` of the last ``window`` costs of matches that
    motion vouches for (a robust "k standard deviations above typical"). Learning spreads
    cosine distances apart, so a constant gate that suits the pretrained descriptor rejects
    more and more true pairs as the model learns; this one moves with them. A weight swap is
    one optimisation step, a small move of the descriptor space, so the window is not cleared
    at a swap: within a few frames it holds only costs measured under recent weights.

    Parameters
    ----------
    k : float
        Robust standard deviations above the median.
    window : int
        Costs kept.
    prior : float
        The gate until ``min_samples`` costs are known.
    min_samples : int
        At most ``window``.
    floor, ceiling : float
        Bounds of the gate, so a window of near-identical costs cannot close it and a
        degenerate one cannot open it to everything.
    """

    def __init__(self, k: float = 3.0, window: int = 100, prior: float = 0.59,
                 min_samples: int = 20, floor: float = 0.05, ceiling: float = 0.9) -> None:
        # A window shorter than min_samples would never fill enough to leave the prior.
        self.k, self.prior, self.min_samples = k, prior, min(min_samples, window)
        self.floor, self.ceiling = floor, ceiling
        self.costs: deque[float] = deque(maxlen=window)
        self.value = prior

    def observe(self, costs: np.ndarray | list[float]) -> None:
        self.costs.extend(float(c) for c in costs)
        self._refresh()

    def _refresh(self) -> None:
        if len(self.costs) < self.min_samples:
            self.value = self.prior
            return
        c = np.asarray(self.costs)
        med = float(np.median(c))
        mad = float(np.median(np.abs(c - med)))
        self.value = float(np.clip(med + self.k * 1.4826 * mad, self.floor, self.ceiling))
