"""The tracker's per-sequence loop: read, crop, stream, (maybe swap), describe, associate."""

from __future__ import annotations

import contextlib
import itertools
import json
import sys
import time
from collections.abc import Sequence as Seq
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shared.archs import arch_spec
from shared.config import HybridConfig, TrackerConfig
from shared.runtime import release_free_memory
from tracker_proc.describer import HotSwapDescriber
from tracker_proc.draw import FrameView
from tracker_proc.hybrid import HybridTracker
from tracker_proc.link import LearnerLink
from tracker_proc.metrics import evaluate
from tracker_proc.motio import Sequence, read_mot_file, write_results
from tracker_proc.patches import crop_patches
from tracker_proc.stopwatch import Stopwatch
from tracker_proc.tracker import Tracker


@dataclass
class SequenceReport:
    """What one sequence run produced; written next to the results as ``<name>.run.json``."""

    sequence: str
    frames: int = 0
    detections: int = 0
    empty_boxes: int = 0  # boxes with nothing left inside the image after clipping
    # det.txt rows left out when the sequence was loaded (motio.load_sequence): zero or negative
    # width or height; a frame after the last image.
    invalid_boxes: int = 0
    rows_beyond_end: int = 0
    # A video file that stopped decoding before the frame count it states: that count (frames
    # is the last frame decoded); None when it ended where it said.
    frames_expected: int | None = None
    seconds: float = 0.0
    fps: float = 0.0
    tracks: int = 0
    swaps: list[dict] = field(default_factory=list)  # weights applied: frame, version, digest
    sent: int = 0
    dropped: int = 0
    resent: int = 0  # frames sent again to a restarted learner
    learner: dict | None = None  # the learner's seq_done summary (the last learner's)
    # When the learner was lost (died or stalled): the last frame of this sequence it was sent
    # (0: lost before the sequence began), and why. Tracking went on with the weights in use.
    learning_stopped_at: int | None = None
    learner_lost: str = ""
    # The frame from which a restarted learner's weights were due (0: from the start), and
    # every loss and reconnection of the sequence in order (tracker_proc.link.LinkStats.events:
    # a loss names the last frame acknowledged, "acked"; a reconnection the state resumed).
    learning_resumed_at: int | None = None
    learner_events: list[dict] = field(default_factory=list)
    precision: str = "fp32"  # what the tracker's CNN computed in
    # Timing, machine-dependent (never compared between runs): mean milliseconds per frame of
    # each stage; percentiles of each frame's own time (waits for the learner left out), with
    # the median of frames that swapped weights ("marked") against the rest; milliseconds to
    # put each swap's weights in use (the live tracks are then re-described: "redescribe");
    # from weights taken in to weights in use; bytes sent.
    stage_ms: dict[str, float] = field(default_factory=dict)
    frame_ms: dict[str, float] = field(default_factory=dict)
    swap_ms: list[float] = field(default_factory=list)
    swap_delay_ms: list[float] = field(default_factory=list)
    wire_bytes: int = 0
    metrics: dict | None = None
    metrics_error: str = ""  # why scoring against the ground truth failed, if it did
    results: str = ""
    results_s: float = 0.0  # computing the results after the last frame (the hybrid's fit)
    # The hybrid tracker's smoothing: the factors on its noise's standard deviations it was
    # fitted to (process_scale, measurement_scale; tracker_proc.noise_fit), 1 and 1 when not
    # fitted; None when nothing was smoothed.
    smoothing_noise: dict | None = None


def _warn(line: str) -> None:
    print(f"[tracker] {line}", file=sys.stderr, flush=True)


def make_tracker(config: TrackerConfig | HybridConfig | None, frame_rate: float,
                 ) -> Tracker | HybridTracker:
    """The tracker a config is for: the paper's (``TrackerConfig``, the default) or the hybrid
    one (``HybridConfig``), which needs the sequence's frame rate."""
    if isinstance(config, HybridConfig):
        return HybridTracker(config, frame_rate)
    return Tracker(config)


def track_sequence(seq: Sequence, describer: HotSwapDescriber, out_dir: Path, *,
                   config: TrackerConfig | HybridConfig | None = None,
                   link: LearnerLink | None = None,
                   max_frames: int | None = None, progress: bool | None = None,
                   sinks: Seq = (),
                   ) -> SequenceReport:
    """Track ``seq`` from its first frame, writing ``out_dir/<name>.txt`` (and ``.metrics.json``
    when the sequence has ground truth, and ``.run.json``).

    If a frame cannot be read, or the run is interrupted (SIGTERM, Ctrl-C) before the results are
    written, the rows tracked so far go to ``<name>.partial.txt`` before the exception
    propagates, so no finished work is lost. The results are written before the wait for the
    learner's summary; a run stopped during that wait keeps them (and a ``run.json`` without
    the summary). A source whose ``read_frame`` returns None
    has ended (a video); a live one (``seq.live``, a camera) also ends on Ctrl-C, with its
    results written as for any other end.

    ``sinks`` get every tracked frame (``on_frame(FrameView)``, :mod:`tracker_proc.draw`) and,
    once the files are written, ``close(report)`` (``close(None)`` when the run failed). They
    only look: nothing they do changes the results.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    patch_size = arch_spec(describer.arch).patch_size
    tracker = make_tracker(config, seq.info.frame_rate)
    report = SequenceReport(sequence=seq.name, precision=describer.precision,
                            invalid_boxes=getattr(seq, "skipped", {}).get("invalid_boxes", 0),
                            rows_beyond_end=getattr(seq, "skipped", {}).get("rows_beyond_end",
                                                                            0))
    if describer.reset():
        report.swaps.append({"frame": 1, "version": 0, "digest": describer.digest})
    if link:
        link.applied(describer.version)  # 0: reset to the pretrained weights
        events0 = len(link.stats.events)
        link.start_sequence(seq.name, reset=True)
        sent0, dropped0, resent0 = link.stats.sent, link.stats.dropped, link.stats.resent
        bytes0, delays0 = link.stats.bytes_sent, len(link.stats.swap_delays_ms)
        lost_before = not link.online
    n_frames = seq.num_frames if max_frames is None else min(max_frames, seq.num_frames)
    watch = Stopwatch(waits=("learner_wait",))
    # A built-in detector (video, camera) is a stage of its own; a det.txt lookup is not timed.
    detect = (lambda: watch("detect")) if getattr(seq, "detects", False) \
        else contextlib.nullcontext
    base_version = None  # the weights of the sequence's reset: steps are counted from them
    # The identities of a frame's patches are known once it is associated, after it was sent:
    # they go with the next frame sent (--hybrid-label-tracks).
    label_tracks = getattr(config, "label_tracks", False)
    labels = None
    start = time.perf_counter()
    try:
        # disable=None: a bar on a terminal, silence in logs and pipes.
        bar = tqdm(itertools.islice(itertools.count(1), n_frames), desc=seq.name, unit="frame",
                   total=n_frames if n_frames < sys.maxsize else None, leave=False,
                   disable=None if progress is None else not progress)
        for frame in bar:
            with watch("decode"):
                image = seq.read_frame(frame)
            if image is None:  # the stream ended (a video's frame count is an estimate)
                if not getattr(seq, "live", False) and frame <= seq.num_frames < sys.maxsize:
                    report.frames_expected = seq.num_frames  # a truncated file, most likely
                    _warn(f"{getattr(seq, 'where', seq.name)}: the stream ended after frame "
                          f"{frame - 1}, before the {seq.num_frames} frames the file states "
                          "(truncated?); what was decoded is tracked (run.json "
                          "frames_expected)")
                break
            with detect():
                dets = seq.frame_detections(frame)
            with watch("crop"):
                patches, kept = crop_patches(image, dets, patch_size)
            boxes = dets[kept, :4] if len(kept) else np.zeros((0, 4))
            if len(kept) < len(dets) and not report.empty_boxes:
                outside = dets[np.setdiff1d(np.arange(len(dets)), kept)[0], :4]
                _warn(f"{seq.name} frame {frame}: box {', '.join(f'{v:g}' for v in outside)} "
                      f"lies outside the {image.shape[1]}x{image.shape[0]} image: skipped "
                      "(these are counted in run.json empty_boxes)")
            scores = dets[kept, 4] if len(kept) else np.zeros(0)
            report.detections += len(dets)
            report.empty_boxes += len(dets) - len(kept)
            swapped = False
            if link:
                with watch("wire"):
                    sent = link.send_frame(frame, boxes, patches, labels)
                with watch("learner_wait"):  # deterministic: the ack of frame - lag
                    weights = link.weights_due(frame)
                if weights is not None:
                    if base_version is None:
                        base_version = weights.version
                    with watch("swap"):  # the new weights in use: loaded into the spare, exchanged
                        swapped = describer.swap(weights.tensors, weights.version,
                                                 weights.digest)
                    link.applied(describer.version)
                    if swapped:
                        report.swap_ms.append(round(1000 * watch.last, 3))
                        report.swaps.append({"frame": frame, "version": weights.version,
                                             "digest": weights.digest})
                        with watch("redescribe"):
                            tracker.redescribe(describer.describe)
                        with watch("trim"):  # a swap's temporaries would fragment the heap
                            release_free_memory()
            with watch("describe"):
                descriptors = describer.describe(patches)
            with watch("associate"):
                ids = tracker.update(frame, boxes, descriptors, patches, scores)
            if link and label_tracks:
                labels = (frame, tracker.last_labels) if sent else None
            report.frames = frame
            steps = 0 if base_version is None else describer.version - base_version
            fps = frame / max(time.perf_counter() - start, 1e-9)
            if sinks:
                with watch("draw"):
                    view = FrameView(frame, image, boxes, ids,
                                     np.asarray(getattr(tracker, "last_costs", ())), fps,
                                     describer.version, steps)
                    for sink in sinks:
                        sink.on_frame(view)
            if not bar.disable:
                bar.set_postfix(fps=f"{fps:.1f}", steps=steps, refresh=False)
            watch.lap(marked=swapped)
    except KeyboardInterrupt as exc:
        if not getattr(seq, "live", False):
            _failed(out_dir, seq, tracker, sinks, report.frames, exc)
            raise
        _warn(f"{seq.name}: stopped after frame {report.frames}")
    except BaseException as exc:  # an unreadable frame, SIGTERM: keep what was tracked
        _failed(out_dir, seq, tracker, sinks, report.frames, exc)
        raise
    # The tracker's own throughput: the learner's summary may take a moment more.
    report.seconds = time.perf_counter() - start
    report.fps = report.frames / report.seconds if report.seconds > 0 else 0.0
    timing = watch.summary()
    report.stage_ms, report.frame_ms = timing["stage_ms"], timing["frame_ms"]
    # The results before the wait for the learner's summary (up to --learner-timeout): a second
    # Ctrl-C, a SIGTERM or a kill during that wait must not cost what was tracked.
    began = time.perf_counter()
    try:
        rows = tracker.results()
    except BaseException as exc:  # stopped during the hybrid's noise fit: the rows without it
        _failed(out_dir, seq, tracker, sinks, report.frames, exc)
        raise
    report.results_s = time.perf_counter() - began
    fitted = getattr(tracker, "report_motion", None)
    if fitted is not None:
        report.smoothing_noise = {"process_scale": fitted.process_scale,
                                  "measurement_scale": fitted.measurement_scale}
    report.tracks = len({r[1] for r in rows})
    result_path = out_dir / f"{seq.name}.txt"
    write_results(result_path, rows)
    report.results = str(result_path)
    if seq.gt_path is not None:
        # Parsed when the sequence was loaded (a malformed line stopped it before tracking).
        gt = getattr(seq, "gt", None)
        try:
            gt = read_mot_file(seq.gt_path) if gt is None else gt
            # A run cut short by --max-frames is scored on the frames it saw.
            report.metrics = evaluate(gt[gt[:, 0] <= report.frames], read_mot_file(result_path))
        except Exception as exc:  # scoring must not cost run.json or the plots
            report.metrics_error = f"{type(exc).__name__}: {exc}"
            _warn(f"{seq.name}: could not score against {seq.gt_path}: {report.metrics_error}; "
                  f"run.json has no metrics")
        else:
            (out_dir / f"{seq.name}.metrics.json").write_text(
                json.dumps(report.metrics, indent=2) + "\n")
    interrupted: BaseException | None = None
    try:
        done = link.end_sequence(report.frames) if link else None
    except BaseException as exc:  # interrupted, or no summary in time: run.json goes without
        done, interrupted = None, exc
    if link:
        report.learner = asdict(done) if done else None
        report.sent, report.dropped = link.stats.sent - sent0, link.stats.dropped - dropped0
        report.resent = link.stats.resent - resent0
        report.wire_bytes = link.stats.bytes_sent - bytes0
        report.swap_delay_ms = [round(d, 3) for d in link.stats.swap_delays_ms[delays0:]]
        report.learner_events = link.stats.events[events0:]
        lost = [e for e in report.learner_events if e["event"] == "lost"]
        resumed = [e for e in report.learner_events if e["event"] == "reconnected"]
        if lost_before:
            report.learner_lost, report.learning_stopped_at = link.stats.lost, 0
        elif lost:
            report.learner_lost, report.learning_stopped_at = lost[0]["why"], lost[0]["frame"]
        if resumed:
            report.learning_resumed_at = resumed[0]["frame"]
    (out_dir / f"{seq.name}.run.json").write_text(json.dumps(asdict(report), indent=2) + "\n")
    if interrupted is not None:
        _warn(f"{seq.name}: stopped while waiting for the learner's summary; the results of "
              f"its {report.frames} frames are in {result_path} (run.json has no learner "
              "summary)")
        for sink in sinks:
            with contextlib.suppress(Exception):  # the run's own error is the one to report
                sink.close(None)
        raise interrupted
    for sink in sinks:
        sink.close(report)
    return report


def _failed(out_dir: Path, seq, tracker: Tracker | HybridTracker, sinks: Seq, frames: int,
            exc: BaseException) -> None:
    """Keep what a failed run tracked: the rows in ``<name>.partial.txt``, the sinks closed.
    The hybrid tracker's rows are smoothed without fitting its noise, which could take seconds
    of a stop's grace."""
    partial = out_dir / f"{seq.name}.partial.txt"
    rows = tracker.results(fit=False) if isinstance(tracker, HybridTracker) else tracker.results()
    write_results(partial, rows)
    why = "interrupted" if isinstance(exc, (SystemExit, KeyboardInterrupt)) else "failed"
    _warn(f"{seq.name}: {why} after frame {frames}; what was tracked is in {partial}")
    for sink in sinks:
        with contextlib.suppress(Exception):  # the run's own error is the one to report
            sink.close(None)
