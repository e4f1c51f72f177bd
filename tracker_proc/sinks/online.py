"""``OUT/SEQ.online.txt``: each frame's online rows in MOT format, appended and flushed as each
frame is decided, so that a consumer can follow a live run (``tail -f``) and a run that is
killed keeps every frame it finished.

The rows are what :meth:`delta_tracking.Tracker.update` returns: the confirmed tracks matched in
the frame that the tracker reports (the hybrid's: matched often enough so far), with the box
known then (``FrameTracks.online``). The end-of-sequence ``SEQ.txt`` may
differ: it can use later frames (the hybrid tracker's smoothing, the frames a re-identified
track coasted through).
"""

from __future__ import annotations

from pathlib import Path

from tracker_proc.motformat import format_rows
from tracker_proc.sinks import FrameView


class OnlineRows:
    """A :class:`~tracker_proc.sinks.Sink` writing ``path``, truncated when it opens."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w")  # noqa: SIM115 - closed by close()
        self.rows = 0

    def on_frame(self, view: FrameView) -> None:
        rows = [(view.frame, int(r[4]), *r[:4]) for r in view.online]
        self._fh.write(format_rows(rows))
        self._fh.flush()  # in the OS's hands: a killed process loses none of it
        self.rows += len(rows)

    def close(self, report=None) -> None:
        if not self._fh.closed:
            self._fh.close()
