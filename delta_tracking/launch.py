"""Run DELTA on MOTChallenge sequences or videos: a tracker and a learner process, side by side.

    delta-track --seq DIR | --video FILE | --camera N [--det FILE] [--out DIR]
                     [--model alexnet3|vgg16] [--no-learning]
                     [--easy-positives] [--random-negatives] [--mode deterministic|async]
                     [--max-frames N] [--seed S] [--device auto|cpu|cuda] [--weights PATH]
                     [--precision auto|fp32|bf16] [--threads N] [--learner-restarts N]
                     [--checkpoint-dir DIR] [--checkpoint-every K] [--save-weights DIR]
                     [--tracker hybrid|paper] [--hybrid-* ...]
                     [--detector motion|hog|torchvision] [--save-video PATH.mp4]
                     [--save-frames DIR] [--plots]

(``python launch.py`` in a checkout is the same command.) The learner listens on a private IPC
endpoint; the tracker streams every frame's patches to it
and applies the weights it publishes between frames. With ``--no-learning`` no learner is
started and the pretrained descriptor is used throughout. A learner that dies is restarted
(:mod:`delta_tracking.supervisor`) from its newest checkpoint, and the tracker reconnects to it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from delta_tracking.learner import child_env, default_train_threads, learner_args, spawn_child
from delta_tracking.supervisor import LearnerSupervisor, reconnect_wait
from tracker_proc.options import (
    LEARNER_TRACE,
    add_output_args,
    add_tracker_args,
    add_video_args,
    check_realtime,
    check_tracker_args,
    check_video_args,
    output_flags,
    preflight,
    tracker_flags,
    video_flags,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="delta-track", description=__doc__.split("\n\n")[0],
        epilog="Exit status: 0 done; 2 bad input (named with its file and line or frame; what "
               "was tracked of the sequence is in OUT/SEQ.partial.txt; README.md lists every "
               "case); 3 the learner refused the stream; 130/143 stopped by Ctrl-C/SIGTERM "
               "(the sequence in progress in OUT/SEQ.partial.txt; a camera run's results "
               "written as at its end; a second Ctrl-C stops at once). A learner on another "
               "machine: see python -m learner_proc --help (CURVE keys, keygen) and "
               "docs/PROTOCOL.md section 13.")
    add_tracker_args(p, seq_required=False)
    p.add_argument("--no-learning", action="store_true",
                   help="ablation: no learner, the pretrained descriptor throughout")
    p.add_argument("--easy-positives", action="store_true",
                   help="ablation: anchor is the patch one frame before the positive")
    p.add_argument("--random-negatives", action="store_true",
                   help="ablation: negative is a random other detection of the frame")
    p.add_argument("--record", metavar="FILE",
                   help="record every message crossing the wire, both directions, to FILE")
    p.add_argument("--learner-restarts", type=int, default=3, metavar="N",
                   help="restart a learner that dies at most N times, the i-th restart after "
                        "BACKOFF*2^i seconds; each resumes from the newest valid checkpoint "
                        "and the tracker reconnects (0: never; default: 3)")
    p.add_argument("--restart-backoff", type=float, default=1.0, metavar="BACKOFF",
                   help="seconds before the first restart, doubling (default: 1)")
    p.add_argument("--checkpoint-dir", metavar="DIR",
                   help="keep the learner's checkpoints in DIR (default: the run's private "
                        "temporary folder, deleted at the end); the first learner starts fresh "
                        "and clears DIR's ckpt-* files, restarts resume from them")
    p.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                   help="a checkpoint every K optimisation steps, one at each reset of the "
                        "model (a sequence's start) and one on exit (default: 10)")
    p.add_argument("--save-weights", metavar="DIR",
                   help="write each sequence's refined weights to DIR/<seq>.weights.npz at its "
                        "end, with a digest sidecar <seq>.weights.json (use with --weights)")
    # Tests: "K:KILL" or "K:STOP" for the first learner only (learner_proc --fault-at-frame).
    p.add_argument("--learner-fault", default="", help=argparse.SUPPRESS)
    p.add_argument("--replay", metavar="FILE",
                   help="instead of running, replay a recording against a fresh learner and a "
                        "fresh tracker; exit 0 only on an exact match (python -m "
                        "delta_tracking.replay --help)")
    add_video_args(p)
    add_output_args(p)
    args = p.parse_args(argv)
    if not args.seq and not args.replay and not args.video and args.camera is None:
        p.error("--seq, --video or --camera is required (or --replay FILE)")
    if problem := (check_video_args(args) or check_tracker_args(args)
                   or check_realtime(args, learning=not args.no_learning)):
        p.error(problem)
    if args.record and args.no_learning:
        p.error("--record: with --no-learning nothing crosses the wire")
    return args


def _common(args: argparse.Namespace) -> list[str]:
    """The flags the tracker and the learner share."""
    return learner_args(model=args.model, seed=args.seed, device=args.device,
                        threads=args.threads, precision=args.precision, weights=args.weights)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.replay:
        from delta_tracking.replay import main as replay
        return replay([args.replay, *(["--seq", *args.seq] if args.seq else [])])
    from shared.weights import WeightsError, load_pretrained
    from tracker_proc.motformat import MotFormatError
    from tracker_proc.sinks.plots import PlotsUnavailable
    from tracker_proc.sources.detectors import DetectorError
    from tracker_proc.sources.folder import find_sequences

    try:
        find_sequences(args.seq or [])  # fail on a bad path before any process starts
        # Fetch and cache the weights once here, so the two processes never race to download.
        load_pretrained(args.model, args.weights,
                        log=lambda m: print(f"[launch] {m}", file=sys.stderr))
        preflight(args, log=lambda m: print(f"[launch] {m}", file=sys.stderr))
    except (MotFormatError, WeightsError, DetectorError, PlotsUnavailable) as exc:
        print(f"[launch] error: {exc}", file=sys.stderr)
        return 2

    env = child_env()
    seqs = [str(Path(d).resolve()) for d in args.seq or []]
    tracker_cmd = [sys.executable, "-m", "tracker_proc", *(["--seq", *seqs] if seqs else []),
                   "--out", args.out, "--mode", args.mode, "--lag", str(args.lag),
                   *tracker_flags(args), *_common(args), *video_flags(args),
                   *output_flags(args)]
    if args.max_frames is not None:
        tracker_cmd += ["--max-frames", str(args.max_frames)]
    shutdown = _Shutdown(live=args.camera is not None)
    if args.no_learning:
        return shutdown.status(shutdown.spawn(tracker_cmd, env, tracker=True).wait())

    with tempfile.TemporaryDirectory(prefix="delta-") as tmp:
        shutdown.folder = tmp
        endpoint = f"ipc://{tmp}/learner.sock"
        learner_cmd = [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--once",
                       *learner_args(model=args.model, seed=args.seed, device=args.device,
                                     threads=args.threads, precision=args.precision,
                                     weights=args.weights,
                                     train_threads=default_train_threads(args.threads,
                                                                         args.mode),
                                     easy_positives=args.easy_positives,
                                     random_negatives=args.random_negatives)]
        if args.plots:  # triplets per frame, for the plots
            trace = str(Path(args.out, LEARNER_TRACE).resolve())
            Path(args.out).mkdir(parents=True, exist_ok=True)
            learner_cmd += ["--trace", trace]
            tracker_cmd += ["--learner-trace", trace]
        if args.record:
            # The tracker's socket sees every message in both directions: it records, with
            # both command lines so that a replay can re-create the run.
            meta = {"learner": learner_cmd[3:], "tracker": tracker_cmd[3:]}
            tracker_cmd += ["--record", args.record, "--record-meta", json.dumps(meta)]
        # Not in the recording's command line: they change no message, and a replay must
        # not write checkpoints or weights anywhere.
        ckpt = args.checkpoint_dir or f"{tmp}/checkpoints"
        run_only = ["--checkpoint-dir", ckpt, "--checkpoint-every", str(args.checkpoint_every)]
        if args.save_weights:
            run_only += ["--save-weights", args.save_weights]
        learner = LearnerSupervisor(
            [*learner_cmd, *run_only], env, restarts=args.learner_restarts,
            backoff=args.restart_backoff, again=["--resume"],
            first_only=["--fault-at-frame", args.learner_fault] if args.learner_fault else [],
            spawn=shutdown.spawn, stopping=lambda: bool(shutdown.signum))
        tracker_cmd += ["--endpoint", endpoint]
        if args.learner_restarts:
            wait = reconnect_wait(args.learner_restarts, args.restart_backoff)
            tracker_cmd += ["--reconnect-wait", str(wait)]
        tracker = shutdown.spawn(tracker_cmd, env, tracker=True)
        try:
            rc = _supervise(tracker, learner)
        finally:
            if tracker.poll() is None:
                tracker.kill()
                tracker.wait()
            # A tracker that failed may have said no bye (killed, or its learner lost), and a
            # learner then waits for one (--once): no 30 s wait for it.
            learner.stop(graceful=args.mode == "deterministic" and not shutdown.signum
                         and tracker.returncode == 0)
    return shutdown.status(rc)


def _supervise(tracker: subprocess.Popen, learner: LearnerSupervisor) -> int:
    """Wait for the tracker. A learner that dies first costs the sequence nothing: the tracker
    goes on with the weights it uses, and reconnects when the learner is restarted."""
    while True:
        try:
            return tracker.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            pass
        learner.poll()


class _Shutdown:
    """Children in sessions of their own, so that a terminal's Ctrl-C reaches launch.py alone,
    which then stops them once, in order: the first SIGINT or SIGTERM sends SIGTERM to each
    child (the tracker unwinds, writes ``SEQ.partial.txt`` and says bye; the learner stops), and
    launch.py waits for them as usual; a second one kills them, removes the socket folder and
    exits at once. A camera run (``live``) has no end of its own: the first signal sends the
    tracker SIGINT, which ends the stream there and writes the results as at any end, and the
    learner exits after the tracker's bye. Every child must come from :meth:`spawn`, the
    tracker with ``tracker=True``: restarted learners are spawned after it, so the order of
    :attr:`children` does not tell which one it is."""

    def __init__(self, live: bool = False) -> None:
        self.live = live
        self.children: list[subprocess.Popen] = []
        self.tracker: subprocess.Popen | None = None
        self.signum = 0
        self.folder: str | None = None  # the private socket folder, removed on a hard stop
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def spawn(self, cmd: list[str], env: dict, *, tracker: bool = False) -> subprocess.Popen:
        if self.signum:  # stopped before this child started
            sys.exit(self.status(0))
        proc = spawn_child(cmd, env)
        self.children.append(proc)
        if tracker:
            self.tracker = proc
        return proc

    def status(self, rc: int) -> int:
        """The exit status: 128 + the signal when stopped by one (a camera run: ``rc``)."""
        return 128 + self.signum if self.signum and not self.live else rc

    def _on_signal(self, signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        if self.signum:
            for proc in self.children:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            if self.folder:
                shutil.rmtree(self.folder, ignore_errors=True)
            print(f"[launch] {name} again: stopped at once", file=sys.stderr, flush=True)
            os._exit(128 + signum)
        self.signum = signum
        tracker = self.tracker
        if self.live and tracker is not None:
            print(f"[launch] {name}: ending the camera run (again to stop at once)",
                  file=sys.stderr, flush=True)
            if tracker.poll() is None:
                tracker.send_signal(signal.SIGINT)
            return
        print(f"[launch] {name}: stopping; the sequence in progress goes to SEQ.partial.txt "
              "(again to stop at once)", file=sys.stderr, flush=True)
        # The tracker first (it writes SEQ.partial.txt and says bye), then every learner; a
        # signal before the tracker started (a camera run too) stops the learner.
        for proc in sorted(self.children, key=lambda p: p is not tracker):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)


if __name__ == "__main__":
    sys.exit(main())
