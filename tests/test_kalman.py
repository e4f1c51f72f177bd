"""The constant-velocity Kalman filter against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_proc.trackers.kalman import (
    CHI2_95_4DOF,
    ConstantVelocity,
    cxcywh_to_xywh,
    filter_track,
    track_rows,
    xywh_to_cxcywh,
)

# One box: centre (10, 20), 4 x 8 px. Noise 1/20 and 1/160 of the size: position std 0.2 (x, w)
# and 0.4 (y, h), velocity std 0.025 and 0.05.
BOX = np.array([[10.0, 20.0, 4.0, 8.0]])


def test_box_conversions_round_trip():
    xywh = np.array([[1.0, 2.0, 4.0, 8.0]])
    assert xywh_to_cxcywh(xywh).tolist() == [[3.0, 6.0, 4.0, 8.0]]
    np.testing.assert_allclose(cxcywh_to_xywh(xywh_to_cxcywh(xywh)), xywh)


def test_initiate_is_at_the_box_with_zero_velocity():
    mean, cov = ConstantVelocity().initiate(BOX)
    assert mean.tolist() == [[10, 20, 4, 8, 0, 0, 0, 0]]
    # Position std twice the noise (0.4, 0.8, ...), velocity ten times (0.25, 0.5, ...).
    np.testing.assert_allclose(np.diag(cov[0]),
                               [0.16, 0.64, 0.16, 0.64, 0.0625, 0.25, 0.0625, 0.25])


def test_predict_moves_by_the_velocity_and_grows_the_covariance():
    kf = ConstantVelocity()
    mean, cov = kf.initiate(BOX)
    mean[0, 4] = 2.0  # 2 px/frame to the right
    mean, cov = kf.predict(mean, cov)
    assert mean[0, :4].tolist() == [12, 20, 4, 8]
    # var(cx) = 0.16 + 0.0625 (velocity) + 0.2^2 (process); cov(cx, vx) = 0.0625;
    # var(vx) = 0.0625 + 0.025^2.
    assert cov[0, 0, 0] == pytest.approx(0.2625)
    assert cov[0, 0, 4] == pytest.approx(0.0625)
    assert cov[0, 4, 4] == pytest.approx(0.063125)


def test_frame_scale_multiplies_the_process_noise_only():
    mean, cov = ConstantVelocity(frame_scale=2.0).initiate(BOX)
    _, cov = ConstantVelocity(frame_scale=2.0).predict(mean, cov)
    assert cov[0, 0, 0] == pytest.approx(0.16 + 0.0625 + 0.4 ** 2)
    _, s = ConstantVelocity(frame_scale=2.0).project(mean, cov)
    assert s[0, 0, 0] - cov[0, 0, 0] == pytest.approx(0.2 ** 2)  # measurement noise unchanged


def test_update_moves_towards_the_measurement_by_the_gain():
    kf = ConstantVelocity()
    mean, cov = kf.predict(*kf.initiate(BOX))
    z = BOX + np.array([[1.0, 0, 0, 0]])
    new, new_cov = kf.update(mean, cov, z)
    s = 0.2625 + 0.04  # innovation variance of cx
    assert new[0, 0] == pytest.approx(10 + 0.2625 / s)
    assert new[0, 4] == pytest.approx(0.0625 / s)  # the velocity learns from the innovation
    assert new[0, 1:4].tolist() == pytest.approx([20, 4, 8])
    assert new_cov[0, 0, 0] == pytest.approx(0.2625 - 0.2625 ** 2 / s)
    np.testing.assert_allclose(new_cov[0], new_cov[0].T, atol=1e-12)


def test_gating_distance_is_the_squared_mahalanobis_distance():
    kf = ConstantVelocity()
    mean, cov = kf.predict(*kf.initiate(BOX))
    z = np.vstack([BOX, BOX + np.array([[1.0, 0, 0, 0]]), BOX + np.array([[0, 10.0, 0, 0]])])
    d = kf.gating_distance(mean, cov, z)
    assert d.shape == (1, 3)
    assert d[0, 0] == pytest.approx(0)
    assert d[0, 1] == pytest.approx(1 / 0.3025)
    assert d[0, 2] == pytest.approx(100 / (0.64 + 0.25 + 0.16 + 0.16))  # var(cy) + R
    assert d[0, 1] < CHI2_95_4DOF < d[0, 2]


def test_every_method_is_vectorised_over_tracks():
    kf = ConstantVelocity()
    boxes = np.array([[10.0, 20, 4, 8], [50, 60, 10, 20]])
    mean, cov = kf.predict(*kf.initiate(boxes))
    one = [kf.predict(*kf.initiate(b[None])) for b in boxes]
    for i, (m, c) in enumerate(one):
        np.testing.assert_allclose(mean[i], m[0])
        np.testing.assert_allclose(cov[i], c[0])
    new, _ = kf.update(mean, cov, boxes + 1)
    np.testing.assert_allclose(new[1], kf.update(one[1][0], one[1][1], boxes[1:] + 1)[0][0])
    assert kf.gating_distance(mean, cov, np.zeros((0, 4))).shape == (2, 0)


def _filter(kf: ConstantVelocity, zs: list[np.ndarray | None]):
    """Run the filter over measurements (None: a frame without one); per-frame histories."""
    mean, cov = kf.initiate(zs[0][None])
    hist = [(mean[0], cov[0], mean[0], cov[0])]
    for z in zs[1:]:
        mean, cov = kf.predict(mean, cov)
        prior = (mean[0], cov[0])
        if z is not None:
            mean, cov = kf.update(mean, cov, z[None])
        hist.append((*prior, mean[0], cov[0]))
    return [np.stack([h[i] for h in hist]) for i in range(4)]


def test_smoothing_keeps_the_last_state_and_uses_later_measurements():
    kf = ConstantVelocity()
    rng = np.random.default_rng(0)
    truth = [np.array([10.0 + 3 * k, 20, 4, 8]) for k in range(30)]
    zs = [t + rng.normal(0, 0.3, 4) * [1, 1, 0, 0] for t in truth]
    prior_m, prior_c, post_m, post_c = _filter(kf, zs)
    smoothed, _ = kf.smooth(prior_m, prior_c, post_m, post_c)
    np.testing.assert_allclose(smoothed[-1], post_m[-1])
    err = lambda m: np.abs(m[5:, 0] - np.array([t[0] for t in truth[5:]])).mean()  # noqa: E731
    assert err(smoothed) < 0.8 * err(post_m)  # later measurements help


def test_smoothing_through_a_gap_follows_the_motion():
    kf = ConstantVelocity()
    zs = [np.array([10.0 + 3 * k, 20, 4, 8]) for k in range(10)] + [None] * 5 + [
        np.array([10.0 + 3 * k, 20, 4, 8]) for k in range(15, 20)]
    smoothed, _ = kf.smooth(*_filter(kf, zs))
    np.testing.assert_allclose(smoothed[10:15, 0], [10.0 + 3 * k for k in range(10, 15)],
                               atol=0.5)


def test_filter_track_runs_the_filter_from_the_first_match_to_the_last():
    kf = ConstantVelocity(frame_scale=2.0, measurement_scale=3.0)
    boxes = np.array([[10.0 + 3 * k, 20, 4, 8] for k in (0, 1, 2, 5, 6)])
    states = filter_track(kf, track_rows([4, 5, 6, 9, 10], boxes))
    assert len(states[0]) == len(range(4, 11))
    zs = [boxes[0], boxes[1], boxes[2], None, None, boxes[3], boxes[4]]
    for got, want in zip(states, _filter(kf, zs), strict=True):
        np.testing.assert_allclose(got, want)


def test_the_scales_multiply_the_noise_standard_deviations():
    mean, _ = ConstantVelocity().initiate(BOX)
    zero = np.zeros((1, 8, 8))
    plain = ConstantVelocity(frame_scale=2.0)
    scaled = ConstantVelocity(frame_scale=2.0, process_scale=2.0, measurement_scale=3.0)
    # From a certain state, predict adds the process noise Q and project the measurement's R.
    np.testing.assert_allclose(scaled.predict(mean, zero)[1], 4 * plain.predict(mean, zero)[1])
    np.testing.assert_allclose(scaled.project(mean, zero)[1], 9 * plain.project(mean, zero)[1])
    np.testing.assert_allclose(scaled.initiate(BOX)[1], plain.initiate(BOX)[1])


def test_correct_is_update_with_its_innovation_and_covariance():
    kf = ConstantVelocity()
    mean, cov = kf.predict(*kf.initiate(BOX))
    box = BOX + np.array([[1.0, -2.0, 0.5, 0.0]])
    new_mean, new_cov, innovation, s = kf.correct(mean, cov, box)
    z_mean, z_cov = kf.project(mean, cov)
    np.testing.assert_allclose(innovation, box - z_mean)
    np.testing.assert_allclose(s, z_cov)
    for got, want in zip((new_mean, new_cov), kf.update(mean, cov, box), strict=True):
        np.testing.assert_array_equal(got, want)
