"""The Kalman filter's noise fitted to a sequence's own tracks, for smoothing their boxes.

Association needs a filter that reacts at once and a motion gate wide enough for a turn, so it
keeps DeepSORT's constants. The boxes reported once the sequence has ended are a different
question: how much of a detection's wobble is the object moving and how much is the detector.
That ratio depends on the detector, the camera and the frame rate, and the tracks themselves
say what it is: :func:`fit_noise` scales the process and the measurement noise to maximise the
likelihood of the tracks' detections under the filter (its innovations), with no ground truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import minimize

from tracker_proc.trackers.kalman import ConstantVelocity

#: Tracks filtered side by side in one pass (sorted by length, so little of a pass is padding).
_CHUNK = 64
#: Fitted factors stay within 2**-6 .. 2**6 of the model's own.
_LOG2_BOUND = 6.0


def negative_log_likelihood(model: ConstantVelocity, tracks: list[np.ndarray]) -> float:
    """Mean negative log-likelihood of the tracks' measurements under ``model`` (constant terms
    left out), each track's first measurement excepted, which only starts it.

    Parameters
    ----------
    tracks : list of (T_i, 4) arrays
        Each track's :func:`tracker_proc.trackers.kalman.track_rows`: a row per frame from its first
        match to its last, ``cx, cy, w, h``, NaN in the frames it coasted through.
    """
    total, count = 0.0, 0
    order = sorted(tracks, key=len)
    for start in range(0, len(order), _CHUNK):
        chunk = order[start:start + _CHUNK]
        z = np.full((len(chunk), len(chunk[-1]), 4), np.nan)
        for i, t in enumerate(chunk):
            z[i, :len(t)] = t
        mean, cov = model.initiate(z[:, 0])
        for j in range(1, z.shape[1]):
            mean, cov = model.predict(mean, cov)
            seen = ~np.isnan(z[:, j, 0])
            if not seen.any():
                continue
            mean[seen], cov[seen], innovation, s = model.correct(mean[seen], cov[seen],
                                                                 z[seen, j])
            _, logdet = np.linalg.slogdet(s)
            mahalanobis = np.einsum("ni,ni->n", innovation,
                                    np.linalg.solve(s, innovation[..., None])[..., 0])
            total += 0.5 * float(np.sum(logdet + mahalanobis))
            count += int(seen.sum())
    return total / count if count else 0.0


def fit_noise(model: ConstantVelocity, tracks: list[np.ndarray], min_measurements: int = 50,
              max_tracks: int = 256, max_frames: int = 1000) -> ConstantVelocity:
    """``model`` with ``process_scale`` and ``measurement_scale`` fitted to ``tracks``.

    Maximum likelihood over both factors (Nelder-Mead on their logarithms, each within a factor
    of 64 of the model's). With fewer than ``min_measurements`` measurements to learn from
    (each track's first does not count), ``model`` is returned as it is. Two numbers need no
    more than the ``max_tracks`` tracks of the most measurements, their first ``max_frames``
    frames each, which bounds the time a long run's fit takes.

    Parameters
    ----------
    tracks : list of (T_i, 4) arrays
        As :func:`negative_log_likelihood` takes them.
    """
    def seen(t: np.ndarray) -> int:
        return int(np.sum(~np.isnan(t[1:, 0])))

    longest = sorted((t for t in tracks if len(t) > 1), key=seen, reverse=True)[:max_tracks]
    tracks = [t[:max_frames] for t in longest]
    if sum(seen(t) for t in tracks) < min_measurements:
        return model

    def scaled(x: np.ndarray) -> ConstantVelocity:
        return dataclasses.replace(model, process_scale=model.process_scale * 2.0 ** float(x[0]),
                                   measurement_scale=model.measurement_scale * 2.0 ** float(x[1]))

    found = minimize(lambda x: negative_log_likelihood(scaled(x), tracks), np.zeros(2),
                     method="Nelder-Mead", bounds=[(-_LOG2_BOUND, _LOG2_BOUND)] * 2,
                     options={"initial_simplex": [[0, 0], [1, 0], [0, 1]],
                              "xatol": 0.02, "fatol": 1e-5})
    return scaled(found.x)
