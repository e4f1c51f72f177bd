"""MOTChallenge sequence folders: ``img1/``, ``det/det.txt``, optional ``gt/gt.txt`` and
``seqinfo.ini``, as a source of frames and detections.

Boxes are kept as the files give them: 1-based ``x, y`` of the top-left corner plus ``w, h``.
Every fault names the file and line (or image and frame) at fault.
"""

from __future__ import annotations

import configparser
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tracker_proc.motformat import (
    MotFormatError,
    has_raw_scores,
    load_detections,
    read_mot_file,
)
from tracker_proc.sources import SequenceInfo

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass
class Sequence:
    """A MOTChallenge sequence on disk; a :class:`~tracker_proc.sources.Source`.

    Attributes
    ----------
    root : Path
        The sequence folder.
    info : SequenceInfo
    detections : dict[int, np.ndarray]
        Frame number (1-based) to an ``(N, 5)`` array of ``x, y, w, h, score``.
    gt_path : Path or None
        ``gt/gt.txt`` when present.
    gt : np.ndarray or None
        Its rows (:func:`read_mot_file`), parsed when the sequence is loaded, so that a malformed
        line stops the run before tracking.
    skipped : dict[str, int]
        ``det.txt`` rows left out, by reason (``invalid_boxes``: zero or negative width or
        height; ``rows_beyond_end``: a frame after the last image).
    notes : list[str]
        One line per kind of input fault tolerated, naming the file and the first line at fault.
    raw_scores : bool
        ``det.txt``'s scores are not probabilities
        (:func:`~tracker_proc.motformat.has_raw_scores`).
    """

    root: Path
    info: SequenceInfo
    detections: dict[int, np.ndarray] = field(repr=False)
    gt_path: Path | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    gt: np.ndarray | None = field(default=None, repr=False)
    raw_scores: bool = False
    _size: tuple[int, int] | None = field(default=None, repr=False)  # (w, h) of frame 1
    live = False  # a folder ends at its last image
    detects = False  # its detections are read, not computed
    random_access = True

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def where(self) -> str:
        return str(self.root)

    def close(self) -> None:
        """Nothing is held open between frames."""

    @property
    def num_frames(self) -> int:
        return self.info.length

    def frame_path(self, frame: int) -> Path:
        return self.root / self.info.im_dir / f"{frame:06d}{self.info.im_ext}"

    def read_frame(self, frame: int) -> np.ndarray:
        """The frame as an RGB uint8 array.

        Raises :class:`MotFormatError` naming the file and frame when it is missing, empty, not
        decodable (a truncated or corrupt image), or not the size of the sequence (``seqinfo.ini``'s
        ``imWidth x imHeight``, else frame 1's): boxes are in the coordinates of that size.
        """
        path = self.frame_path(frame)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        where = f"{path}: frame {frame} of {self.name}"
        if image is None or not _jpeg_complete(path):
            if not path.is_file():
                raise MotFormatError(f"{where} is missing")
            if path.stat().st_size == 0:
                raise MotFormatError(f"{where} is an empty file")
            raise MotFormatError(f"{where} is unreadable (truncated, corrupt or not an image)")
        height, width = image.shape[:2]
        if self.info.width > 0 and self.info.height > 0:
            want, source = (self.info.width, self.info.height), "seqinfo.ini says"
        else:
            self._size = self._size or (width, height)
            want, source = self._size, "frame 1 is"
        if (width, height) != want:
            raise MotFormatError(f"{where} is {width}x{height}, {source} {want[0]}x{want[1]}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def frame_detections(self, frame: int) -> np.ndarray:
        return self.detections.get(frame, np.zeros((0, 5), dtype=np.float64))


def _jpeg_complete(path: Path) -> bool:
    """False for a JPEG without its end-of-image marker (trailing zero bytes allowed): libjpeg
    decodes a truncated file, warns on stderr and fills the rest grey, which cv2 returns as a
    good image. Other formats: True (their decoders refuse truncation)."""
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        return True
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 64))
            return f.read().rstrip(b"\0").endswith(b"\xff\xd9")
    except OSError:
        return False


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
            frame_rate=_frame_rate(path, sec.get("frameRate", "30")),
            length=int(sec.get("seqLength", "0")),
            width=int(sec.get("imWidth", "0")),
            height=int(sec.get("imHeight", "0")),
            im_ext=sec.get("imExt", ".jpg"),
        )
    except (configparser.Error, KeyError, ValueError) as exc:
        raise MotFormatError(f"{path}: {exc}") from exc


def _frame_rate(path: Path, raw: str) -> float:
    """``seqinfo.ini``'s ``frameRate``: a finite number > 0 (the hybrid tracker divides by it,
    the annotated video is written at it), else :class:`MotFormatError` naming its line."""
    try:
        rate = float(raw)
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        lines = path.read_text(errors="replace").splitlines()
        lineno = next((n for n, line in enumerate(lines, start=1)
                       if line.split("=")[0].strip().lower() == "framerate"), 0)
        raise MotFormatError(f"{path}:{lineno}: frameRate={raw} is not a number of frames per "
                             "second above 0")
    return rate


def sequence_name(root: str | os.PathLike) -> str:
    """The name a sequence folder's outputs take: ``seqinfo.ini``'s ``name``, else the folder's."""
    root = Path(root)
    info = _read_seqinfo(root)
    return info.name if info else root.name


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


def _check_images(root: Path, info: SequenceInfo, names: set[str], stated: bool) -> None:
    """Every frame ``1 … info.length`` must have its image, and with a ``seqinfo.ini``
    (``stated``) no numbered image of the same extension may lie beyond its ``seqLength``."""
    im_dir = root / info.im_dir
    source = f"{root / 'seqinfo.ini'} (seqLength={info.length}, imExt={info.im_ext})" if stated \
        else f"the {info.length} images in {im_dir}"
    missing = [f for f in range(1, info.length + 1) if f"{f:06d}{info.im_ext}" not in names]
    if missing:
        others = sorted({Path(n).suffix for n in names} - {info.im_ext})
        hint = f"; {im_dir} holds {'/'.join(others)} images" if others else ""
        raise MotFormatError(
            f"{im_dir / f'{missing[0]:06d}{info.im_ext}'}: frame {missing[0]} of {info.name} is "
            f"missing ({len(missing)} of the {info.length} frames named by {source} are "
            f"absent{hint})")
    if stated:
        stems = [Path(n).stem for n in names if Path(n).suffix == info.im_ext]
        beyond = sorted(int(s) for s in stems if s.isdigit() and int(s) > info.length)
        if beyond:
            raise MotFormatError(
                f"{root / 'seqinfo.ini'}: seqLength={info.length}, but {im_dir} holds "
                f"{len(beyond)} more frames (up to {beyond[-1]})")


def load_sequence(root: str | os.PathLike) -> Sequence:
    """Open a sequence folder, check its images against ``seqinfo.ini`` and parse its detections.

    Frame count and image extension come from ``seqinfo.ini`` when present, else from the image
    folder's listing. Every frame must have its image (a missing one is an error naming it, before
    any frame is tracked), and so must every line of ``gt/gt.txt``; ``det.txt`` rows that no
    frame can use are skipped and counted in
    :attr:`Sequence.skipped` (:func:`_vet_detections`).
    """
    root = Path(root)
    det_path = root / "det" / "det.txt"
    if not det_path.is_file():
        raise MotFormatError(f"{root}: no det/det.txt")
    stated = _read_seqinfo(root)
    info = stated or SequenceInfo(name=root.name)
    im_dir = root / info.im_dir
    if not im_dir.is_dir():
        raise MotFormatError(f"{im_dir}: image folder missing"
                             + (f" (imDir={info.im_dir} in {root / 'seqinfo.ini'})"
                                if stated else ""))
    names = {p.name for p in im_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS}
    if info.length <= 0:
        images = sorted(names)
        if not images:
            raise MotFormatError(f"{im_dir}: no images")
        info.im_ext = Path(images[0]).suffix
        info.length = sum(Path(n).suffix == info.im_ext for n in names)
    _check_images(root, info, names, stated is not None and stated.length > 0)
    detections, skipped, notes = load_detections(det_path, info.length)
    gt = root / "gt" / "gt.txt"
    gt_path = gt if gt.is_file() else None
    return Sequence(root=root, info=info, detections=detections, gt_path=gt_path,
                    skipped=skipped, notes=notes, raw_scores=has_raw_scores(detections),
                    gt=read_mot_file(gt_path) if gt_path else None)
