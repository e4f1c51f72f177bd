"""Track the people of a video with DELTA from your own loop, learning while it tracks.

    python examples/track_video.py IN.mp4 OUT.mp4 [--max-frames N]

OpenCV reads the frames, the built-in motion detector finds people (a static camera), the
tracker follows them while its learner refines the descriptor, and each track is drawn.
"""

import argparse

import cv2

from delta_tracking import Tracker, make_detector

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("video")
p.add_argument("out")
p.add_argument("--max-frames", type=int, default=None)
args = p.parse_args()

cap = cv2.VideoCapture(args.video)
fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
size = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
writer = cv2.VideoWriter(args.out, cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
detect = make_detector("motion")

with Tracker(mode="async", frame_rate=fps) as tracker:
    while args.max_frames is None or tracker.frames < args.max_frames:
        ok, frame = cap.read()
        if not ok:
            break
        for x1, y1, x2, y2, track_id, *_ in tracker.update(detect(frame), frame):
            cv2.rectangle(frame, (int(x1), int(y1)), (int(x2), int(y2)), (0, 255, 0), 2)
            cv2.putText(frame, str(int(track_id)), (int(x1), int(y1) - 4),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 0), 2)
        writer.write(frame)
    print(f"{tracker.frames} frames at {tracker.fps:.1f} fps, model version {tracker.version} "
          f"({tracker.steps} learner steps)")
writer.release()
