"""The smoother's noise fitted to tracks by maximum likelihood."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tracker_proc.trackers.kalman import ConstantVelocity, track_rows
from tracker_proc.trackers.noise_fit import fit_noise, negative_log_likelihood


def _simulate(model: ConstantVelocity, n_tracks: int, length: int, seed: int,
              missing: float = 0.0) -> list[np.ndarray]:
    """Tracks drawn from ``model`` itself: its process noise moves each box, its measurement
    noise jitters what is observed, and a fraction ``missing`` of the frames is not observed."""
    rng = np.random.default_rng(seed)
    tracks = []
    for _ in range(n_tracks):
        state = np.array([rng.uniform(100, 500), rng.uniform(100, 300), 40, 100,
                          rng.normal(0, 2), rng.normal(0, 1), 0, 0], dtype=np.float64)
        rows = np.full((length, 4), np.nan)
        for j in range(length):
            if j:
                s = np.tile(state[2:4], 2)
                std = np.concatenate([model.std_position * s, model.std_velocity * s])
                state[:4] += state[4:]
                state += rng.normal(0, 1, 8) * std * model.frame_scale * model.process_scale
            if j == 0 or rng.random() >= missing:
                std_z = model.measurement_scale * model.std_position * np.tile(state[2:4], 2)
                rows[j] = state[:4] + rng.normal(0, 1, 4) * std_z
        tracks.append(rows)
    return tracks


def test_track_rows_leave_the_frames_without_a_match_empty():
    rows = track_rows([3, 4, 7], np.arange(12.0).reshape(3, 4))
    assert rows.shape == (5, 4)
    np.testing.assert_array_equal(rows[[0, 1, 4]], np.arange(12.0).reshape(3, 4))
    assert np.isnan(rows[2:4]).all()


# A slow camera whose detector wobbles more than DeepSORT's noise says, and a fast one whose
# detector wobbles less.
@pytest.mark.parametrize("frame_scale, process, measurement", [(4.0, 0.3, 1.5), (1.0, 1.0, 0.5)])
def test_fit_recovers_the_noise_the_tracks_were_drawn_with(frame_scale, process, measurement):
    base = ConstantVelocity(frame_scale=frame_scale)
    truth = dataclasses.replace(base, process_scale=process, measurement_scale=measurement)
    tracks = _simulate(truth, n_tracks=40, length=80, seed=1, missing=0.2)
    fitted = fit_noise(base, tracks)
    assert fitted.process_scale == pytest.approx(process, rel=0.15)
    assert fitted.measurement_scale == pytest.approx(measurement, rel=0.15)
    assert negative_log_likelihood(fitted, tracks) < negative_log_likelihood(base, tracks)
    # What the fit changes is the noise only.
    assert (fitted.std_position, fitted.std_velocity, fitted.frame_scale) == (
        base.std_position, base.std_velocity, base.frame_scale)


def test_too_few_measurements_leave_the_model_as_it_is():
    base = ConstantVelocity()
    tracks = _simulate(dataclasses.replace(base, measurement_scale=3.0), 2, 10, seed=0)
    assert fit_noise(base, tracks, min_measurements=50) is base
    assert fit_noise(base, []) is base


def test_the_likelihood_skips_each_tracks_first_measurement_and_its_gaps():
    model = ConstantVelocity()
    one = _simulate(model, 1, 30, seed=2, missing=0.3)[0]
    value = negative_log_likelihood(model, [one])
    assert np.isfinite(value)
    # A track of one measurement adds nothing; tracks are scored alike in any order.
    lone = one[:1]
    assert negative_log_likelihood(model, [one, lone]) == pytest.approx(value)
    two = _simulate(model, 1, 50, seed=3)[0]
    assert negative_log_likelihood(model, [one, two]) == pytest.approx(
        negative_log_likelihood(model, [two, one]))


def test_a_long_run_is_fitted_on_its_longest_tracks_first_frames_only():
    base = ConstantVelocity(frame_scale=2.0)
    drawn = _simulate(dataclasses.replace(base, measurement_scale=2.0), 6, 90, seed=4)
    tracks = [t[:n] for t, n in zip(drawn, (30, 90, 50, 70, 20, 60), strict=True)]
    longest = [tracks[1][:40], tracks[3][:40], tracks[5][:40]]
    assert fit_noise(base, tracks, max_tracks=3, max_frames=40) == fit_noise(base, longest)
    assert fit_noise(base, tracks, max_tracks=3, max_frames=40) != fit_noise(base, tracks)
