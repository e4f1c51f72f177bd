"""``python -m learner_proc``: run a learner that trackers connect to."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
from pathlib import Path

import zmq

from learner_proc import log
from learner_proc.checkpoint import DEFAULT_EVERY
from shared.archs import ARCHS
from shared.config import DEFAULT_ENDPOINT, LearnerConfig
from shared.lifeline import add_lifeline_arg, watch_parent
from shared.runtime import PRECISIONS, configure_torch, resolve_precision


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="delta-learner", description=__doc__)
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="ZeroMQ endpoint to bind")
    p.add_argument("--model", default="alexnet3", choices=sorted(ARCHS))
    p.add_argument("--weights", help="pretrained weights (.npz or torchvision .pth)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: half the cores)")
    p.add_argument("--train-threads", type=int, default=0,
                   help="torch threads for optimisation steps (0: as --threads); launch.py "
                        "gives them every core in deterministic mode, where the tracker waits "
                        "while the learner trains")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="what the CNN computes in (see launch.py --help; default auto)")
    p.add_argument("--easy-positives", action="store_true")
    p.add_argument("--random-negatives", action="store_true")
    p.add_argument("--once", action="store_true",
                   help="exit after the last stream says bye (not when it was dropped for "
                        "silence or a closed connection: its tracker may reconnect)")
    p.add_argument("--stream-timeout", type=float, default=600.0,
                   help="seconds of silence after which a stream is dropped (a stream whose "
                        "connection closes is dropped at once)")
    p.add_argument("--checkpoint-dir", metavar="DIR",
                   help="write checkpoints (weights, Adam's state, counters) here, atomically; "
                        "without --resume, a start clears the ckpt-* files already there")
    p.add_argument("--checkpoint-every", type=int, default=DEFAULT_EVERY, metavar="K",
                   help=f"with --checkpoint-dir: a checkpoint every K optimisation steps "
                        f"(0: no periodic ones), one at each reset of the model (seq_start "
                        f"with reset) and one on exit, SIGTERM included "
                        f"(default: {DEFAULT_EVERY})")
    p.add_argument("--resume", action="store_true",
                   help="start from the newest valid checkpoint in --checkpoint-dir (refused "
                        "ones are named and skipped; none valid: the pretrained weights)")
    p.add_argument("--save-weights", metavar="DIR",
                   help="at the end of each sequence write its weights to DIR/<seq>.weights.npz "
                        "with a digest sidecar <seq>.weights.json (loadable with --weights)")
    p.add_argument("--trace", metavar="FILE",
                   help="write one JSON line per observed frame (stream, seq, frame, triplets, "
                        "loss) to FILE, for plots (emptied at start; with --resume appended to)")
    p.add_argument("--curve-secret", metavar="FILE",
                   help="CURVE: the learner's server.key_secret (from `python -m learner_proc "
                        "keygen DIR`); required to bind anything but ipc://, inproc:// or a "
                        "loopback tcp:// address")
    p.add_argument("--curve-allow", metavar="DIR",
                   help="CURVE: folder of the client public keys (*.key) allowed in")
    p.add_argument("--insecure", action="store_true",
                   help="bind a network address without CURVE: anyone who reaches it can "
                        "stream frames and read the weights")
    # Fault injection for tests: "K:KILL" or "K:STOP" sends this process that signal once any
    # stream's frame K is observed, before its ack (and weights it caused) are sent. The ack of
    # K - 1 left a frame's work earlier, so the tracker's last acknowledged frame is K - 1.
    p.add_argument("--fault-at-frame", default="", help=argparse.SUPPRESS)
    add_lifeline_arg(p)  # launch.py and delta_tracking: end with the process that started us
    return p.parse_args(argv)


def keygen_main(argv: list[str]) -> int:
    """``python -m learner_proc keygen DIR [--client NAME ...]``."""
    from learner_proc.security import keygen
    from shared.curve import CurveError

    p = argparse.ArgumentParser(
        prog="python -m learner_proc keygen",
        description="Write CURVE keys: DIR/server.key (public: give it to every tracker), "
                    "DIR/server.key_secret (the learner's, --curve-secret), per client "
                    "DIR/NAME.key_secret (that tracker's, --curve-client-secret) and "
                    "DIR/allowed/NAME.key (the learner's allow-list, --curve-allow).")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--client", action="append", metavar="NAME",
                   help="a client key pair to make (repeatable; default: one named client)")
    args = p.parse_args(argv)
    try:
        written = keygen(args.dir, args.client or ["client"])
    except CurveError as exc:
        log(f"error: {exc}")
        return 2
    for path in written:
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["keygen"]:
        return keygen_main(argv[1:])
    args = parse_args(argv)
    if args.exit_with_parent:
        watch_parent("learner")
    if args.resume and not args.checkpoint_dir:
        log("error: --resume needs --checkpoint-dir")
        return 2
    from learner_proc.security import check_binding, server_keys, start_authenticator
    from shared.curve import CurveError

    try:  # before anything slow: a refused binding is answered at once
        check_binding(args.endpoint, args.curve_secret, args.curve_allow, args.insecure)
        curve = server_keys(args.curve_secret) if args.curve_secret else None
        auth = start_authenticator(zmq.Context.instance(), args.curve_allow,
                                   log=log) if curve else None
    except CurveError as exc:
        log(f"error: {exc}")
        return 2
    if args.insecure:
        log(f"WARNING: --insecure: {args.endpoint} takes any client, unencrypted; anyone who "
            "can reach it can stream frames to this learner and read its weights")
    device = configure_torch(args.device, args.threads, args.seed)
    precision, why = resolve_precision(args.precision, device)
    log(f"precision: {precision} ({why}), device {device}")
    from learner_proc.learner import OnlineLearner
    from learner_proc.server import LearnerServer
    from shared.weights import WeightsError, load_pretrained

    try:
        state = load_pretrained(args.model, args.weights, log=log)
    except WeightsError as exc:
        log(f"error: {exc}")
        return 2
    config = LearnerConfig(easy_positives=args.easy_positives,
                           random_negatives=args.random_negatives, seed=args.seed)
    learner = OnlineLearner(args.model, state, config, device, precision=precision,
                            train_threads=args.train_threads)
    checkpointer = None
    if args.checkpoint_dir:
        from learner_proc import checkpoint

        folder = Path(args.checkpoint_dir)
        if args.resume:
            checkpoint.resume(folder, learner, log)
        elif gone := checkpoint.clear(folder):
            log(f"fresh start: {gone} checkpoint files of an earlier run removed from {folder}")
        checkpointer = checkpoint.Checkpointer(folder, args.checkpoint_every, log)
        checkpointer.start(learner)
    if args.fault_at_frame:
        _inject_fault(learner, args.fault_at_frame)
    trace = _open_trace(Path(args.trace), args.resume) if args.trace else None
    server = LearnerServer(learner, args.endpoint, once=args.once,
                           stream_timeout=args.stream_timeout, checkpointer=checkpointer,
                           save_weights=args.save_weights,
                           trace=_trace_writer(trace) if trace else None, curve=curve)
    try:
        server.serve()  # returns on the last bye (--once), SIGTERM or SIGINT
    finally:
        if trace:
            with contextlib.suppress(OSError):  # logged by the server when its writes failed
                trace.close()
        if auth:
            auth.stop()
    if checkpointer:
        try:
            path = checkpointer.save(learner, "exit")
        except OSError as exc:  # the run's results are the tracker's: still a clean exit
            log(f"could not write the checkpoint on exit in {checkpointer.folder}: {exc}")
            return 0
        log(f"checkpoint on exit: {path or 'the newest one is current'}; "
            f"{checkpointer.written} written")
    return 0


def _open_trace(path: Path, resume: bool):
    """The trace file, open while serving: emptied by a fresh start; a restart (``resume``)
    appends, so that what its predecessors traced stays, after a newline if one was killed
    mid-line (readers skip that torn line, not the next one)."""
    if not resume:
        return open(path, "w")
    torn = False
    if path.is_file() and path.stat().st_size:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    fh = open(path, "a")  # noqa: SIM115 - closed by main
    if torn:
        fh.write("\n")
    return fh


def _trace_writer(fh):
    """One JSON line per frame, flushed: a reader at ``seq_done`` finds every frame's line."""
    def write(stream: str, seq: str, frame: int, report) -> None:
        try:
            fh.write(json.dumps({"stream": stream, "seq": seq, "frame": frame,
                                 "triplets": report.triplets, "loss": report.loss}) + "\n")
            fh.flush()
        except OSError as exc:  # name the file: the server logs it and goes on
            raise OSError(exc.errno, exc.strerror, fh.name) from exc
    return write


def _inject_fault(learner, spec: str) -> None:
    frame, name = spec.split(":")
    observe, sig = learner.observe, getattr(signal, f"SIG{name}")

    def faulty(stream: str, at: int, patches, descriptors=None):
        report = observe(stream, at, patches, descriptors)
        if at == int(frame):
            os.kill(os.getpid(), sig)
        return report

    learner.observe = faulty


if __name__ == "__main__":
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    sys.exit(main())
