"""Annotated output: each frame's tracks drawn on the frame, to an MP4 and/or PNG files.

What is drawn is what the tracker decided in that frame, live: its online rows (the confirmed
tracks matched in it, with their ids, boxes and a trail of their feet; the rows of
``SEQ.online.txt``) bold, and every other detection thin, without an id (a track not confirmed
yet, or a detection no track took). Every bold box is a track of the results, with the same id.
"""

from __future__ import annotations

import colorsys
import contextlib
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from tracker_proc.sinks import FrameView

TRAIL = 16  # frames of trail behind each track: a second at 15 fps, short enough to stay legible
_GOLDEN = 0.618033988749895
FOURCC = "mp4v"  # MPEG-4 Part 2: in every OpenCV build's own encoder, no system codec needed


def id_colour(track_id: int) -> tuple[int, int, int]:
    """A stable, well-separated BGR colour for ``track_id`` (golden-ratio hues)."""
    h = (track_id * _GOLDEN) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.85, 0.95)
    return int(255 * b), int(255 * g), int(255 * r)


class OutputError(OSError):
    """The annotated video or frames cannot be written where asked."""


def open_video_writer(path: str | Path, fps: float, size: tuple[int, int],
                      name: str | Path | None = None) -> cv2.VideoWriter:
    """An ``mp4v`` :class:`cv2.VideoWriter` for frames of ``size`` = (width, height); raises
    :class:`OutputError` naming ``name`` (default: ``path``) when it cannot be opened. The
    encoder's 4:2:0 chroma needs even sizes: an odd width or height loses its last column or
    row."""
    path = Path(path)
    name = name or path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{name}: cannot create its folder: {exc}") from None
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*FOURCC), float(fps), size)
    if not writer.isOpened():
        raise OutputError(f"{name}: OpenCV cannot write an {FOURCC} video there (a writable "
                          "folder, and a video name such as .mp4?)")
    return writer


def _corners(box: np.ndarray) -> tuple[int, int, int, int]:
    """0-based pixel corners ``x0, y0, x1, y1`` of a 1-based ``x, y, w, h`` box."""
    x, y, w, h = (float(v) for v in box[:4])
    return round(x - 1), round(y - 1), round(x - 1 + w), round(y - 1 + h)


def check_video_writer(path: str | Path, fps: float) -> None:
    """Raise :class:`OutputError` now, before tracking, if no video can be written at ``path``
    (its folder cannot be made or written, or OpenCV knows no container for its suffix): a
    probe of the same folder and suffix is opened, then removed."""
    path = Path(path)
    probe = path.with_name(f".{path.stem}.probe{path.suffix}")
    try:
        open_video_writer(probe, fps, (64, 64), name=path).release()
    finally:
        with contextlib.suppress(OSError):  # nothing was made when the folder could not be
            probe.unlink(missing_ok=True)


class Annotator:
    """Draws every frame's tracks and writes them to ``video`` (MP4) and/or ``frames_dir``
    (``000001.png`` ...); a :class:`~tracker_proc.sinks.Sink`.

    Parameters
    ----------
    video : path of the MP4 to write, or None
    frames_dir : folder for PNGs, or None
    fps : the video's frame rate (the source's)
    """

    def __init__(self, video: str | Path | None = None, frames_dir: str | Path | None = None,
                 fps: float = 30.0) -> None:
        self.video = Path(video) if video else None
        self.frames_dir = Path(frames_dir) if frames_dir else None
        if self.video:  # fail before tracking, not at frame 1
            check_video_writer(self.video, fps)
        if self.frames_dir:
            try:
                self.frames_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise OutputError(f"{self.frames_dir}: cannot create it: {exc}") from None
        self.fps = fps
        self._writer: cv2.VideoWriter | None = None
        self._trails: dict[int, deque] = {}
        self._last_seen: dict[int, int] = {}
        self.written = 0

    def draw(self, view: FrameView) -> np.ndarray:
        """The annotated frame, BGR."""
        img = cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR)
        reported = {int(r[5]) for r in view.online}
        for d, box in enumerate(view.boxes):
            if d not in reported:
                x0, y0, x1, y1 = _corners(box)
                cv2.rectangle(img, (x0, y0), (x1, y1), (160, 160, 160), 1)
        for row in view.online:
            tid = int(row[4])
            x0, y0, x1, y1 = _corners(row)
            trail = self._trails.setdefault(tid, deque(maxlen=TRAIL))
            trail.append(((x0 + x1) // 2, y1))  # feet: where a person walks
            self._last_seen[tid] = view.frame
            colour = id_colour(tid)
            if len(trail) > 1:
                cv2.polylines(img, [np.asarray(trail, np.int32)], False, colour, 2, cv2.LINE_AA)
            cv2.rectangle(img, (x0, y0), (x1, y1), colour, 2)
            label = str(tid)
            (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
            cv2.rectangle(img, (x0, y0 - th - 4), (x0 + tw + 4, y0), colour, -1)
            cv2.putText(img, label, (x0 + 2, y0 - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 0, 0), 1, cv2.LINE_AA)
        for tid in [t for t, f in self._last_seen.items() if view.frame - f > TRAIL]:
            del self._trails[tid], self._last_seen[tid]  # gone for a trail's length
        status = (f"frame {view.frame}  {view.fps:.1f} fps  model v{view.version}  "
                  f"{view.steps} learner steps")
        (tw, th), _ = cv2.getTextSize(status, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(img, (0, 0), (tw + 8, th + 10), (0, 0, 0), -1)
        cv2.putText(img, status, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        return img

    def on_frame(self, view: FrameView) -> None:
        img = self.draw(view)
        if self.video:
            if self._writer is None:
                self._writer = open_video_writer(self.video, self.fps,
                                                 (img.shape[1], img.shape[0]))
            self._writer.write(img)
        if self.frames_dir:
            png = self.frames_dir / f"{view.frame:06d}.png"
            if not cv2.imwrite(str(png), img):
                raise OutputError(f"{png}: OpenCV could not write it")
        self.written += 1

    def close(self, report=None) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
