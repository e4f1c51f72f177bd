"""``python -m tracker_proc``: track MOTChallenge sequences, optionally learning online."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

from shared.archs import ARCHS
from shared.config import HybridConfig, TrackerConfig
from shared.runtime import PRECISIONS, configure_torch, float_platform, resolve_precision
from tracker_proc.sinks import add_output_args
from tracker_proc.video import add_video_args, check_video_args


def add_tracker_args(p: argparse.ArgumentParser, seq_required: bool = True) -> None:
    """Flags shared by ``python -m tracker_proc`` and ``launch.py``."""
    p.add_argument("--seq", nargs="+", action="extend", required=seq_required, metavar="DIR",
                   help="MOTChallenge sequence folder(s), or folder(s) of sequences; run one "
                        "after the other, the model reset to pretrained before each")
    p.add_argument("--out", default="out", metavar="DIR",
                   help="where <sequence>.txt (and .metrics.json, .run.json) go (default: out)")
    p.add_argument("--model", default="alexnet3", choices=sorted(ARCHS),
                   help="descriptor CNN: AlexNet conv features (default, as in the paper) or "
                        "VGG-16's")
    p.add_argument("--mode", default="deterministic", choices=["deterministic", "async"],
                   help="deterministic: results are a pure function of inputs, flags and seed "
                        "(weights finished at frame t are applied at frame t+LAG); async: the "
                        "tracker never waits, observations are dropped when the learner lags "
                        "(default: deterministic)")
    p.add_argument("--lag", type=int, default=8,
                   help="deterministic mode: frames the tracker may run ahead of the learner "
                        "(default: 8)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="stop each sequence after N frames (scored on those frames)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed for torch and random negatives (default: 0)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="where the CNNs run (default auto: CUDA when available)")
    p.add_argument("--weights", metavar="PATH",
                   help="pretrained weights to start from: .npz of torchvision 'features' "
                        "tensors or a torchvision .pth; default: ImageNet, fetched and cached")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads per process (default 0: half the cores with a learner, "
                        "all of them without)")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="what the CNNs compute in: auto (default) takes bfloat16 where the "
                        "hardware has bf16 units (AMX, AVX-512 bf16, a recent GPU), float32 "
                        "elsewhere; fp32 is exact everywhere")
    p.add_argument("--tracker", default="paper", choices=["paper", "hybrid"],
                   help="paper (default): the paper's appearance-only association; hybrid: the "
                        "same descriptor with a Kalman motion model, coasting through "
                        "occlusions and re-identifying by appearance (--hybrid-* flags)")
    g = p.add_argument_group("hybrid tracker (--tracker hybrid)")
    for f in dataclasses.fields(HybridConfig):
        flag = "--hybrid-" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            g.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                           help=f"{f.metadata['help']} (default: {f.default})")
        else:
            kind = int if f.type in (int, "int") else float
            g.add_argument(flag, type=kind, default=f.default, metavar="X",
                           help=f"{f.metadata['help']} (default: {f.default:g})")


def tracker_config(args: argparse.Namespace) -> TrackerConfig | HybridConfig:
    """The association rules the flags ask for."""
    if args.tracker == "paper":
        return TrackerConfig()
    return HybridConfig(**{f.name: getattr(args, f"hybrid_{f.name}")
                           for f in dataclasses.fields(HybridConfig)})


def check_tracker_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the ``--hybrid-*`` values, or None."""
    try:
        tracker_config(args)
    except ValueError as exc:
        return str(exc)
    return None


def tracker_flags(args: argparse.Namespace) -> list[str]:
    """``--tracker`` and the ``--hybrid-*`` flags that differ from their defaults, as a command
    line (``launch.py`` hands them to the tracker process)."""
    flags = ["--tracker", args.tracker]
    for f in dataclasses.fields(HybridConfig):
        value = getattr(args, f"hybrid_{f.name}")
        if value == f.default:
            continue
        flag = "--hybrid-" + f.name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else "--no-" + flag[2:])
        else:
            flags += [flag, repr(value)]
    return flags


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m tracker_proc", description=__doc__)
    add_tracker_args(p, seq_required=False)
    add_video_args(p)
    add_output_args(p)
    p.add_argument("--endpoint", help="learner endpoint; without it the tracker runs alone "
                                      "with the pretrained descriptor")
    p.add_argument("--stream", default="tracker-0", help="stream id announced to the learner")
    p.add_argument("--learner-timeout", type=float, default=300.0,
                   help="seconds to wait for the learner before giving up")
    p.add_argument("--reconnect-wait", type=float, default=0.0, metavar="S",
                   help="reconnect to a learner restarted on the same endpoint, waiting up to S "
                        "seconds in deterministic mode (at the first frame whose weights the "
                        "lost learner never acknowledged, and at a sequence start); async looks "
                        "at every frame without waiting. 0 (default): a lost learner stays "
                        "lost. launch.py sets it when it restarts learners")
    p.add_argument("--curve-server-key", metavar="FILE",
                   help="CURVE: the learner's public server.key (`python -m learner_proc "
                        "keygen DIR`); with --curve-client-secret")
    p.add_argument("--curve-client-secret", metavar="FILE",
                   help="CURVE: this tracker's NAME.key_secret, whose public key is in the "
                        "learner's allow-list")
    p.add_argument("--record", help="write every message this tracker sends and receives here")
    p.add_argument("--record-meta", default="{}", help=argparse.SUPPRESS)  # JSON, from launch.py
    p.add_argument("--learner-trace", help=argparse.SUPPRESS)  # for --plots, from launch.py
    args = p.parse_args(argv)
    if not args.seq and not args.video and args.camera is None:
        p.error("give --seq, --video or --camera")
    if problem := check_video_args(args) or check_tracker_args(args):
        p.error(problem)
    return args


def summary_line(report) -> str:
    m = report.metrics
    parts = [f"{report.sequence}: {report.frames} frames at {report.fps:.2f} fps",
             f"{report.tracks} tracks", f"{len(report.swaps)} weight swaps"]
    if report.dropped:
        parts.append(f"{report.dropped} observations dropped")
    if report.learner:
        parts.append(f"{report.learner['batches']} batches")
    if report.empty_boxes:
        parts.append(f"{report.empty_boxes} empty boxes skipped")
    if m:
        parts.append(f"MOTA {m['MOTA']:.1f} MOTP {m['MOTP']:.1f} IDF1 {m['IDF1']:.1f} "
                     f"HOTA {m['HOTA']:.1f} IDSW {m['IDSW']} FP {m['FP']} FN {m['FN']}")
    return ", ".join(parts)


def duplicate_name(sources: list[tuple[str, str]]) -> str | None:
    """What is wrong when two sources, ``(name, source)`` pairs, share a name: their outputs
    (``OUT/<name>.txt``, ``.run.json``, the video, ``summary.json``'s key) would overwrite each
    other's. None when every name is distinct."""
    seen: dict[str, str] = {}
    for name, source in sources:
        if name in seen:
            return (f"{seen[name]} and {source} are both named {name!r}: their outputs in --out "
                    "would overwrite each other (rename one, or run them separately)")
        seen[name] = source
    return None


def _stop_on_signal(signum: int, _frame: object) -> None:
    """SIGTERM and SIGINT unwind like an exception (exit status 128 + signal), so the rows
    tracked so far reach <name>.partial.txt and the learner gets its bye; a second one of
    either ends the process at once. SIGINT is a KeyboardInterrupt, which ends a camera run
    as its natural end would (:func:`tracker_proc.run.track_sequence`)."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_DFL)
    print(f"[tracker] {signal.Signals(signum).name}: stopping", file=sys.stderr, flush=True)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _stop_on_signal)
    device = configure_torch(args.device, args.threads, args.seed, share=bool(args.endpoint))
    precision, why = resolve_precision(args.precision, device)
    from torch import get_num_threads as torch_threads

    from shared import protocol as P
    from shared.archs import arch_spec
    from shared.curve import ClientKeys, CurveError
    from shared.weights import WeightsError, load_pretrained
    from tracker_proc.describer import HotSwapDescriber
    from tracker_proc.detector import DetectorError
    from tracker_proc.draw import OutputError
    from tracker_proc.link import LearnerError, LearnerLink
    from tracker_proc.motio import MotFormatError, find_sequences, load_sequence, sequence_name
    from tracker_proc.plots import PlotsUnavailable
    from tracker_proc.run import track_sequence
    from tracker_proc.sinks import make_sinks, preflight
    from tracker_proc.video import open_videos, source_name, video_sources

    def log(msg: str) -> None:
        print(f"[tracker] {msg}", file=sys.stderr, flush=True)

    try:
        seq_dirs = find_sequences(args.seq) if args.seq else []
        named = [(sequence_name(d), str(d)) for d in seq_dirs] + [
            (source_name(s), f"--camera {s}" if isinstance(s, int) else s)
            for s in video_sources(args)]
        if clash := duplicate_name(named):
            log(f"error: {clash}")
            return 2
        curve = None
        if args.curve_server_key or args.curve_client_secret:
            if not (args.curve_server_key and args.curve_client_secret and args.endpoint):
                raise CurveError("--curve-server-key and --curve-client-secret go together, "
                                 "with --endpoint")
            curve = ClientKeys.load(args.curve_server_key, args.curve_client_secret)
        state = load_pretrained(args.model, args.weights, log=log)
        # Sources open lazily, one at a time: a missing detector or matplotlib must fail here,
        # before the first sequence is tracked (launch.py does the same before it starts us).
        preflight(args, log=log)
        openers = [lambda d=d: load_sequence(d) for d in seq_dirs] + \
            open_videos(args, str(device), log)
    except (MotFormatError, WeightsError, CurveError, DetectorError, PlotsUnavailable) as exc:
        log(f"error: {exc}")
        return 2
    if (args.video or args.camera is not None) and not args.det:
        import cv2  # the detector's OpenCV calls keep to this process's share of the cores
        cv2.setNumThreads(torch_threads())
    log(f"precision: {precision} ({why}), device {device}, {torch_threads()} torch threads")
    describer = HotSwapDescriber(args.model, state, device, precision)
    spec = arch_spec(args.model)
    link = recorder = None
    if args.endpoint:
        if args.record:
            from tracker_proc.recording import Recorder
            # The platform says where the recording replays bit for bit (docs/PROTOCOL.md §12).
            recorder = Recorder(args.record, side="tracker", stream=args.stream,
                                meta={**json.loads(args.record_meta),
                                      "platform": float_platform(device)})
        link = LearnerLink(args.endpoint, P.Hello(stream=args.stream, model=args.model,
                                                  patch_size=spec.patch_size, norm=spec.norm),
                           mode=args.mode, lag=args.lag, timeout=args.learner_timeout,
                           record=recorder.write if recorder else None,
                           reconnect_wait=args.reconnect_wait, curve=curve)
    out = Path(args.out)
    reports = []
    try:
        if link:
            link.connect()
        for open_seq in openers:
            seq = open_seq()
            for note in getattr(seq, "notes", ()):  # input faults tolerated (skipped, sorted)
                log(f"warning: {note}")
            try:
                rules = tracker_config(args)
                sinks = make_sinks(args, seq, out, several=len(openers) > 1,
                                   trace=Path(args.learner_trace) if args.learner_trace else None,
                                   stream=args.stream, config=rules)
                report = track_sequence(seq, describer, out, config=rules,
                                        link=link, max_frames=args.max_frames, sinks=sinks)
            finally:
                if hasattr(seq, "close"):
                    seq.close()
            reports.append(report)
            if recorder:
                recorder.result(seq.name, report.frames, describer.version, Path(report.results))
            print(summary_line(report), flush=True)
    except (MotFormatError, DetectorError, PlotsUnavailable, OutputError) as exc:
        log(f"error: {exc}")
        return 2
    except LearnerError as exc:
        log(f"error: {exc}")
        return 3
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    finally:
        if link:
            link.close()
        if recorder:
            recorder.close()
    if len(reports) > 1:
        (out / "summary.json").write_text(json.dumps(
            {r.sequence: r.metrics for r in reports}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
