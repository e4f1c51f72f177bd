"""Run DELTA on MOTChallenge sequences: a tracker process and a learner process, side by side.

    python launch.py --seq DIR [--out DIR] [--model alexnet3|vgg16] [--no-learning]
                     [--easy-positives] [--random-negatives] [--mode deterministic|async]
                     [--max-frames N] [--seed S] [--device auto|cpu|cuda] [--weights PATH]
                     [--precision auto|fp32|bf16] [--threads N]

The learner listens on a private IPC endpoint; the tracker streams every frame's patches to it
and applies the weights it publishes between frames. With ``--no-learning`` no learner is
started and the pretrained descriptor is used throughout.

Ctrl-C or SIGTERM stops both processes: the tracker writes what it tracked of the sequence in
progress to ``OUT/SEQ.partial.txt``, and the private socket folder is removed; a second Ctrl-C
stops them at once.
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

from tracker_proc.__main__ import add_tracker_args

ROOT = Path(__file__).resolve().parent


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="launch.py", description=__doc__.split("\n\n")[0],
        epilog="Exit status: 0 done; 2 bad input (named with its file and line or frame; what "
               "was tracked of the sequence is in OUT/SEQ.partial.txt; README.md lists every "
               "case); 3 the learner refused the stream; 130/143 stopped by Ctrl-C/SIGTERM "
               "(the sequence in progress in OUT/SEQ.partial.txt; a second Ctrl-C stops at "
               "once). A learner on another machine: see python -m learner_proc --help "
               "(CURVE keys, keygen) and docs/PROTOCOL.md section 13.")
    add_tracker_args(p, seq_required=False)
    p.add_argument("--no-learning", action="store_true",
                   help="ablation: no learner, the pretrained descriptor throughout")
    p.add_argument("--easy-positives", action="store_true",
                   help="ablation: anchor is the patch one frame before the positive")
    p.add_argument("--random-negatives", action="store_true",
                   help="ablation: negative is a random other detection of the frame")
    p.add_argument("--record", metavar="FILE",
                   help="record every message crossing the wire, both directions, to FILE")
    p.add_argument("--replay", metavar="FILE",
                   help="instead of running, replay a recording against a fresh learner and a "
                        "fresh tracker; exit 0 only on an exact match (see tools/replay.py)")
    args = p.parse_args(argv)
    if not args.seq and not args.replay:
        p.error("--seq is required (or --replay FILE)")
    if args.record and args.no_learning:
        p.error("--record: with --no-learning nothing crosses the wire")
    return args


def _common(args: argparse.Namespace) -> list[str]:
    flags = ["--model", args.model, "--seed", str(args.seed), "--device", args.device,
             "--threads", str(args.threads), "--precision", args.precision]
    if args.weights:
        flags += ["--weights", args.weights]
    return flags


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.replay:
        from tools.replay import main as replay
        return replay([args.replay, *(["--seq", *args.seq] if args.seq else [])])
    from shared.weights import WeightsError, load_pretrained
    from tracker_proc.motio import MotFormatError, find_sequences

    try:
        find_sequences(args.seq)  # fail on a bad path before any process starts
        # Fetch and cache the weights once here, so the two processes never race to download.
        load_pretrained(args.model, args.weights,
                        log=lambda m: print(f"[launch] {m}", file=sys.stderr))
    except (MotFormatError, WeightsError) as exc:
        print(f"[launch] error: {exc}", file=sys.stderr)
        return 2

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    seqs = [str(Path(d).resolve()) for d in args.seq]
    tracker_cmd = [sys.executable, "-m", "tracker_proc", "--seq", *seqs, "--out", args.out,
                   "--mode", args.mode, "--lag", str(args.lag), *_common(args)]
    if args.max_frames is not None:
        tracker_cmd += ["--max-frames", str(args.max_frames)]
    shutdown = _Shutdown()
    if args.no_learning:
        tracker = shutdown.spawn(tracker_cmd, env)
        return shutdown.status(tracker.wait())

    with tempfile.TemporaryDirectory(prefix="delta-") as tmp:
        shutdown.folder = tmp
        endpoint = f"ipc://{tmp}/learner.sock"
        learner_cmd = [sys.executable, "-m", "learner_proc", "--endpoint", endpoint, "--once",
                       *_common(args)]
        if args.threads == 0 and args.mode == "deterministic":
            # The tracker waits for the learner's acks, so its core is mostly idle while the
            # learner trains: steps take every core (measured 12.6 -> 15.6 frames/s on PETS09
            # on 2 cores; benchmarks/speed.py). Async trackers never wait, so no such gift.
            learner_cmd += ["--train-threads", str(os.cpu_count() or 1)]
        if args.easy_positives:
            learner_cmd.append("--easy-positives")
        if args.random_negatives:
            learner_cmd.append("--random-negatives")
        if args.record:
            # The tracker's socket sees every message in both directions: it records, with
            # both command lines so that a replay can re-create the run.
            meta = {"learner": learner_cmd[3:], "tracker": tracker_cmd[3:]}
            tracker_cmd += ["--record", args.record, "--record-meta", json.dumps(meta)]
        learner = shutdown.spawn(learner_cmd, env)
        tracker = shutdown.spawn([*tracker_cmd, "--endpoint", endpoint], env)
        try:
            rc = _supervise(tracker, learner)
        finally:
            if tracker.poll() is None:
                tracker.kill()
                tracker.wait()
            _stop(learner, graceful=args.mode == "deterministic" and not shutdown.signum)
    return shutdown.status(rc)


class _Shutdown:
    """Children in sessions of their own, so that a terminal's Ctrl-C reaches launch.py alone,
    which then stops them once, in order: the first SIGINT or SIGTERM sends SIGTERM to each
    child (the tracker unwinds, writes ``SEQ.partial.txt`` and says bye; the learner stops), and
    launch.py waits for them as usual; a second one kills them, removes the socket folder and
    exits at once. Every child must come from :meth:`spawn` to be stopped."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen] = []
        self.signum = 0
        self.folder: str | None = None  # the private socket folder, removed on a hard stop
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def spawn(self, cmd: list[str], env: dict) -> subprocess.Popen:
        if self.signum:  # stopped before this child started
            sys.exit(self.status(0))
        proc = subprocess.Popen(cmd, env=env, start_new_session=True)
        self.children.append(proc)
        return proc

    def status(self, rc: int) -> int:
        """The exit status: 128 + the signal when stopped by one, else ``rc``."""
        return 128 + self.signum if self.signum else rc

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
        print(f"[launch] {name}: stopping; the sequence in progress goes to SEQ.partial.txt "
              "(again to stop at once)", file=sys.stderr, flush=True)
        for proc in reversed(self.children):  # the tracker first: it was started last
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)


def _supervise(tracker: subprocess.Popen, learner: subprocess.Popen) -> int:
    """Wait for the tracker. A learner that dies first costs the sequence nothing: the tracker
    sees its connection close and goes on with the weights it uses, without learning."""
    told = False
    while True:
        try:
            return tracker.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            pass
        code = learner.poll()
        if code is not None and code != 0 and not told:
            print(f"[launch] the learner exited with status {code}; the tracker goes on "
                  "without learning", file=sys.stderr)
            told = True


def _stop(proc: subprocess.Popen, graceful: bool) -> None:
    """The learner exits by itself after the tracker's bye; a stopped or stuck one is killed."""
    try:
        proc.wait(timeout=30 if graceful else 3)
        return
    except subprocess.TimeoutExpired:
        pass
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()  # SIGKILL also ends a SIGSTOPped process
        proc.wait()


if __name__ == "__main__":
    sys.exit(main())
