"""``python -m learner_proc``: run a learner that trackers connect to."""

from __future__ import annotations

import argparse
import os
import signal
import sys

import zmq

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
                   help="seconds of silence after which a stream is dropped (a stream whose "
                        "connection closes is dropped at once)")
    p.add_argument("--curve-secret", metavar="FILE",
                   help="CURVE: the learner's server.key_secret (from `python -m learner_proc "
                        "keygen DIR`); required to bind anything but ipc://, inproc:// or a "
                        "loopback tcp:// address")
    p.add_argument("--curve-allow", metavar="DIR",
                   help="CURVE: folder of the client public keys (*.key) allowed in")
    p.add_argument("--insecure", action="store_true",
                   help="bind a network address without CURVE: anyone who reaches it can "
                        "stream frames and read the weights")
    # Fault injection for tests: "K:KILL" or "K:STOP" sends this process that signal when any
    # stream's frame K arrives, before it is observed.
    p.add_argument("--fault-at-frame", default="", help=argparse.SUPPRESS)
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
        print(f"[learner] error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["keygen"]:
        return keygen_main(argv[1:])
    args = parse_args(argv)
    from learner_proc.security import check_binding, server_keys, start_authenticator
    from shared.curve import CurveError

    try:  # before anything slow: a refused binding is answered at once
        check_binding(args.endpoint, args.curve_secret, args.curve_allow, args.insecure)
        curve = server_keys(args.curve_secret) if args.curve_secret else None
        auth = start_authenticator(zmq.Context.instance(), args.curve_allow,
                                   log=lambda m: print(f"[learner] {m}", file=sys.stderr)
                                   ) if curve else None
    except CurveError as exc:
        print(f"[learner] error: {exc}", file=sys.stderr)
        return 2
    if args.insecure:
        print(f"[learner] WARNING: --insecure: {args.endpoint} takes any client, unencrypted; "
              "anyone who can reach it can stream frames to this learner and read its weights",
              file=sys.stderr)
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
    server = LearnerServer(learner, args.endpoint, once=args.once,
                           stream_timeout=args.stream_timeout, curve=curve)
    server.serve()
    if auth:
        auth.stop()
    return 0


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
