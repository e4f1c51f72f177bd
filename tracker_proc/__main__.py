"""``python -m tracker_proc``: track MOTChallenge sequences, optionally learning online."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from shared.lifeline import add_lifeline_arg, watch_parent
from shared.runtime import configure_torch, float_platform, resolve_precision
from tracker_proc.options import (
    add_output_args,
    add_tracker_args,
    add_video_args,
    check_realtime,
    check_tracker_args,
    check_video_args,
    tracker_config,
)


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
    add_lifeline_arg(p)
    args = p.parse_args(argv)
    if not args.seq and not args.video and args.camera is None:
        p.error("give --seq, --video or --camera")
    if problem := (check_video_args(args) or check_tracker_args(args)
                   or check_realtime(args, learning=bool(args.endpoint))):
        p.error(problem)
    return args


def summary_line(report) -> str:
    m = report.metrics
    parts = [f"{report.sequence}: {report.frames} frames at {report.fps:.2f} fps",
             f"{report.tracks} tracks", f"{len(report.swaps)} weight swaps"]
    if report.frames_skipped:
        parts.append(f"{report.frames_skipped} frames skipped (--realtime)")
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
    if args.exit_with_parent:
        watch_parent("tracker")
    device = configure_torch(args.device, args.threads, args.seed, share=bool(args.endpoint))
    precision, why = resolve_precision(args.precision, device)
    from torch import get_num_threads as torch_threads

    from shared import protocol as P
    from shared.archs import arch_spec
    from shared.curve import ClientKeys, CurveError
    from shared.weights import WeightsError, load_pretrained
    from tracker_proc.describer import HotSwapDescriber
    from tracker_proc.link import LearnerError, LearnerLink
    from tracker_proc.motformat import MotFormatError
    from tracker_proc.options import make_sinks, open_videos, preflight, video_sources
    from tracker_proc.run import track_sequence
    from tracker_proc.sinks.annotate import OutputError
    from tracker_proc.sinks.plots import PlotsUnavailable
    from tracker_proc.sources.detectors import DetectorError
    from tracker_proc.sources.folder import find_sequences, load_sequence, sequence_name
    from tracker_proc.sources.video import source_name
    from tracker_proc.trackers import shares_descriptors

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
            from tracker_proc.sinks.recording import Recorder
            # The platform says where the recording replays bit for bit (docs/PROTOCOL.md §12).
            recorder = Recorder(args.record, side="tracker", stream=args.stream,
                                meta={**json.loads(args.record_meta),
                                      "platform": float_platform(device)})
        hello = P.Hello(stream=args.stream, model=args.model, patch_size=spec.patch_size,
                        norm=spec.norm, descriptors=shares_descriptors(tracker_config(args)))
        link = LearnerLink(args.endpoint, hello,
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
            for note in seq.notes:  # input faults tolerated (skipped, sorted)
                log(f"warning: {note}")
            try:
                sinks = make_sinks(args, seq, out, several=len(openers) > 1,
                                   trace=Path(args.learner_trace) if args.learner_trace else None,
                                   stream=args.stream)
                report = track_sequence(seq, describer, out, config=tracker_config(args),
                                        link=link, max_frames=args.max_frames, sinks=sinks,
                                        realtime=args.realtime)
            finally:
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
