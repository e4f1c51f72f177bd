"""A constant-velocity Kalman filter on boxes, vectorised over tracks.

The state of a box is ``cx, cy, w, h`` (centre and size, in pixels) and their velocities per
frame; the filter observes ``cx, cy, w, h``. As in SORT, DeepSORT and BoT-SORT, the process and
measurement noise are proportional to the box's size, so one set of constants serves objects
near and far.

The filter keeps no per-track state: every method takes and returns stacked means ``(N, 8)``
and covariances ``(N, 8, 8)``, so one call predicts every track of a frame. That, and noise
that depends on each box's own size, is why it is a few lines of numpy rather than filterpy's
one-object-at-a-time ``KalmanFilter``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: 0.95 quantile of the chi-square distribution with 4 degrees of freedom: a detection further
#: than this (squared Mahalanobis distance) from a track's predicted box is implausible.
CHI2_95_4DOF = 9.4877


def xywh_to_cxcywh(boxes: np.ndarray) -> np.ndarray:
    """MOT ``x, y, w, h`` (top-left corner) to ``cx, cy, w, h``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.column_stack([b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2, b[:, 2], b[:, 3]])


def cxcywh_to_xywh(boxes: np.ndarray) -> np.ndarray:
    """``cx, cy, w, h`` back to MOT ``x, y, w, h``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.column_stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2, b[:, 2], b[:, 3]])


@dataclass(frozen=True)
class ConstantVelocity:
    """Constant-velocity motion on ``cx, cy, w, h``, with noise in fractions of the box size.

    Parameters
    ----------
    std_position : float
        Standard deviation of position and size, per frame, as a fraction of the box's width
        (for ``cx``, ``w``) or height (for ``cy``, ``h``); also the measurement noise.
    std_velocity : float
        Standard deviation of the velocities' random walk per frame, same units.
    frame_scale : float
        Frames of the reference rate per frame of this sequence (``k``): the process noise's
        standard deviations are multiplied by ``k``, its variances by ``k**2``, since an object
        moves and turns further between frames of a slower camera. This is a heuristic, not the
        noise of ``k`` reference steps compounded (``sum F^j Q F^jT``, which grows position and
        velocity variances by other factors); the README's frame-rate ablation measured it. The
        measurement noise does not change.
    process_scale, measurement_scale : float
        Further factors on the process and the measurement noise's standard deviations, 1 for
        association; :func:`tracker_proc.trackers.noise_fit.fit_noise` fits them to a
        sequence's tracks for smoothing. The initial covariance does not change with them.

    The defaults are DeepSORT's and BoT-SORT's (1/20 and 1/160, at 30 frames/s).
    """

    std_position: float = 1.0 / 20
    std_velocity: float = 1.0 / 160
    frame_scale: float = 1.0
    process_scale: float = 1.0
    measurement_scale: float = 1.0

    @staticmethod
    def _scale(size: np.ndarray) -> np.ndarray:
        """``(N, 4)`` per-coordinate scale ``w, h, w, h`` of boxes of ``(N, 2)`` sizes."""
        return np.column_stack([size[:, 0], size[:, 1], size[:, 0], size[:, 1]])

    def initiate(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """New tracks at ``(N, 4)`` ``cx, cy, w, h`` boxes, velocities zero and uncertain."""
        z = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        mean = np.concatenate([z, np.zeros_like(z)], axis=1)
        s = self._scale(z[:, 2:])
        std = np.concatenate([2 * self.std_position * s, 10 * self.std_velocity * s], axis=1)
        return mean, _diag(std ** 2)

    def predict(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame ahead: ``x' = F x``, ``P' = F P F^T + Q``."""
        if not len(mean):
            return mean, cov
        f = _transition()
        s = self._scale(mean[:, 2:4])
        std = np.concatenate([self.std_position * s, self.std_velocity * s], axis=1)
        q = _diag((self.frame_scale * self.process_scale * std) ** 2)
        return mean @ f.T, f @ cov @ f.T + q

    def project(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predicted measurement ``(N, 4)`` and its covariance ``(N, 4, 4)``, noise added."""
        r = _diag((self.measurement_scale * self.std_position * self._scale(mean[:, 2:4])) ** 2)
        return mean[:, :4], cov[:, :4, :4] + r

    def update(self, mean: np.ndarray, cov: np.ndarray, boxes: np.ndarray,
               ) -> tuple[np.ndarray, np.ndarray]:
        """Correct ``(N, 8)`` states with their ``(N, 4)`` measured ``cx, cy, w, h`` boxes."""
        return self.correct(mean, cov, boxes)[:2]

    def correct(self, mean: np.ndarray, cov: np.ndarray, boxes: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`update`, also returning each measurement's innovation ``(N, 4)`` and its
        covariance ``(N, 4, 4)``, which the measurement's likelihood is computed from."""
        z_mean, s = self.project(mean, cov)
        gain = np.linalg.solve(s, cov[:, :4, :]).transpose(0, 2, 1)  # P H^T S^-1, S symmetric
        innovation = np.asarray(boxes, dtype=np.float64).reshape(-1, 4) - z_mean
        new_mean = mean + np.einsum("nij,nj->ni", gain, innovation)
        new_cov = cov - gain @ s @ gain.transpose(0, 2, 1)
        return new_mean, new_cov, innovation, s

    def gating_distance(self, mean: np.ndarray, cov: np.ndarray, boxes: np.ndarray,
                        ) -> np.ndarray:
        """Squared Mahalanobis distance ``(N, M)`` from each track's predicted box to each
        ``cx, cy, w, h`` box; compare with :data:`CHI2_95_4DOF`."""
        z = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if not len(mean) or not len(z):
            return np.zeros((len(mean), len(z)))
        z_mean, s = self.project(mean, cov)
        chol = np.linalg.cholesky(s)  # (N, 4, 4)
        d = (z[None, :, :] - z_mean[:, None, :]).transpose(0, 2, 1)  # (N, 4, M)
        y = np.linalg.solve(chol, d)  # L y = d, triangular but batched
        return np.sum(y * y, axis=1)


    def smooth(self, prior_mean: np.ndarray, prior_cov: np.ndarray, post_mean: np.ndarray,
               post_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rauch-Tung-Striebel smoothing of one track's ``T`` consecutive frames.

        Entry ``k`` holds the prediction for frame ``k`` from frame ``k - 1`` (``prior_*``;
        entry 0's is not used) and the state after frame ``k``'s measurement (``post_*``, equal
        to the prediction in a frame without one). Returns ``(T, 8)`` means and ``(T, 8, 8)``
        covariances given every measurement, earlier and later; the last equal the filtered.
        """
        f = _transition()
        mean = np.array(post_mean, dtype=np.float64)
        cov = np.array(post_cov, dtype=np.float64)
        for k in range(len(mean) - 2, -1, -1):
            # C = P_k F^T P_{k+1|k}^-1, solved rather than inverted (covariances symmetric).
            gain = np.linalg.solve(prior_cov[k + 1], f @ post_cov[k]).T
            mean[k] = post_mean[k] + gain @ (mean[k + 1] - prior_mean[k + 1])
            cov[k] = post_cov[k] + gain @ (cov[k + 1] - prior_cov[k + 1]) @ gain.T
        return mean, cov


def track_rows(frames: list[int], boxes: np.ndarray) -> np.ndarray:
    """One track's measurements as :func:`filter_track` and
    :func:`tracker_proc.trackers.noise_fit.fit_noise` take them: a ``(T, 4)`` row per frame from the
    first of ``frames`` (increasing) to the last, its ``cx, cy, w, h`` box where it has one of
    ``boxes``, NaN in the frames between."""
    rows = np.full((frames[-1] - frames[0] + 1, 4), np.nan)
    rows[np.asarray(frames) - frames[0]] = boxes
    return rows


def filter_track(model: ConstantVelocity, rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """Run ``model`` over one track's :func:`track_rows`, a frame without a measurement
    predicted only.

    Returns, for each row, the predicted mean and covariance and the state after its
    measurement (the prediction again where it had none): the arguments of
    :meth:`ConstantVelocity.smooth`. The first row's prediction is its initial state.
    """
    n = len(rows)
    prior_m, post_m = np.zeros((n, 8)), np.zeros((n, 8))
    prior_c, post_c = np.zeros((n, 8, 8)), np.zeros((n, 8, 8))
    mean, cov = model.initiate(rows[:1])
    for j in range(n):
        if j:
            mean, cov = model.predict(mean, cov)
        prior_m[j], prior_c[j] = mean[0], cov[0]
        if j and not np.isnan(rows[j, 0]):
            mean, cov = model.update(mean, cov, rows[j][None])
        post_m[j], post_c[j] = mean[0], cov[0]
    return prior_m, prior_c, post_m, post_c


def _transition() -> np.ndarray:
    f = np.eye(8)
    f[:4, 4:] = np.eye(4)
    return f


def _diag(values: np.ndarray) -> np.ndarray:
    """``(N, K)`` to ``(N, K, K)`` diagonal matrices."""
    out = np.zeros((*values.shape, values.shape[-1]))
    idx = np.arange(values.shape[-1])
    out[:, idx, idx] = values
    return out
