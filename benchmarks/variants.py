"""PETS09-S2L1 made into other conditions, to check defaults on data they were not chosen on.

    .venv/bin/python benchmarks/variants.py [--src DIR] [--out DIR]
    .venv/bin/python launch.py --seq out/variants/* --tracker hybrid [--no-learning]

Writes three MOTChallenge sequences next to each other under ``--out``:

- ``<name>-HALFFPS``: every other frame (frames, detections and ground truth renumbered), at
  half the frame rate;
- ``<name>-HALFSIZE``: frames resized to half their width and height, boxes halved;
- ``<name>-WEAKDET``: the frames, a weaker detector: a quarter of the detections dropped at
  random and the rest jittered by 5% of their size (seed 0).

The source is ``../shared/data/PETS09-S2L1`` by default; it is never copied into the project.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker_proc.motformat import read_mot_file  # noqa: E402
from tracker_proc.sources.folder import load_sequence  # noqa: E402


def _save(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, delimiter=",", fmt="%.3f")


def _seqinfo(root: Path, length: int, fps: float, width: int, height: int) -> None:
    (root / "seqinfo.ini").write_text(
        f"[Sequence]\nname={root.name}\nimDir=img1\nframeRate={fps:g}\nseqLength={length}\n"
        f"imWidth={width}\nimHeight={height}\nimExt=.jpg\n")


def half_fps(seq, det: np.ndarray, gt: np.ndarray, root: Path) -> None:
    keep = np.arange(1, seq.num_frames + 1, 2)
    renumber = {int(f): i for i, f in enumerate(keep, 1)}
    (root / "img1").mkdir(parents=True, exist_ok=True)
    for f, i in renumber.items():
        shutil.copy(seq.frame_path(f), root / "img1" / f"{i:06d}{seq.info.im_ext}")
    for name, rows in (("det/det.txt", det), ("gt/gt.txt", gt)):
        rows = rows[np.isin(rows[:, 0], keep)].copy()
        rows[:, 0] = [renumber[int(f)] for f in rows[:, 0]]
        _save(root / name, rows)
    _seqinfo(root, len(keep), seq.info.frame_rate / 2, seq.info.width, seq.info.height)


def half_size(seq, det: np.ndarray, gt: np.ndarray, root: Path) -> None:
    (root / "img1").mkdir(parents=True, exist_ok=True)
    for f in range(1, seq.num_frames + 1):
        image = cv2.imread(str(seq.frame_path(f)))
        small = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2),
                           interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(root / "img1" / f"{f:06d}.jpg"), small, [cv2.IMWRITE_JPEG_QUALITY, 90])
    for name, rows in (("det/det.txt", det), ("gt/gt.txt", gt)):
        rows = rows.copy()
        rows[:, 2:4] = (rows[:, 2:4] - 1) / 2 + 1  # 1-based corners
        rows[:, 4:6] /= 2
        _save(root / name, rows)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, small.shape[1], small.shape[0])


def weak_detector(seq, det: np.ndarray, gt: np.ndarray, root: Path) -> None:
    rng = np.random.default_rng(0)
    rows = det[rng.random(len(det)) >= 0.25].copy()
    rows[:, 2:6] += rng.normal(0, 0.05, (len(rows), 4)) * rows[:, [4, 5, 4, 5]]
    rows = rows[(rows[:, 4] > 0) & (rows[:, 5] > 0)]
    root.mkdir(parents=True, exist_ok=True)
    shutil.copytree(seq.root / seq.info.im_dir, root / "img1", dirs_exist_ok=True)
    _save(root / "det" / "det.txt", rows)
    _save(root / "gt" / "gt.txt", gt)
    _seqinfo(root, seq.num_frames, seq.info.frame_rate, seq.info.width, seq.info.height)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--src", type=Path, default=ROOT.parent / "shared" / "data" / "PETS09-S2L1")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "variants")
    args = p.parse_args(argv)
    seq = load_sequence(args.src)
    if seq.gt_path is None:
        p.error(f"{args.src}: no gt/gt.txt to score the variants with")
    det, gt = read_mot_file(seq.root / "det" / "det.txt"), read_mot_file(seq.gt_path)
    for suffix, make in (("HALFFPS", half_fps), ("HALFSIZE", half_size),
                         ("WEAKDET", weak_detector)):
        root = args.out / f"{seq.name}-{suffix}"
        if root.exists():
            shutil.rmtree(root)
        make(seq, det, gt, root)
        print(root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
