"""MOTChallenge sequence folders: ``img1/``, ``det/det.txt``, optional ``gt/gt.txt`` and
``seqinfo.ini``.

Boxes are kept as the files give them: 1-based ``x, y`` of the top-left corner plus ``w, h``.
Every parse error names the file and line at fault.
"""

from __future__ import annotations

import configparser
import os
from collections.abc import Iterable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp")


class MotFormatError(ValueError):
    """A MOTChallenge file or folder does not follow the format."""


def read_mot_file(path: str | os.PathLike, min_cols: int = 6) -> np.ndarray:
    """Read a MOTChallenge text file (det, gt or results) into an ``(N, 10)`` float64 array.

    Rows shorter than 10 columns are padded with -1 (MOT16+ gt files have 9). Blank lines are
    skipped. Any other line that is not ``min_cols`` or more comma-separated numbers raises
    :class:`MotFormatError` naming ``path:line``.
    """
    path = Path(path)
    rows: list[list[float]] = []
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
    if not rows:
        return np.zeros((0, 10), dtype=np.float64)
    return np.asarray(rows, dtype=np.float64)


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
    """Write tracker output as ``frame,id,x,y,w,h,1,-1,-1,-1`` lines, atomically.

    ``rows`` holds ``(frame, id, x, y, w, h)``; they are sorted by frame then id so that the file
    is a pure function of the rows, whatever order they came in.
    """
    path = Path(path)
    ordered = sorted((int(r[0]), int(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]))
                     for r in rows)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        for f, i, x, y, w, h in ordered:
            fh.write(f"{f},{i},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,-1,-1,-1\n")
    os.replace(tmp, path)


@dataclass
class SequenceInfo:
    """What ``seqinfo.ini`` says, or what could be inferred from the folder."""

    name: str
    im_dir: str = "img1"
    frame_rate: float = 30.0
    length: int = 0
    width: int = 0
    height: int = 0
    im_ext: str = ".jpg"


@dataclass
class Sequence:
    """A MOTChallenge sequence on disk.

    Attributes
    ----------
    root : Path
        The sequence folder.
    info : SequenceInfo
    detections : dict[int, np.ndarray]
        Frame number (1-based) to an ``(N, 5)`` array of ``x, y, w, h, score``.
    gt_path : Path or None
        ``gt/gt.txt`` when present.
    """

    root: Path
    info: SequenceInfo
    detections: dict[int, np.ndarray] = field(repr=False)
    gt_path: Path | None = None

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def num_frames(self) -> int:
        return self.info.length

    def frame_path(self, frame: int) -> Path:
        return self.root / self.info.im_dir / f"{frame:06d}{self.info.im_ext}"

    def read_frame(self, frame: int) -> np.ndarray:
        """The frame as an RGB uint8 array; raises :class:`MotFormatError` naming the file."""
        path = self.frame_path(frame)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise MotFormatError(f"{path}: frame {frame} of {self.name} is missing or unreadable")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def frame_detections(self, frame: int) -> np.ndarray:
        return self.detections.get(frame, np.zeros((0, 5), dtype=np.float64))


def _read_seqinfo(root: Path) -> SequenceInfo | None:
    path = root / "seqinfo.ini"
    if not path.is_file():
        return None
    parser = configparser.ConfigParser()
    try:
        parser.read(path)
        sec = parser["Sequence"]
        return SequenceInfo(
            name=sec.get("name", root.name),
            im_dir=sec.get("imDir", "img1"),
            frame_rate=float(sec.get("frameRate", "30")),
            length=int(sec.get("seqLength", "0")),
            width=int(sec.get("imWidth", "0")),
            height=int(sec.get("imHeight", "0")),
            im_ext=sec.get("imExt", ".jpg"),
        )
    except (configparser.Error, KeyError, ValueError) as exc:
        raise MotFormatError(f"{path}: {exc}") from exc


def is_sequence_dir(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / "det" / "det.txt").is_file()


def find_sequences(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Expand each path: a sequence folder stays, a folder of sequences gives its members."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if is_sequence_dir(p):
            found.append(p)
        elif p.is_dir():
            members = sorted(c for c in p.iterdir() if is_sequence_dir(c))
            if not members:
                raise MotFormatError(
                    f"{p}: neither a sequence (no det/det.txt) nor a folder of them")
            found.extend(members)
        else:
            raise MotFormatError(f"{p}: no such folder")
    return found


def load_sequence(root: str | os.PathLike) -> Sequence:
    """Open a sequence folder and parse its detections.

    Frame count and image extension come from ``seqinfo.ini`` when present, else from the image
    folder's listing.
    """
    root = Path(root)
    det_path = root / "det" / "det.txt"
    if not det_path.is_file():
        raise MotFormatError(f"{root}: no det/det.txt")
    info = _read_seqinfo(root) or SequenceInfo(name=root.name)
    im_dir = root / info.im_dir
    if not im_dir.is_dir():
        raise MotFormatError(f"{im_dir}: image folder missing")
    if info.length <= 0:
        images = sorted(p for p in im_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
        if not images:
            raise MotFormatError(f"{im_dir}: no images")
        info.im_ext = images[0].suffix
        info.length = len(images)
    detections = detections_by_frame(read_mot_file(det_path))
    gt = root / "gt" / "gt.txt"
    return Sequence(root=root, info=info, detections=detections,
                    gt_path=gt if gt.is_file() else None)
