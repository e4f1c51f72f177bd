"""Soak run: one long generated sequence with learning; are memory and file handles flat?

    python benchmarks/soak.py [--frames 20000] [--objects 3] [--width 320] [--height 240]
                              [--every 60] [--work DIR]

Generates a short sequence with :mod:`tools.synth` and loops it to ``--frames`` frames (the
images are symlinks, the detections and ground truth repeated with shifted frame numbers; at
each seam the figures jump, so tracks and buffers end and start there, as in any long video).
Then runs a learner and a tracker exactly as ``launch.py`` does (deterministic mode, default
flags, ``--precision auto``) and samples both processes from ``/proc`` every ``--every``
seconds: resident memory (VmRSS), its peak (VmHWM), open file handles and threads. It prints
the samples, then the first sample after the learner's first progress line (``start``: both
processes warm, first weights swapped), the last one (``end``), the tracker's counts of sent
and dropped observations, and the learner's refused messages, dropped sends and high-water
marks (its last log line). Exit status 0 when the run finished; it does not judge flatness.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tools.synth import make_sequence  # noqa: E402


def looped_sequence(work: Path, frames: int, base_frames: int, objects: int, width: int,
                    height: int) -> Path:
    """A sequence of ``frames`` frames that repeats a generated one of ``base_frames``."""
    base = make_sequence(work / "base", name="BASE", num_frames=base_frames,
                         num_objects=objects, width=width, height=height, seed=7)
    seq = work / "SOAK"
    (seq / "img1").mkdir(parents=True)
    (seq / "det").mkdir()
    (seq / "gt").mkdir()
    for f in range(1, frames + 1):
        src = base / "img1" / f"{(f - 1) % base_frames + 1:06d}.jpg"
        os.symlink(src, seq / "img1" / f"{f:06d}.jpg")
    for sub in ("det/det.txt", "gt/gt.txt"):
        rows = [line.split(",", 1) for line in (base / sub).read_text().splitlines() if line]
        with open(seq / sub, "w") as out:
            for loop in range(0, frames, base_frames):
                for f, rest in rows:
                    if loop + int(f) <= frames:
                        out.write(f"{loop + int(f)},{rest}\n")
    ini = (base / "seqinfo.ini").read_text()
    ini = re.sub(r"^name=.*$", "name=SOAK", ini, flags=re.M)
    (seq / "seqinfo.ini").write_text(re.sub(r"^seqLength=.*$", f"seqLength={frames}", ini,
                                            flags=re.M))
    return seq


def proc_sample(pid: int) -> dict[str, int] | None:
    """VmRSS and VmHWM (KiB), open fds and threads of ``pid``; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_kib": int(fields["VmRSS"].split()[0]), "hwm_kib": int(fields["VmHWM"].split()[0]),
            "fds": fds, "threads": int(fields["Threads"])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--base-frames", type=int, default=1000,
                   help="frames generated, then looped (default 1000)")
    p.add_argument("--objects", type=int, default=3)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--every", type=float, default=60.0, help="seconds between samples")
    p.add_argument("--work", help="working folder (default: a temporary one, removed)")
    args = p.parse_args(argv)

    holder = None if args.work else tempfile.TemporaryDirectory(prefix="delta-soak-")
    work = Path(args.work or holder.name)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    seq = looped_sequence(work, args.frames, min(args.base_frames, args.frames), args.objects,
                          args.width, args.height)
    print(f"sequence: {args.frames} frames ({args.base_frames} generated, looped), "
          f"{args.objects} objects, {args.width}x{args.height}, in {time.monotonic() - t0:.0f} s",
          flush=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    endpoint = f"ipc://{work}/learner.sock"
    common = ["--threads", "1", "--precision", "auto"]  # launch.py's defaults on 2 cores
    learner = subprocess.Popen(
        [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--once",
         "--train-threads", str(os.cpu_count() or 1), *common],
        env=env, stderr=subprocess.PIPE, text=True)
    log: list[tuple[float, str]] = []

    def read_log() -> None:
        for line in learner.stderr:
            log.append((time.monotonic(), line.rstrip()))

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    tracker = subprocess.Popen(
        [sys.executable, "-m", "tracker_proc", "--seq", str(seq), "--out", str(work / "out"),
         "--endpoint", endpoint, *common], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    samples: list[dict] = []
    start = time.monotonic()
    print(f"{'s':>6} {'frame':>6} | tracker RSS MiB  HWM  fds thr | learner RSS MiB  HWM  fds thr",
          flush=True)
    while tracker.poll() is None:
        t, l_ = proc_sample(tracker.pid), proc_sample(learner.pid)
        progress = [m for _, line in log if (m := re.search(r": frame (\d+), version", line))]
        frame = int(progress[-1].group(1)) if progress else 0
        if t and l_:
            samples.append({"s": time.monotonic() - start, "frame": frame, "tracker": t,
                            "learner": l_})
            print(f"{samples[-1]['s']:6.0f} {frame:6d} | "
                  f"{t['rss_kib'] / 1024:15.1f} {t['hwm_kib'] / 1024:4.0f} {t['fds']:4d} "
                  f"{t['threads']:3d} | {l_['rss_kib'] / 1024:15.1f} {l_['hwm_kib'] / 1024:4.0f} "
                  f"{l_['fds']:4d} {l_['threads']:3d}", flush=True)
        with contextlib.suppress(subprocess.TimeoutExpired):
            tracker.wait(timeout=args.every)
    out, err = tracker.communicate()
    try:
        learner.wait(timeout=60)
    except subprocess.TimeoutExpired:
        learner.terminate()
        learner.wait()
    reader.join(5)
    if tracker.returncode != 0:
        print(err[-3000:], file=sys.stderr)
        return 1
    warm = [s for s in samples if s["frame"] > 0]
    first, last = (warm or samples)[0], samples[-1]
    report = json.loads((work / "out" / "SOAK.run.json").read_text())
    print()
    print("| process | when | frame | RSS MiB | peak RSS MiB | open fds | threads |")
    print("|---|---|---|---|---|---|---|")
    for who in ("tracker", "learner"):
        for when, s in (("start", first), ("end", last)):
            x = s[who]
            print(f"| {who} | {when} ({s['s']:.0f} s) | {s['frame']} | {x['rss_kib'] / 1024:.1f} "
                  f"| {x['hwm_kib'] / 1024:.1f} | {x['fds']} | {x['threads']} |")
    print()
    print(f"tracker: {report['frames']} frames at {report['fps']:.2f} fps, {report['sent']} sent, "
          f"{report['dropped']} dropped, {len(report['swaps'])} swaps, "
          f"learner batches {report['learner'] and report['learner']['batches']}")
    stopped = [line for _, line in log if "stopped:" in line]
    print(f"learner: {stopped[-1] if stopped else '(no final line)'}")
    print(f"wall time {time.monotonic() - t0:.0f} s")
    print(out.strip().splitlines()[-1] if out.strip() else "")
    if holder:
        holder.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
