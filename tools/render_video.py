"""Render a MOTChallenge sequence's frames to a video file, to try ``launch.py --video`` on.

    python -m tools.render_video SEQ OUT.mp4 [--max-frames N]

The video has the sequence's frame rate (``seqinfo.ini``) and the ``mp4v`` codec that every
OpenCV build writes; its frames are the folder's images in order.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from tracker_proc.sinks.annotate import open_video_writer
from tracker_proc.sources.folder import load_sequence


def render_sequence(seq_dir: str | Path, out: str | Path, max_frames: int | None = None) -> int:
    """Write ``seq_dir``'s frames (up to ``max_frames``) to ``out``; returns how many."""
    seq = load_sequence(seq_dir)
    n = seq.num_frames if max_frames is None else min(max_frames, seq.num_frames)
    writer = None
    try:
        for frame in range(1, n + 1):
            image = cv2.cvtColor(seq.read_frame(frame), cv2.COLOR_RGB2BGR)
            if writer is None:
                writer = open_video_writer(out, seq.info.frame_rate,
                                           (image.shape[1], image.shape[0]))
            writer.write(image)
    finally:
        if writer is not None:
            writer.release()
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.render_video", description=__doc__)
    p.add_argument("seq", help="MOTChallenge sequence folder")
    p.add_argument("out", help="video file to write (.mp4)")
    p.add_argument("--max-frames", type=int, default=None)
    args = p.parse_args(argv)
    n = render_sequence(args.seq, args.out, args.max_frames)
    print(f"{args.out}: {n} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
