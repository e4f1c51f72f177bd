"""Offline post-processing of any MOTChallenge results file: the peers' own gap filling and
smoothing, written here so that every tracker's results can be given the same treatment.

    .venv/bin/python benchmarks/postprocess.py IN.txt OUT.txt --method li|gsi --fps F
                                                [--max-gap N] [--tau T]

- :func:`linear_interpolation`: ByteTrack's (Zhang et al., *ByteTrack: Multi-Object Tracking
  by Associating Every Detection Box*, ECCV 2022; its ``tools/interpolation.py``): within each
  track, the boxes of a gap of at most ``max_gap`` missing frames are interpolated linearly
  between the boxes either side. ByteTrack's ``n_dti = 20`` fills a gap when the two frames
  either side differ by less than 20, that is up to 18 missing frames at MOTChallenge's
  30 frames/s (0.6 s), in tracks of more than ``n_min = 5`` boxes.
- :func:`gaussian_smoothed_interpolation`: StrongSORT's GSI (Du et al., *StrongSORT: Make
  DeepSORT Great Again*, IEEE TMM 2023): the same linear interpolation (StrongSORT's
  ``interval = 20``, again up to 18 missing frames, every track), then each track's ``x``,
  ``y``, ``w`` and ``h`` are replaced by the posterior mean of a Gaussian process regression
  on the frame number: an RBF kernel of unit variance and fixed length scale
  ``clip(tau * log(tau**3 / n), 1 / tau, tau**2)`` for a track of ``n`` boxes (after
  interpolation), ``tau = 10``, a zero prior mean and a noise variance of 1e-10
  (scikit-learn's ``GaussianProcessRegressor`` default, which StrongSORT uses). So short
  tracks are smoothed over many frames and long ones hardly at all.

**Frame rate.** Both papers set their frame counts for 30 frames/s. Here they are taken as
durations: :func:`max_gap_for` scales the 18 missing frames to the sequence's rate (PETS09's
7 frames/s: 4), and the GSI length scale is computed with ``n`` and the result counted in
30 frames/s frames (a track of ``n`` boxes at ``fps`` lasts ``n * 30 / fps`` of them), then
converted back to the sequence's frames, so a track of a given duration is smoothed over the
same seconds at any frame rate. ``fps=30`` reproduces the papers' settings exactly; passing
``fps=30`` for a slower sequence applies their frame counts as they are (longer gaps in time).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from scipy.linalg import cho_factor, cho_solve

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker_proc.motformat import read_mot_file, write_results  # noqa: E402

#: The frame rate both papers' frame counts are for.
REFERENCE_FPS = 30.0
#: ByteTrack's and StrongSORT's gap: frames either side differ by less than 20.
REFERENCE_MAX_GAP = 18
#: ByteTrack's ``n_min``: only tracks of more than this many boxes are interpolated.
BYTETRACK_MIN_ROWS = 5
#: StrongSORT's ``tau``.
STRONGSORT_TAU = 10.0
#: scikit-learn's default ``alpha``, the noise variance StrongSORT's regression runs with.
GP_NOISE = 1e-10


def max_gap_for(fps: float, reference_gap: int = REFERENCE_MAX_GAP) -> int:
    """The papers' gap of ``reference_gap`` missing frames at 30 frames/s, as frames of a
    sequence at ``fps`` (the same duration, rounded; at least 1)."""
    return max(1, round(reference_gap * fps / REFERENCE_FPS))


def _tracks(rows: np.ndarray) -> Iterator[np.ndarray]:
    """Each track's rows, in frame order, tracks in id order."""
    rows = rows[np.lexsort((rows[:, 0], rows[:, 1]))]
    ids = rows[:, 1]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    yield from np.split(rows, starts[1:])


def _sorted(rows: np.ndarray) -> np.ndarray:
    """Rows by frame, then id: how results files are written."""
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def _fill_gaps(track: np.ndarray, max_gap: int) -> np.ndarray:
    """One track's rows with the frames of each gap of 1 to ``max_gap`` missing frames added,
    their boxes interpolated linearly (other columns copied from the row before the gap)."""
    frames = track[:, 0]
    step = np.diff(frames)
    filled = [track]
    for i in np.flatnonzero((step > 1) & (step <= max_gap + 1)):
        n = int(step[i])
        t = np.arange(1, n)[:, None] / n
        new = np.repeat(track[i:i + 1], n - 1, axis=0)
        new[:, 0] = frames[i] + np.arange(1, n)
        new[:, 2:6] = track[i, 2:6] + t * (track[i + 1, 2:6] - track[i, 2:6])
        filled.append(new)
    out = np.concatenate(filled)
    return out[np.argsort(out[:, 0], kind="stable")]


def linear_interpolation(rows: np.ndarray, max_gap: int,
                         min_rows: int = BYTETRACK_MIN_ROWS) -> np.ndarray:
    """Fill each track's short gaps with linearly interpolated boxes (ByteTrack).

    Parameters
    ----------
    rows : np.ndarray
        ``(N, >=6)`` results rows ``frame, id, x, y, w, h, ...``
        (:func:`tracker_proc.motformat.read_mot_file`).
    max_gap : int
        The most missing frames a gap may have to be filled, in the sequence's frames
        (:func:`max_gap_for`); longer gaps are left as they are.
    min_rows : int
        Only tracks of more than this many rows are filled (ByteTrack's ``n_min``); the others
        are kept unchanged.

    Returns
    -------
    np.ndarray
        The rows and the interpolated ones, by frame then id.
    """
    if not len(rows):
        return rows.copy()
    tracks = [_fill_gaps(t, max_gap) if len(t) > min_rows else t for t in _tracks(rows)]
    return _sorted(np.concatenate(tracks))


def gp_length_scale(n: float, tau: float = STRONGSORT_TAU) -> float:
    """StrongSORT's RBF length scale for a track of ``n`` boxes:
    ``clip(tau * log(tau**3 / n), 1 / tau, tau**2)`` (both in frames at 30 frames/s)."""
    return float(np.clip(tau * np.log(tau ** 3 / n), 1 / tau, tau ** 2))


def gp_smooth(t: np.ndarray, y: np.ndarray, length_scale: float,
              noise: float = GP_NOISE) -> np.ndarray:
    """Posterior mean, at the inputs themselves, of a zero-mean Gaussian process with a
    unit-variance RBF kernel fitted to ``y`` (``(n,)`` or ``(n, k)``) at ``t`` (``(n,)``):
    ``K (K + noise I)^-1 y``, the closed form of Rasmussen and Williams (2006), eq. 2.25.

    With a noise variance as small as StrongSORT's, the smoothing comes from the kernel:
    variations faster than the length scale lie in directions of ``K`` whose eigenvalues fall
    below ``noise`` and are removed, slower ones are kept.
    """
    d = t[:, None] - t[None, :]
    k = np.exp(-0.5 * (d / length_scale) ** 2)
    factor = cho_factor(k + noise * np.eye(len(t)), lower=True)
    return k @ cho_solve(factor, y)


def gaussian_smoothed_interpolation(rows: np.ndarray, max_gap: int,
                                    tau: float = STRONGSORT_TAU,
                                    fps: float = REFERENCE_FPS) -> np.ndarray:
    """StrongSORT's GSI: :func:`linear_interpolation` of every track (no minimum length), then
    each track's boxes smoothed by Gaussian process regression on the frame number.

    Parameters
    ----------
    rows : np.ndarray
        ``(N, >=6)`` results rows ``frame, id, x, y, w, h, ...``.
    max_gap : int
        The most missing frames a gap may have to be filled, in the sequence's frames.
    tau : float
        StrongSORT's ``tau``, for 30 frames/s (:func:`gp_length_scale`).
    fps : float
        The sequence's frame rate: the length scale is found for the track's duration in
        frames at 30 frames/s and converted to the sequence's frames.

    Returns
    -------
    np.ndarray
        The smoothed rows and the interpolated ones, by frame then id.
    """
    if not len(rows):
        return rows.copy()
    per_frame = REFERENCE_FPS / fps  # reference frames per frame of the sequence
    smoothed = []
    for track in _tracks(linear_interpolation(rows, max_gap, min_rows=0)):
        scale = gp_length_scale(len(track) * per_frame, tau) / per_frame
        track = track.copy()
        track[:, 2:6] = gp_smooth(track[:, 0], track[:, 2:6], scale)
        smoothed.append(track)
    return _sorted(np.concatenate(smoothed))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="MOTChallenge results file")
    p.add_argument("dst", type=Path)
    p.add_argument("--method", choices=("li", "gsi"), required=True)
    p.add_argument("--fps", type=float, default=REFERENCE_FPS,
                   help="the sequence's frame rate (seqinfo.ini); 30: the papers' frame counts")
    p.add_argument("--max-gap", type=int, help="missing frames filled at most (default: 18 "
                                               "at 30 frames/s, scaled to --fps)")
    p.add_argument("--tau", type=float, default=STRONGSORT_TAU)
    args = p.parse_args(argv)
    rows = read_mot_file(args.src)
    gap = args.max_gap if args.max_gap is not None else max_gap_for(args.fps)
    out = (linear_interpolation(rows, gap) if args.method == "li"
           else gaussian_smoothed_interpolation(rows, gap, args.tau, args.fps))
    write_results(args.dst, out[:, :6])
    print(f"{args.dst}: {len(rows)} rows in, {len(out)} out (max gap {gap} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
