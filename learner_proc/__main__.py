"""``python -m learner_proc``: run a learner that trackers connect to."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys

from shared.archs import ARCHS
from shared.config import DEFAULT_ENDPOINT, LearnerConfig
from shared.runtime import PRECISIONS, configure_torch, resolve_precision


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m learner_proc", description=__doc__)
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
    p.add_argument("--once", action="store_true", help="exit after the last stream says bye")
    p.add_argument("--stream-timeout", type=float, default=600.0,
                   help="seconds of silence after which a stream is dropped")
    p.add_argument("--trace", metavar="FILE",
                   help="write one JSON line per observed frame (stream, seq, frame, triplets, "
                        "loss) to FILE, for plots")
    # Fault injection for tests: "K:KILL" or "K:STOP" sends this process that signal when any
    # stream's frame K arrives, before it is observed.
    p.add_argument("--fault-at-frame", default="", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    device = configure_torch(args.device, args.threads, args.seed)
    precision, why = resolve_precision(args.precision, device)
    print(f"[learner] precision: {precision} ({why}), device {device}", file=sys.stderr)
    from learner_proc.learner import OnlineLearner
    from learner_proc.server import LearnerServer
    from shared.weights import WeightsError, load_pretrained

    try:
        state = load_pretrained(args.model, args.weights,
                                log=lambda m: print(f"[learner] {m}", file=sys.stderr))
    except WeightsError as exc:
        print(f"[learner] error: {exc}", file=sys.stderr)
        return 2
    config = LearnerConfig(easy_positives=args.easy_positives,
                           random_negatives=args.random_negatives, seed=args.seed)
    learner = OnlineLearner(args.model, state, config, device, precision=precision,
                            train_threads=args.train_threads)
    if args.fault_at_frame:
        _inject_fault(learner, args.fault_at_frame)
    trace = open(args.trace, "w") if args.trace else None  # noqa: SIM115 - open while serving
    server = LearnerServer(learner, args.endpoint, once=args.once,
                           stream_timeout=args.stream_timeout,
                           trace=_trace_writer(trace) if trace else None)
    try:
        server.serve()
    finally:
        if trace:
            trace.close()
    return 0


def _trace_writer(fh):
    """One JSON line per frame, flushed: a reader at ``seq_done`` finds every frame's line."""
    def write(stream: str, seq: str, frame: int, report) -> None:
        fh.write(json.dumps({"stream": stream, "seq": seq, "frame": frame,
                             "triplets": report.triplets, "loss": report.loss}) + "\n")
        fh.flush()
    return write


def _inject_fault(learner, spec: str) -> None:
    frame, name = spec.split(":")
    observe, sig = learner.observe, getattr(signal, f"SIG{name}")

    def faulty(stream: str, at: int, patches):
        if at == int(frame):
            os.kill(os.getpid(), sig)
        return observe(stream, at, patches)

    learner.observe = faulty


if __name__ == "__main__":
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    sys.exit(main())
