"""Raw detection scores calibrated by the hybrid tracker's own labels
(tracker_proc.trackers.scores), and how the tracker and the sources use them."""

from __future__ import annotations

import numpy as np
import pytest

from shared.config import HybridConfig
from tracker_proc.trackers.hybrid import HybridTracker
from tracker_proc.trackers.scores import ScoreCalibration, fit_logistic, scores_are_raw


@pytest.mark.parametrize("scores,raw", [
    ([0.9, 0.05, -1, 1, 0], False),  # probabilities, -1 meaning none
    ([-1, -1], False),
    ([0.9, 0.3, 2.31], True),  # one outside: none of them is a probability
    ([0.2, -0.4], True),
    ([], False),
])
def test_raw_scores_are_any_but_minus_one_outside_zero_one(scores, raw):
    assert scores_are_raw(np.array(scores)) is raw


def test_the_logistic_fit_recovers_the_model_it_is_sampled_from():
    rng = np.random.default_rng(0)
    x = rng.normal(size=20000)
    y = rng.random(x.size) < 1 / (1 + np.exp(-(0.5 + 2.0 * x)))
    a, b = fit_logistic(x, y)
    assert a == pytest.approx(0.5, abs=0.08) and b == pytest.approx(2.0, abs=0.1)


def test_separable_labels_still_give_a_finite_increasing_fit():
    x = np.linspace(-1, 1, 200)
    a, b = fit_logistic(x, x > 0)
    assert np.isfinite([a, b]).all() and b > 1


def _calibrated(objects: np.ndarray, clutter: np.ndarray, **kw) -> ScoreCalibration:
    cal = ScoreCalibration(**kw)
    for o, c in zip(objects, clutter, strict=True):
        cal.label(o, True)
        cal.label(c, False)
    return cal


def test_scores_stay_unknown_until_both_labels_are_in():
    cal = ScoreCalibration(min_labels=50, refit_every=10)
    for s in np.linspace(50, 100, 200):
        cal.label(s, True)
    assert (cal.probability(np.array([0.0, 75.0])) == -1).all()  # no negatives yet
    for s in np.linspace(-0.5, 20, 49):
        cal.label(s, False)
    cal.label(10.0, True)  # a refit with 49 negatives: still too few
    assert cal.fit is None
    cal.label(5.0, False)
    cal._refit()
    p = cal.probability(np.array([-0.5, 10.0, 40.0, 140.0]))
    assert (np.diff(p) > 0).all() and p[0] < 0.1 and p[-1] > 0.9
    state = cal.state()
    assert state["labels"] == 251 and state["objects"] == 201 and 10 < state["even_at"] < 60


def test_a_score_that_says_nothing_leaves_every_score_unknown():
    rng = np.random.default_rng(1)
    same = rng.uniform(0, 100, size=(2, 300))
    cal = _calibrated(same[0], same[1], min_labels=50, refit_every=50)
    # Either no fit or a flat one; inverted evidence (objects scored lower) gives none.
    inverted = _calibrated(np.linspace(0, 40, 300), np.linspace(60, 100, 300),
                           min_labels=50, refit_every=50)
    assert inverted.fit is None and (inverted.probability(np.array([0.0, 100.0])) == -1).all()
    if cal.fit is not None:
        p = cal.probability(np.array([0.0, 100.0]))
        assert abs(p[1] - p[0]) < 0.3


def test_the_window_follows_a_detector_whose_scale_changes():
    rng = np.random.default_rng(2)
    cal = _calibrated(rng.uniform(50, 60, 400), rng.uniform(0, 10, 400), window=400,
                      min_labels=50, refit_every=50)
    assert cal.probability(np.array([55.0]))[0] > 0.9
    # The same detector with scores divided by ten: the old labels leave the window.
    for o, c in zip(rng.uniform(5, 6, 400), rng.uniform(0, 1, 400), strict=True):
        cal.label(o, True)
        cal.label(c, False)
    assert cal.probability(np.array([5.5]))[0] > 0.9 and cal.probability(np.array([0.5]))[0] < 0.1


def _frames(frames: int, raw: bool, seed: int = 3):
    """Three objects walking right, scored high, and false positives scored low: bursts of five
    frames at a fixed place, two at a time, right of x = 400 (where no object goes)."""
    rng = np.random.default_rng(seed)
    bursts: list[list] = []
    for frame in range(1, frames + 1):
        bursts = [b for b in bursts if b[2] > 0]
        while len(bursts) < 2:
            v = rng.normal(size=16)
            bursts.append([rng.uniform(400, 700), rng.uniform(0, 500), 5, v / np.linalg.norm(v)])
        boxes, desc, scores = [], [], []
        for k in range(3):
            boxes.append([20 + 2 * frame, 40 + 80 * k, 30, 60])  # x < 350
            desc.append(np.eye(16)[k])
            scores.append(rng.uniform(40, 140) if raw else rng.uniform(0.7, 1.0))
        for b in bursts:
            boxes.append([b[0], b[1], 30, 60])
            desc.append(b[3])
            scores.append(rng.uniform(-0.5, 30) if raw else rng.uniform(0.0, 0.4))
            b[2] -= 1
        yield (frame, np.array(boxes, float), np.array(desc),
               np.zeros((len(boxes), 4, 4, 3), np.uint8), np.array(scores))


def _track(frames: int = 150, raw: bool = True, scores: bool = True,
           ) -> tuple[HybridTracker, int, list[int], int]:
    """The tracker, how many of the ids it reported are objects, the first frame of each
    clutter id it reported, and the frame of its first calibration fit (0: none)."""
    # Every confirmed track reported (report_min_s 0), to see what the calibration does alone.
    tracker, fitted = HybridTracker(HybridConfig(report_min_s=0), frame_rate=10.0), 0
    for frame, boxes, desc, patches, s in _frames(frames, raw):
        tracker.update(frame, boxes, desc, patches, s if scores else None)
        fitted = fitted or (frame if tracker.calibration.fits else 0)
    rows = tracker.results(final=False)
    starts: dict[int, int] = {}
    for f, i, *_ in rows:
        starts[i] = min(starts.get(i, f), f)
    clutter = sorted(f for i, f in starts.items()
                     if any(r[1] == i and r[2] >= 350 for r in rows))
    return tracker, len(starts) - len(clutter), clutter, fitted


def test_the_hybrid_tracker_calibrates_raw_scores_from_its_own_tracks():
    tracker, objects, clutter, fitted = _track()  # told nothing: the first raw score tells
    assert tracker.raw_scores is True
    state = tracker.score_calibration
    assert 0 < fitted < 60 and 20 < state["even_at"] < 50
    _, objects_unscored, unscored, _ = _track(scores=False)
    # Without scores every false positive of five frames is confirmed and reported to the end;
    # calibrated, only those before the first fit are.
    assert objects == objects_unscored == 3
    assert len(unscored) >= 50 and max(unscored) > 140
    assert clutter and max(clutter) <= fitted


def test_probabilities_are_used_as_they_are():
    tracker, objects, clutter, fitted = _track(raw=False)
    assert tracker.raw_scores is None and tracker.score_calibration is None and not fitted
    assert (objects, clutter) == (3, [])  # the clutter's scores are below ByteTrack's 0.6
