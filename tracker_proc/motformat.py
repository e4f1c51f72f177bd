"""The MOTChallenge text format: detections, ground truth and results files.

Boxes are kept as the files give them: 1-based ``x, y`` of the top-left corner plus ``w, h``.
Every parse error names the file and line at fault.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from collections.abc import Sequence as Seq
from pathlib import Path

import numpy as np

from shared.files import atomic_write
from tracker_proc.trackers.scores import raw_score_mask, scores_are_raw


class MotFormatError(ValueError):
    """A MOTChallenge file or folder does not follow the format."""


def read_mot_file(path: str | os.PathLike, min_cols: int = 6) -> np.ndarray:
    """Read a MOTChallenge text file (det, gt or results) into an ``(N, 10)`` float64 array.

    Rows shorter than 10 columns are padded with -1 (MOT16+ gt files have 9). Blank lines are
    skipped. Any other line that is not ``min_cols`` or more comma-separated numbers raises
    :class:`MotFormatError` naming ``path:line``.
    """
    return read_mot_rows(path, min_cols)[0]


def read_mot_rows(path: str | os.PathLike, min_cols: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_mot_file`, with the 1-based line number of each row (an ``(N,)`` int array),
    so that later checks can name the line at fault."""
    path = Path(path)
    rows: list[list[float]] = []
    linenos: list[int] = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MotFormatError(f"{path}: cannot read: {exc}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        parts = [p.strip() for p in line.replace(" ", ",").split(",") if p.strip()]
        if len(parts) < min_cols or len(parts) > 10:
            raise MotFormatError(
                f"{path}:{lineno}: expected {min_cols} to 10 comma-separated numbers, "
                f"got {len(parts)}: {line[:80]!r}"
            )
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise MotFormatError(f"{path}:{lineno}: not a number in {line[:80]!r}") from None
        if not all(np.isfinite(values)):
            raise MotFormatError(f"{path}:{lineno}: non-finite value in {line[:80]!r}")
        if values[0] < 1 or values[0] != int(values[0]):
            raise MotFormatError(
                f"{path}:{lineno}: frame must be a positive integer, got {parts[0]}")
        rows.append(values + [-1.0] * (10 - len(values)))
        linenos.append(lineno)
    if not rows:
        return np.zeros((0, 10), dtype=np.float64), np.zeros(0, dtype=np.int64)
    return np.asarray(rows, dtype=np.float64), np.asarray(linenos, dtype=np.int64)


def detections_by_frame(rows: np.ndarray) -> dict[int, np.ndarray]:
    """Detection rows (:func:`read_mot_file`) grouped as frame -> ``(N, 5)`` array of
    ``x, y, w, h, score``, each frame's rows in file order."""
    detections: dict[int, np.ndarray] = {}
    if len(rows):
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        frames = rows[:, 0].astype(int)
        for f in np.unique(frames):
            detections[int(f)] = rows[frames == f][:, [2, 3, 4, 5, 6]].copy()
    return detections


def write_results(path: str | os.PathLike, rows: Iterable[Seq[float]]) -> None:
    """Write tracker output as ``frame,id,x,y,w,h,1,-1,-1,-1`` lines, atomically and durably
    (:func:`shared.files.atomic_write`).

    ``rows`` holds ``(frame, id, x, y, w, h)``; they are sorted by frame then id so that the file
    is a pure function of the rows, whatever order they came in.
    """
    text = format_rows(rows)
    atomic_write(Path(path), lambda fh: fh.write(text.encode()))


def format_rows(rows: Iterable[Seq[float]]) -> str:
    """``(frame, id, x, y, w, h)`` rows as MOT results lines, sorted by frame then id (the
    results file's and the online rows' one format)."""
    ordered = sorted((int(r[0]), int(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]))
                     for r in rows)
    return "".join(f"{f},{i},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,-1,-1,-1\n"
                   for f, i, x, y, w, h in ordered)


def load_detections(det_path: Path, length: int | None,
                    ) -> tuple[dict[int, np.ndarray], dict[str, int], list[str]]:
    """A detections file (a folder's ``det/det.txt``, a video's ``--det``) parsed and vetted
    (:func:`_vet_detections`): the rows by frame (:func:`detections_by_frame`), the rows
    skipped by reason and the notes. ``length``: the sequence's last frame, or None when it is
    not known (a video's container only estimates it), which keeps rows of any frame."""
    rows, lines = read_mot_rows(det_path)
    skipped: dict[str, int] = {}
    notes: list[str] = []
    if len(rows):
        rows = _vet_detections(det_path, rows, lines, length, skipped, notes)
    return detections_by_frame(rows), skipped, notes


def _vet_detections(det_path: Path, rows: np.ndarray, lines: np.ndarray, length: int | None,
                    skipped: dict[str, int], notes: list[str]) -> np.ndarray:
    """Leave out the rows no frame can use, counted in ``skipped`` and noted once per kind
    (naming the first line); note rows out of frame order (they are sorted, not refused) and
    scores that are not probabilities (:func:`_note_raw_scores`). ``length``
    None: no check of rows beyond the end."""
    if len(rows) > 1 and (back := np.flatnonzero(np.diff(rows[:, 0]) < 0)).size:
        i = back[0] + 1
        notes.append(f"{det_path}:{lines[i]}: frame {rows[i, 0]:.0f} after frame "
                     f"{rows[i - 1, 0]:.0f}: rows are out of frame order (taken in frame order)")
    checks = (
        ("invalid_boxes", lambda r: (r[:, 4] <= 0) | (r[:, 5] <= 0),
         lambda r: f"a box of zero or negative size (w {r[4]:g}, h {r[5]:g})"),
        ("rows_beyond_end", lambda r: r[:, 0] > (sys.maxsize if length is None else length),
         lambda r: f"frame {r[0]:.0f} is beyond the sequence's last frame, {length}"),
    )
    for key, test, what in checks:
        bad = test(rows)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            skipped[key] = int(bad.sum())
            notes.append(f"{det_path}:{lines[i]}: {what(rows[i])}: {skipped[key]} such rows "
                         f"skipped (run.json {key})")
            rows, lines = rows[~bad], lines[~bad]
    _note_raw_scores(det_path, rows, lines, notes)
    return rows


def _note_raw_scores(det_path: Path, rows: np.ndarray, lines: np.ndarray,
                     notes: list[str]) -> None:
    """Note a file whose scores are not probabilities: any other than -1 (MOTChallenge's "no
    score") outside ``[0, 1]``.

    Thresholds such as the hybrid tracker's confident 0.5 only mean something for a probability.
    Raw detector scores (DPM's SVM margins, ACF's boosted sums) share no scale with it, and
    taking the few that happen to fall in ``[0, 1]`` as probabilities would drop or demote
    detections by accident: the whole file's scores are raw (:func:`has_raw_scores`), and the
    hybrid tracker calibrates them (:mod:`tracker_proc.trackers.scores`).
    """
    odd = raw_score_mask(rows[:, 6])
    if odd.any():
        i = int(np.flatnonzero(odd)[0])
        notes.append(f"{det_path}:{lines[i]}: score {rows[i, 6]:g} is outside [0, 1] "
                     f"({int(odd.sum())} such rows): the file's scores are not probabilities; "
                     "the hybrid tracker calibrates them from its own tracks (run.json "
                     "score_calibration)")


def has_raw_scores(detections: dict[int, np.ndarray]) -> bool:
    """Whether the scores of a detections file (:func:`load_detections`'s rows by frame) are
    raw values rather than probabilities (:func:`_note_raw_scores`)."""
    return any(scores_are_raw(rows[:, 4]) for rows in detections.values())
