"""benchmarks/postprocess.py: ByteTrack's linear interpolation and StrongSORT's GSI."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tracker_proc.motformat import read_mot_file

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("postprocess",
                                               ROOT / "benchmarks" / "postprocess.py")
pp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pp)


def _track(track_id: int, frames, boxes) -> np.ndarray:
    frames = np.asarray(frames, dtype=float)
    rows = np.full((len(frames), 10), -1.0)
    rows[:, 0], rows[:, 1], rows[:, 6] = frames, track_id, 1.0
    rows[:, 2:6] = boxes
    return rows


def _line(frames) -> np.ndarray:
    """Boxes moving 3 px a frame right, 1 down, growing 0.5 px a frame."""
    f = np.asarray(frames, dtype=float)[:, None]
    return np.hstack([100 + 3 * f, 50 + f, 30 + 0.5 * f, 60 + 0.5 * f])


def test_a_gap_is_filled_linearly():
    frames = [1, 2, 3, 4, 5, 6, 10, 11]
    rows = _track(7, frames, _line(frames))
    out = pp.linear_interpolation(rows, max_gap=3)
    assert out[:, 0].tolist() == list(range(1, 12))
    assert (out[:, 1] == 7).all()
    np.testing.assert_allclose(out[:, 2:6], _line(range(1, 12)))


def test_a_gap_longer_than_max_gap_is_not_filled():
    frames = [1, 2, 3, 4, 5, 6, 11, 12]  # 4 missing frames
    rows = _track(1, frames, _line(frames))
    assert pp.linear_interpolation(rows, max_gap=3)[:, 0].tolist() == frames
    assert len(pp.linear_interpolation(rows, max_gap=4)) == 12


def test_short_tracks_are_left_as_they_are():
    frames = [1, 2, 5, 6, 7]  # 5 rows: ByteTrack interpolates only more than n_min = 5
    rows = _track(1, frames, _line(frames))
    assert len(pp.linear_interpolation(rows, max_gap=5)) == 5
    assert len(pp.linear_interpolation(rows, max_gap=5, min_rows=4)) == 7


def test_tracks_are_filled_apart_and_written_by_frame_then_id():
    a = _track(2, [1, 2, 3, 4, 5, 6, 8], _line([1, 2, 3, 4, 5, 6, 8]))
    b = _track(1, [1, 2, 3, 4, 5, 6, 9], _line([1, 2, 3, 4, 5, 6, 9]) + 200)
    out = pp.linear_interpolation(np.vstack([a, b]), max_gap=2)
    key = out[:, 0] * 10 + out[:, 1]
    assert (np.diff(key) > 0).all()
    np.testing.assert_allclose(out[(out[:, 0] == 7) & (out[:, 1] == 2), 2:6], _line([7]))
    np.testing.assert_allclose(out[(out[:, 0] == 8) & (out[:, 1] == 1), 2:6], _line([8]) + 200)
    assert not ((out[:, 0] == 9) & (out[:, 1] == 2)).any()


def test_max_gap_scales_with_the_frame_rate():
    assert pp.max_gap_for(30) == 18
    assert pp.max_gap_for(7) == 4
    assert pp.max_gap_for(1.75) == 1


def test_strongsort_length_scale():
    assert pp.gp_length_scale(100) == pytest.approx(10 * np.log(10))
    assert pp.gp_length_scale(5000) == pytest.approx(0.1)
    assert pp.gp_length_scale(1) == pytest.approx(10 * np.log(1000))  # tau**2 never binds


def test_gsi_smooths_a_noisy_line():
    frames = np.arange(1, 61)
    truth = _line(frames)
    noisy = truth + np.random.default_rng(0).normal(0, 4, truth.shape)
    out = pp.gaussian_smoothed_interpolation(_track(1, frames, noisy), max_gap=18)
    before = np.sqrt(np.mean((noisy - truth) ** 2))
    after = np.sqrt(np.mean((out[:, 2:6] - truth) ** 2))
    assert after < before / 2


def test_gsi_keeps_a_clean_line_and_fills_its_gap():
    frames = [*range(1, 21), *range(25, 41)]
    out = pp.gaussian_smoothed_interpolation(_track(1, frames, _line(frames)), max_gap=4)
    assert out[:, 0].tolist() == list(range(1, 41))
    np.testing.assert_allclose(out[:, 2:6], _line(range(1, 41)), atol=0.5)


def test_gsi_length_scale_follows_the_frame_rate():
    """At 7.5 frames/s a track of n boxes lasts 4n frames at 30 frames/s: its length scale is
    that of 4n boxes, divided by 4."""
    frames = np.arange(1, 31)
    noisy = _line(frames) + np.random.default_rng(1).normal(0, 4, (30, 4))
    out = pp.gaussian_smoothed_interpolation(_track(1, frames, noisy), 4, fps=7.5)
    want = pp.gp_smooth(frames.astype(float), noisy, pp.gp_length_scale(120) / 4)
    np.testing.assert_allclose(out[:, 2:6], want)
    at_30 = pp.gaussian_smoothed_interpolation(_track(1, frames, noisy), 4)
    assert not np.allclose(at_30[:, 2:6], want)


def test_empty_results():
    empty = np.zeros((0, 10))
    assert pp.linear_interpolation(empty, 4).shape == (0, 10)
    assert pp.gaussian_smoothed_interpolation(empty, 4).shape == (0, 10)


def test_cli_writes_a_results_file(tmp_path):
    frames = [1, 2, 3, 4, 5, 6, 9]
    src = tmp_path / "in.txt"
    np.savetxt(src, _track(3, frames, _line(frames)), delimiter=",", fmt="%.3f")
    assert pp.main([str(src), str(tmp_path / "out.txt"), "--method", "li", "--fps", "7"]) == 0
    out = read_mot_file(tmp_path / "out.txt")
    assert out[:, 0].tolist() == list(range(1, 10))
    np.testing.assert_allclose(out[:, 2:6], _line(range(1, 10)), atol=0.01)
