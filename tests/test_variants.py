"""The detection-condition suite (benchmarks/variants.py): each case a pure function of its
source, and ``--draw`` the same conditions drawn again."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks import variants as V
from tools.synth import make_sequence
from tracker_proc.motformat import read_mot_file
from tracker_proc.sources.folder import load_sequence

FRAMES = 40
DRAWN = [c for c in V.CASES if c not in V.FIXED]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("src"), name="SRC", num_frames=FRAMES,
                         seed=3)


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _content(digests: dict[str, str]) -> dict[str, str]:
    """A sequence's files but ``seqinfo.ini`` (which names it)."""
    return {k: v for k, v in digests.items() if k != "seqinfo.ini"}


def _write(source: Path, out: Path, *flags: str) -> dict[str, dict[str, str]]:
    assert V.main(["--src", str(source), "--out", str(out), *flags]) == 0
    return {p.name: _digests(p) for p in sorted(out.iterdir())}


def test_every_draw_is_a_pure_function_of_the_source(source, tmp_path):
    draw0 = _write(source, tmp_path / "a")
    assert sorted(draw0) == sorted(f"SRC-{c}" for c in V.CASES)
    assert _write(source, tmp_path / "b") == draw0
    drawn = _write(source, tmp_path / "c", "--draw", "1")
    assert sorted(drawn) == sorted(f"SRC-{c}-D1" for c in DRAWN)  # nothing to draw: skipped
    assert _write(source, tmp_path / "d", "--draw", "1") == drawn
    again = _write(source, tmp_path / "e", "--draw", "2")
    for case in DRAWN:
        one, two, zero = (_content(d) for d in (drawn[f"SRC-{case}-D1"],
                                                again[f"SRC-{case}-D2"], draw0[f"SRC-{case}"]))
        if case == "DROPOCCLUDER":  # 40 frames are within the first stand but at draw 2
            assert two != zero and one == zero
        elif case == "HALFFPS":  # every other frame has two phases only: draw 2 is draw 0
            assert one != zero and two == zero
        else:
            assert len({one["det/det.txt"], two["det/det.txt"], zero["det/det.txt"]}) == 3, case


@pytest.mark.parametrize("case", ["WEAKDET", "JITTER", "DROPRANDOM", "FALSEPOS"])
def test_a_random_case_drawn_again_keeps_its_frames_and_its_condition(source, tmp_path, case):
    seq = load_sequence(source)
    det, gt = read_mot_file(source / "det" / "det.txt"), read_mot_file(seq.gt_path)
    roots = []
    for draw in (0, 1):
        roots.append(tmp_path / f"d{draw}")
        V.CASES[case](seq, det, gt, roots[-1], draw=draw)
    a, b = (read_mot_file(r / "det" / "det.txt") for r in roots)
    assert not np.array_equal(a, b)
    assert (roots[0] / "gt" / "gt.txt").read_bytes() == (roots[1] / "gt" / "gt.txt").read_bytes()
    if case in ("WEAKDET", "DROPRANDOM"):  # the same share dropped, other boxes
        share = 0.25 if case == "WEAKDET" else 0.4
        for rows in (a, b):
            assert abs(1 - len(rows) / len(det) - share) < 0.12
    if case == "FALSEPOS":
        assert abs(len(a) - len(b)) < 0.25 * len(a)


def test_a_subsampled_case_drawn_again_starts_at_the_next_frame(source, tmp_path):
    seq = load_sequence(source)
    det, gt = read_mot_file(source / "det" / "det.txt"), read_mot_file(seq.gt_path)
    root = tmp_path / "q"
    V.subsample(seq, det, gt, root, step=4, draw=1)
    assert cv2.imread(str(root / "img1" / "000001.jpg")) is not None
    assert (root / "img1" / "000001.jpg").read_bytes() == seq.frame_path(2).read_bytes()
    assert (root / "img1" / "000003.jpg").read_bytes() == seq.frame_path(10).read_bytes()
    out = read_mot_file(root / "gt" / "gt.txt")
    np.testing.assert_array_equal(out[out[:, 0] == 3, 1:], gt[gt[:, 0] == 10, 1:])
    assert load_sequence(root).num_frames == len(range(2, FRAMES + 1, 4))


def test_the_occluders_schedule_shifts_by_quarters_of_its_cycle():
    fps, frames = 2.0, np.arange(1, 41)  # stands 10 frames, gone 10
    standing = [np.array([bool(b) for b in V.occluder_bands(640, frames, fps, draw=d)])
                for d in range(5)]
    assert standing[0][:10].all() and not standing[0][10:20].any()
    assert standing[1][:5].all() and not standing[1][5:15].any() and standing[1][15:25].all()
    np.testing.assert_array_equal(standing[2], ~standing[0])  # half a cycle: the opposite
    np.testing.assert_array_equal(standing[4], standing[0])  # a whole cycle: the same


def test_a_negative_draw_is_refused(source, tmp_path):
    with pytest.raises(SystemExit):
        V.main(["--src", str(source), "--out", str(tmp_path), "--draw", "-1"])
