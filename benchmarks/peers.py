"""Maintained peer trackers (boxmot 25) on a MOTChallenge sequence's own detections; run by
``bench_trackers.py --peers`` in an interpreter of their own, so that the project needs no
boxmot.

    /work/peersvenv/bin/python benchmarks/peers.py --seq DIR --out DIR
                               [--trackers bytetrack ocsort botsort deepocsort]
                               [--max-frames N] [--versions]

Writes ``OUT/<tracker>/<SEQ>.txt`` (``frame,id,x,y,w,h,1,-1,-1,-1``, boxmot's ids plus 1)
and prints one JSON line per tracker (its options, the versions, or the error that stopped
it). Each tracker runs at boxmot's defaults (its ``configs/trackers/<name>.yaml``), except:

- ``frame_rate``: ``seqinfo.ini``'s, for the trackers that take one (ByteTrack, BoT-SORT:
  it scales their lost-track buffer); OC-SORT and DeepOCSORT count ages in frames only;
- BoT-SORT and DeepOCSORT with ``use_embeddings=False``: BoT-SORT without re-identification,
  and DeepOCSORT, whose default appearance model (OSNet weights) boxmot downloads on first
  use, which an offline machine cannot; both keep their camera-motion compensation, on the
  frames given.

Detections are ``det.txt``'s boxes as ``x1, y1, x2, y2, score, class 0``, every row of each
frame, the scores as the file gives them (what a user would do): boxmot 25 refuses scores
outside [0, 1] (``ValueError``), which is reported as the tracker's error (``bench_trackers.py``
then also runs them on a copy with the scores rescaled).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker_proc.motformat import read_mot_file, write_results  # noqa: E402
from tracker_proc.sources.folder import load_sequence  # noqa: E402

TRACKERS = ("bytetrack", "ocsort", "botsort", "deepocsort")
LABELS = {"bytetrack": "ByteTrack", "ocsort": "OC-SORT", "botsort": "BoT-SORT (no re-id)",
          "deepocsort": "DeepOCSORT (no embedding)"}


def options(name: str, frame_rate: float) -> dict:
    """The options the tracker gets on top of boxmot's defaults (module docstring)."""
    opts: dict = {}
    if name in ("bytetrack", "botsort"):
        opts["frame_rate"] = frame_rate
    if name in ("botsort", "deepocsort"):
        opts["use_embeddings"] = False
    return opts


def as_xyxy(rows: np.ndarray) -> np.ndarray:
    """``det.txt`` rows as boxmot's ``(N, 6)`` float32 ``x1, y1, x2, y2, score, class``."""
    x, y, w, h, score = rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5], rows[:, 6]
    return np.column_stack([x, y, x + w, y + h, score, np.zeros(len(rows))]).astype(np.float32)


def track(name: str, seq, det: np.ndarray, frames: int) -> np.ndarray:
    """One boxmot tracker over the first ``frames`` frames: ``(M, 6)`` ``frame, id, x, y, w,
    h`` rows."""
    from boxmot.trackers.factory import create_tracker
    from boxmot.trackers.specs import TrackerSpec

    opts = options(name, seq.info.frame_rate)
    tracker = create_tracker(TrackerSpec(name=name, options=tuple(sorted(opts.items()))))
    wants_frame = tracker.requirements.frame
    boxes = as_xyxy(det)
    frame_of = det[:, 0].astype(int)
    out = []
    for f in range(1, frames + 1):
        image = cv2.imread(str(seq.frame_path(f))) if wants_frame else None  # BGR, as boxmot
        tracks = tracker.update(boxes[frame_of == f], image)
        for x1, y1, x2, y2, tid in tracks[:, :5]:
            out.append((f, int(tid) + 1, x1, y1, x2 - x1, y2 - y1))
    return np.asarray(out, dtype=np.float64).reshape(-1, 6)


def versions() -> dict:
    import boxmot
    import torch
    return {"boxmot": boxmot.__version__, "torch": torch.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path)
    p.add_argument("--out", type=Path)
    p.add_argument("--trackers", nargs="+", choices=TRACKERS, default=list(TRACKERS))
    p.add_argument("--max-frames", type=int)
    p.add_argument("--versions", action="store_true", help="print the versions and exit")
    args = p.parse_args(argv)
    if args.versions:
        print(json.dumps(versions()))
        return 0
    if args.seq is None or args.out is None:
        p.error("--seq and --out are required")
    seq = load_sequence(args.seq)  # frames and seqinfo.ini; its detections are vetted ones
    det = read_mot_file(seq.root / "det" / "det.txt")  # the scores as the file gives them
    det = det[(det[:, 4] > 0) & (det[:, 5] > 0)]
    frames = min(seq.num_frames, args.max_frames or seq.num_frames)
    for name in args.trackers:
        report = {"tracker": name, "label": LABELS[name],
                  "options": options(name, seq.info.frame_rate), "frames": frames,
                  **versions()}
        try:
            rows = track(name, seq, det, frames)
        except ValueError as exc:  # boxmot's refusal of the input
            report["error"] = f"{type(exc).__name__}: {exc}"
        else:
            path = args.out / name / f"{seq.name}.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_results(path, rows)
            report["results"] = str(path)
        print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
