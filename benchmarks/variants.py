"""PETS09-S2L1 made into a suite of other conditions, to check defaults on data they were not
chosen on.

    .venv/bin/python benchmarks/variants.py [--src DIR] [--out DIR] [--cases NAME ...] [--draw K]
    .venv/bin/python launch.py --seq out/variants/* --tracker hybrid [--no-learning]
    .venv/bin/python benchmarks/bench_trackers.py --peers --suite out/variants

Writes one MOTChallenge sequence per case under ``--out``, named ``<name>-<CASE>``; each is
a pure function of the source (fixed seeds, one per case). Ground truth is the source's,
renumbered or rescaled with the frames where they are.

``--draw K`` (K > 0) writes ``<name>-<CASE>-D<K>`` instead: the same condition drawn again,
the held-out check of a default chosen on draw 0. The random cases take the random stream
``[seed, K]`` instead of their ``seed``; the subsampled ones start at frame ``1 + K mod step``
instead of the first; the occluders' schedule is shifted by ``K`` quarters of its 10 s cycle
(K = 2: gone for the first 5 s, then standing). Resizing and re-encoding have nothing to draw
and are skipped. The cases:

Frame rate and image
  - ``HALFFPS``: every other frame (frames, detections and ground truth renumbered), at half
    the frame rate (PETS09: 3.5 frames/s);
  - ``QUARTERFPS``: every fourth frame, at a quarter of the frame rate (1.75 frames/s);
  - ``HALFSIZE``: frames resized to half their width and height (area averaging, JPEG
    quality 90), boxes halved;
  - ``LOWRES``: the same at a quarter of the size (PETS09: 192x144, a person some 10x20 px);
  - ``JPEG20``: every frame re-encoded at JPEG quality 20, detections and size unchanged.

Detector
  - ``WEAKDET``: a quarter of the detections dropped at random and the rest jittered by 5% of
    their size (seed 0);
  - ``JITTER``: box noise only: every detection kept, its ``x, y, w, h`` each moved by a
    normal draw of standard deviation 10% of its width (``x, w``) or height (``y, h``)
    (seed 1);
  - ``DROPRANDOM``: 40% of the detections dropped at random, the rest unchanged (seed 2);
  - ``DROPOCCLUDER``: two synthetic vertical occluders, bands of a twelfth of the width
    (PETS09: 64 px) over the full height, centred at a third and two thirds of the width,
    standing for 5 s and gone for the next 5 s, in turn from the first frame; while they
    stand they are painted mid-grey on the frames (those written at JPEG quality 95, the
    others copied) and every detection at least half of whose width they cover is removed;
  - ``FALSEPOS``: the true detections plus injected false positives (seed 3), every score on a
    raw, uncalibrated scale. False positives: short spurious tracklets, a Poisson number
    (mean 0.4) starting at each frame, each lasting 2 to 6 frames (uniform), drifting by a
    normal velocity of 2 px a frame per axis; and 6 static background boxes, each at a fixed
    random place, firing in each frame with probability 0.3. Every false box takes the size
    of a random true detection, lies inside the frame, and is jittered by 3% of its size in
    each frame. Each box has a latent confidence: a true detection its detector score (PETS09:
    0.5 to 1), a false one a Beta(2, 3) draw (mean 0.4, 31% above 0.5), so that true boxes
    score higher on average but the two overlap. The file's score is
    ``-0.5 + 140.5 * latent``, an affine map onto [-0.5, 140], the range of MOTChallenge's
    public DPM detections: raw scores, not probabilities (``bench_trackers.py`` also runs a
    copy with the scores mapped back onto [0, 1] by their lowest and highest, which recovers
    the latent confidences to within 1%).

The source is ``../shared/data/PETS09-S2L1`` by default; it is never copied into the project.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker_proc.motformat import read_mot_file  # noqa: E402
from tracker_proc.sources.folder import load_sequence  # noqa: E402

#: The range of MOTChallenge's public DPM scores, onto which FALSEPOS maps its confidences.
RAW_SCORE_RANGE = (-0.5, 140.0)


def _save(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, delimiter=",", fmt="%.3f")


def _seqinfo(root: Path, length: int, fps: float, width: int, height: int) -> None:
    (root / "seqinfo.ini").write_text(
        f"[Sequence]\nname={root.name}\nimDir=img1\nframeRate={fps:g}\nseqLength={length}\n"
        f"imWidth={width}\nimHeight={height}\nimExt=.jpg\n")


def _same_frames(seq, det: np.ndarray, gt: np.ndarray, root: Path) -> None:
    """The source's frames and ground truth with the detections ``det``."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copytree(seq.root / seq.info.im_dir, root / "img1", dirs_exist_ok=True)
    _save(root / "det" / "det.txt", det)
    _save(root / "gt" / "gt.txt", gt)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, seq.info.width, seq.info.height)


def _rng(seed: int, draw: int) -> np.random.Generator:
    """A case's random stream: its own ``seed`` at draw 0, an independent one per other draw."""
    return np.random.default_rng([seed, draw] if draw else seed)


def subsample(seq, det: np.ndarray, gt: np.ndarray, root: Path, step: int = 2,
              draw: int = 0) -> None:
    """Every ``step``-th frame from frame ``1 + draw mod step``, renumbered, at the frame rate
    over ``step``."""
    keep = np.arange(1 + draw % step, seq.num_frames + 1, step)
    renumber = {int(f): i for i, f in enumerate(keep, 1)}
    (root / "img1").mkdir(parents=True, exist_ok=True)
    for f, i in renumber.items():
        shutil.copy(seq.frame_path(f), root / "img1" / f"{i:06d}{seq.info.im_ext}")
    for name, rows in (("det/det.txt", det), ("gt/gt.txt", gt)):
        rows = rows[np.isin(rows[:, 0], keep)].copy()
        rows[:, 0] = [renumber[int(f)] for f in rows[:, 0]]
        _save(root / name, rows)
    _seqinfo(root, len(keep), seq.info.frame_rate / step, seq.info.width, seq.info.height)


def resize(seq, det: np.ndarray, gt: np.ndarray, root: Path, factor: int = 2) -> None:
    """Frames shrunk ``factor`` times (area averaging), boxes with them."""
    (root / "img1").mkdir(parents=True, exist_ok=True)
    for f in range(1, seq.num_frames + 1):
        image = cv2.imread(str(seq.frame_path(f)))
        small = cv2.resize(image, (image.shape[1] // factor, image.shape[0] // factor),
                           interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(root / "img1" / f"{f:06d}.jpg"), small, [cv2.IMWRITE_JPEG_QUALITY, 90])
    for name, rows in (("det/det.txt", det), ("gt/gt.txt", gt)):
        rows = rows.copy()
        rows[:, 2:4] = (rows[:, 2:4] - 1) / factor + 1  # 1-based corners
        rows[:, 4:6] /= factor
        _save(root / name, rows)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, small.shape[1], small.shape[0])


def jpeg(seq, det: np.ndarray, gt: np.ndarray, root: Path, quality: int = 20) -> None:
    """Every frame re-encoded at JPEG ``quality``; detections and ground truth unchanged."""
    (root / "img1").mkdir(parents=True, exist_ok=True)
    for f in range(1, seq.num_frames + 1):
        image = cv2.imread(str(seq.frame_path(f)))
        cv2.imwrite(str(root / "img1" / f"{f:06d}.jpg"), image,
                    [cv2.IMWRITE_JPEG_QUALITY, quality])
    _save(root / "det" / "det.txt", det)
    _save(root / "gt" / "gt.txt", gt)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, seq.info.width, seq.info.height)


def _jittered(rows: np.ndarray, rng: np.random.Generator, sd: float) -> np.ndarray:
    """``x, y, w, h`` each moved by ``N(0, sd)`` times the box's width or height; boxes left
    without a positive size are dropped."""
    rows = rows.copy()
    rows[:, 2:6] += rng.normal(0, sd, (len(rows), 4)) * rows[:, [4, 5, 4, 5]]
    return rows[(rows[:, 4] > 0) & (rows[:, 5] > 0)]


def weak_detector(seq, det: np.ndarray, gt: np.ndarray, root: Path, draw: int = 0) -> None:
    """A quarter of the detections dropped at random, the rest jittered by 5% (seed 0)."""
    rng = _rng(0, draw)
    rows = det[rng.random(len(det)) >= 0.25]
    _same_frames(seq, det=_jittered(rows, rng, 0.05), gt=gt, root=root)


def jitter(seq, det: np.ndarray, gt: np.ndarray, root: Path, sd: float = 0.10,
           draw: int = 0) -> None:
    """Every detection kept, its box jittered by ``sd`` of its size (seed 1)."""
    _same_frames(seq, _jittered(det, _rng(1, draw), sd), gt, root)


def drop_random(seq, det: np.ndarray, gt: np.ndarray, root: Path, p: float = 0.4,
                draw: int = 0) -> None:
    """Each detection dropped with probability ``p`` (seed 2)."""
    keep = _rng(2, draw).random(len(det)) >= p
    _same_frames(seq, det[keep], gt, root)


def occluder_bands(width: int, frames: np.ndarray, fps: float, stand_s: float = 5.0,
                   draw: int = 0) -> list[tuple[float, float]]:
    """The ``[x1, x2)`` pixel columns of the DROPOCCLUDER bands standing at each of ``frames``
    (1-based): one list for all frames, empty where they are gone; ``draw`` shifts the
    schedule by that many half-stands (quarters of its cycle)."""
    half = width / 24  # bands of a twelfth of the width
    bands = [(c - half, c + half) for c in (width / 3, 2 * width / 3)]
    period = max(1, round(stand_s * fps))
    shift = draw * period // 2
    standing = ((np.asarray(frames) - 1 + shift) // period) % 2 == 0
    return [bands if s else [] for s in np.atleast_1d(standing)]


def _covered(rows: np.ndarray, bands: list[tuple[float, float]]) -> np.ndarray:
    """Whether a band covers at least half of each box's width (``x`` is 1-based)."""
    x1, x2 = rows[:, 2] - 1, rows[:, 2] - 1 + rows[:, 4]
    hidden = np.zeros(len(rows), dtype=bool)
    for b1, b2 in bands:
        hidden |= np.clip(np.minimum(x2, b2) - np.maximum(x1, b1), 0, None) >= rows[:, 4] / 2
    return hidden


def drop_occluder(seq, det: np.ndarray, gt: np.ndarray, root: Path, draw: int = 0) -> None:
    """Detections removed behind two vertical bands standing in turns of 5 s, painted on the
    frames while they stand (no randomness)."""
    (root / "img1").mkdir(parents=True, exist_ok=True)
    frames = np.arange(1, seq.num_frames + 1)
    bands = occluder_bands(seq.info.width, frames, seq.info.frame_rate, draw=draw)
    keep = np.ones(len(det), dtype=bool)
    for f, standing in zip(frames, bands, strict=True):
        dst = root / "img1" / f"{f:06d}.jpg"
        if not standing:
            shutil.copy(seq.frame_path(int(f)), dst)
            continue
        image = cv2.imread(str(seq.frame_path(int(f))))
        for b1, b2 in standing:
            image[:, round(b1):round(b2)] = 128
        cv2.imwrite(str(dst), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        at = det[:, 0] == f
        keep[at] = ~_covered(det[at], standing)
    _save(root / "det" / "det.txt", det[keep])
    _save(root / "gt" / "gt.txt", gt)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, seq.info.width, seq.info.height)


def _false_box(rng: np.random.Generator, det: np.ndarray, width: int, height: int,
               ) -> np.ndarray:
    """``x, y, w, h`` (1-based) of a box the size of a random true detection, placed uniformly
    inside the frame."""
    w, h = det[rng.integers(len(det)), 4:6]
    return np.array([1 + rng.uniform(0, max(1.0, width - w)),
                     1 + rng.uniform(0, max(1.0, height - h)), w, h])


def false_positives(det: np.ndarray, length: int, width: int, height: int,
                    seed: int = 3, draw: int = 0) -> np.ndarray:
    """The FALSEPOS false positives: ``frame, -1, x, y, w, h, latent, -1, -1, -1`` rows of
    short drifting tracklets and static background boxes (module docstring), by frame."""
    rng = _rng(seed, draw)
    boxes: list[tuple[int, np.ndarray]] = []
    for f in range(1, length + 1):  # short tracklets
        for _ in range(rng.poisson(0.4)):
            box, velocity = _false_box(rng, det, width, height), rng.normal(0, 2, 2)
            for k in range(rng.integers(2, 7)):
                if f + k <= length:
                    boxes.append((f + k, box + np.r_[k * velocity, 0, 0]))
    for _ in range(6):  # static background boxes
        box = _false_box(rng, det, width, height)
        for f in np.flatnonzero(rng.random(length) < 0.3) + 1:
            boxes.append((int(f), box.copy()))
    rows = np.full((len(boxes), 10), -1.0)
    rows[:, 0] = [f for f, _ in boxes]
    rows[:, 2:6] = [b for _, b in boxes]
    rows[:, 2:6] += rng.normal(0, 0.03, (len(rows), 4)) * rows[:, [4, 5, 4, 5]]
    rows[:, 6] = rng.beta(2, 3, len(rows))
    return rows[np.argsort(rows[:, 0], kind="stable")]


def raw_scores(latent: np.ndarray) -> np.ndarray:
    """Confidences in [0, 1] mapped affinely onto :data:`RAW_SCORE_RANGE`."""
    lo, hi = RAW_SCORE_RANGE
    return lo + (hi - lo) * latent


def with_false_positives(seq, det: np.ndarray, gt: np.ndarray, root: Path,
                         draw: int = 0) -> None:
    """The detections and the FALSEPOS false positives, their scores raw."""
    fp = false_positives(det, seq.num_frames, seq.info.width, seq.info.height, draw=draw)
    rows = np.concatenate([det, fp])
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    rows[:, 6] = raw_scores(rows[:, 6])
    _same_frames(seq, rows, gt, root)


CASES: dict[str, Callable] = {
    "HALFFPS": partial(subsample, step=2),
    "QUARTERFPS": partial(subsample, step=4),
    "HALFSIZE": partial(resize, factor=2),
    "LOWRES": partial(resize, factor=4),
    "JPEG20": partial(jpeg, quality=20),
    "WEAKDET": weak_detector,
    "JITTER": jitter,
    "DROPRANDOM": drop_random,
    "DROPOCCLUDER": drop_occluder,
    "FALSEPOS": with_false_positives,
}

#: The cases with nothing to draw again (no randomness, no schedule): one sequence each.
FIXED = ("HALFSIZE", "LOWRES", "JPEG20")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--src", type=Path, default=ROOT.parent / "shared" / "data" / "PETS09-S2L1")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "variants")
    p.add_argument("--cases", nargs="+", metavar="CASE", type=str.upper,
                   choices=list(CASES), default=list(CASES),
                   help=f"which to write (default: all): {', '.join(CASES)}")
    p.add_argument("--draw", type=int, default=0, metavar="K",
                   help="K > 0: the cases drawn again, written as <name>-<CASE>-D<K> (module "
                        "docstring); the cases with nothing to draw are skipped")
    args = p.parse_args(argv)
    if args.draw < 0:
        p.error(f"--draw {args.draw}: a draw is 0 or more")
    seq = load_sequence(args.src)
    if seq.gt_path is None:
        p.error(f"{args.src}: no gt/gt.txt to score the variants with")
    det, gt = read_mot_file(seq.root / "det" / "det.txt"), read_mot_file(seq.gt_path)
    for case in args.cases:
        if args.draw and case in FIXED:
            print(f"{case}: nothing to draw again, skipped", flush=True)
            continue
        root = args.out / (f"{seq.name}-{case}" + (f"-D{args.draw}" if args.draw else ""))
        if root.exists():
            shutil.rmtree(root)
        CASES[case](seq, det, gt, root, **({"draw": args.draw} if args.draw else {}))
        print(root, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
