"""Detection scores from any detector: a raw score calibrated into a probability by the tracker's
own self-labelling.

ByteTrack's thresholds (confident 0.5, weak 0.1, a new track 0.6) are probabilities. Many
detectors give none: a DPM's SVM margin, an ACF's boosted sum, a network's logit. Rather than
ignore such scores, the tracker labels its own detections as DELTA's learner labels its
triplets, from what association already decided. The evidence is persistence: an object stays
in view, a false positive flickers, and the paper erases tracks of fewer than 12 patches for
the same reason. A detection whose track reached :data:`EVIDENCE_S` seconds of matches is an
object (1); one whose track ended with fewer is not (0). Three matches in a row, enough to
confirm a track, are too few: a false positive that lasts a few frames would count as an
object. A logistic fit of the labels against the raw score (:func:`fit_logistic`), refitted as
labels come in, gives ``P(object | score)`` on this sequence, and the thresholds then mean what
they mean for a detector with probabilities.

Until enough of both labels are in (:attr:`ScoreCalibration.min_labels`), and whenever the fit
finds that a higher score does not mean an object more often, every score stays unknown (-1):
every detection counts as confident, as with a detector without scores. What a detection is
labelled only depends on the tracker's decisions up to that frame, so the calibration is as
deterministic as the tracking.
"""

from __future__ import annotations

from collections import deque

import numpy as np

UNKNOWN = -1.0
#: Seconds of matches that make a track's detections objects; fewer, once it ended, not. A
#: person crossing a camera's view takes several seconds; one second is short enough to label
#: most detections of a sequence soon, long enough for flickering boxes to end first.
EVIDENCE_S = 1.0


def raw_score_mask(scores: np.ndarray) -> np.ndarray:
    """Which scores cannot be probabilities: any other than -1 (MOTChallenge's "no score")
    outside ``[0, 1]``."""
    s = np.asarray(scores, dtype=np.float64)
    return (s != UNKNOWN) & ((s < 0) | (s > 1))


def scores_are_raw(scores: np.ndarray) -> bool:
    """Whether any score cannot be a probability (:func:`raw_score_mask`): then none of them
    is one, not even those that happen to fall inside ``[0, 1]``."""
    return bool(raw_score_mask(scores).any())


def fit_logistic(x: np.ndarray, y: np.ndarray, *, ridge: float = 1e-3,
                 iterations: int = 25) -> tuple[float, float]:
    """``(a, b)`` of ``P(y = 1 | x) = 1 / (1 + exp(-(a + b x)))`` by Newton's method
    (iteratively reweighted least squares), with a small ridge on ``b`` so that separable
    labels still give a finite fit. ``x`` is best standardised first."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    design = np.stack([np.ones_like(x), x], axis=1)
    prior = np.diag([0.0, ridge]) * len(x)
    theta = np.zeros(2)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(design @ theta, -30, 30)))
        w = p * (1 - p)
        hessian = design.T @ (design * w[:, None]) + prior
        step = np.linalg.solve(hessian, design.T @ (y - p) - prior @ theta)
        theta += step
        if np.abs(step).max() < 1e-8:
            break
    return float(theta[0]), float(theta[1])


class ScoreCalibration:
    """Raw scores to probabilities, fitted online on self-labelled detections (module doc).

    Parameters
    ----------
    min_labels : labels of each kind before the first fit (until then every score is unknown)
    window : the newest labels the fit uses, so that it follows a scene that changes
    refit_every : new labels between fits
    """

    def __init__(self, min_labels: int = 30, window: int = 5000, refit_every: int = 25) -> None:
        self.min_labels, self.refit_every = min_labels, refit_every
        self._labels: deque[tuple[float, int]] = deque(maxlen=window)
        self._since_fit = 0
        self.fit: tuple[float, float, float, float] | None = None  # a, b, mean, std
        self.fits = 0

    def probability(self, raw: np.ndarray) -> np.ndarray:
        """``P(object | score)`` for each raw score, or -1 (unknown) while there is no fit."""
        raw = np.asarray(raw, dtype=np.float64)
        if self.fit is None:
            return np.full(raw.shape, UNKNOWN)
        a, b, mean, std = self.fit
        return 1.0 / (1.0 + np.exp(-np.clip(a + b * (raw - mean) / std, -30, 30)))

    def label(self, raw: float, is_object: bool) -> None:
        """One detection's raw score and what the tracker decided it was; refits when due."""
        self._labels.append((float(raw), int(is_object)))
        self._since_fit += 1
        if self._since_fit >= self.refit_every:
            self._refit()

    def _refit(self) -> None:
        self._since_fit = 0
        data = np.asarray(self._labels, dtype=np.float64)
        x, y = data[:, 0], data[:, 1]
        positives = int(y.sum())
        if min(positives, len(y) - positives) < self.min_labels:
            return
        mean, std = float(x.mean()), float(x.std())
        if std == 0:
            self.fit = None
            return
        a, b = fit_logistic((x - mean) / std, y)
        # A score that does not rise with being an object says nothing: unknown, as no score.
        self.fit = (a, b, mean, std) if b > 0 else None
        self.fits += 1

    def state(self) -> dict | None:
        """What ``run.json`` records: the fit, on the raw score's own scale, and its labels."""
        if not self._labels:
            return None
        y = [lab for _, lab in self._labels]
        out: dict = {"labels": len(y), "objects": int(sum(y)), "fits": self.fits}
        if self.fit is not None:
            a, b, mean, std = self.fit
            # P = sigmoid(intercept + slope * raw), and the raw score at which P is 0.5.
            out.update(intercept=a - b * mean / std, slope=b / std, even_at=mean - a * std / b)
        return out
