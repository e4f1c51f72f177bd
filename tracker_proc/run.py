"""The tracker's per-sequence loop: read, crop, stream, (maybe swap), describe, associate."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shared.archs import arch_spec
from shared.config import TrackerConfig
from shared.runtime import release_free_memory
from tracker_proc.describer import HotSwapDescriber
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
    seconds: float = 0.0
    fps: float = 0.0
    tracks: int = 0
    swaps: list[dict] = field(default_factory=list)  # weights applied: frame, version, digest
    sent: int = 0
    dropped: int = 0
    learner: dict | None = None  # the learner's seq_done summary
    # When the learner was lost (died or stalled): the last frame of this sequence it was sent
    # (0: lost before the sequence began), and why. Tracking went on with the weights in use.
    learning_stopped_at: int | None = None
    learner_lost: str = ""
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
    results: str = ""


def _warn(line: str) -> None:
    print(f"[tracker] {line}", file=sys.stderr, flush=True)


def track_sequence(seq: Sequence, describer: HotSwapDescriber, out_dir: Path, *,
                   config: TrackerConfig | None = None, link: LearnerLink | None = None,
                   max_frames: int | None = None, progress: bool | None = None,
                   ) -> SequenceReport:
    """Track ``seq`` from its first frame, writing ``out_dir/<name>.txt`` (and ``.metrics.json``
    when the sequence has ground truth, and ``.run.json``).

    If a frame cannot be read, or the run is interrupted (SIGTERM, Ctrl-C) before the results are
    written, the rows tracked so far go to ``<name>.partial.txt`` before the exception
    propagates, so no finished work is lost.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    patch_size = arch_spec(describer.arch).patch_size
    tracker = Tracker(config)
    report = SequenceReport(sequence=seq.name, precision=describer.precision,
                            invalid_boxes=seq.skipped.get("invalid_boxes", 0),
                            rows_beyond_end=seq.skipped.get("rows_beyond_end", 0))
    if describer.reset():
        report.swaps.append({"frame": 1, "version": 0, "digest": describer.digest})
    if link:
        link.applied(describer.version)  # 0: reset to the pretrained weights
        link.start_sequence(seq.name, reset=True)
        sent0, dropped0 = link.stats.sent, link.stats.dropped
        bytes0, delays0 = link.stats.bytes_sent, len(link.stats.swap_delays_ms)
        lost_before = bool(link.stats.lost)
    n_frames = seq.num_frames if max_frames is None else min(max_frames, seq.num_frames)
    watch = Stopwatch(waits=("learner_wait",))
    start = time.perf_counter()
    try:
        # disable=None: a bar on a terminal, silence in logs and pipes.
        bar = tqdm(range(1, n_frames + 1), desc=seq.name, unit="frame", leave=False,
                   disable=None if progress is None else not progress)
        for frame in bar:
            with watch("decode"):
                image = seq.read_frame(frame)
            dets = seq.frame_detections(frame)
            with watch("crop"):
                patches, kept = crop_patches(image, dets, patch_size)
            boxes = dets[kept, :4] if len(kept) else np.zeros((0, 4))
            if len(kept) < len(dets) and not report.empty_boxes:
                outside = dets[np.setdiff1d(np.arange(len(dets)), kept)[0], :4]
                _warn(f"{seq.name} frame {frame}: box {', '.join(f'{v:g}' for v in outside)} "
                      f"lies outside the {image.shape[1]}x{image.shape[0]} image: skipped "
                      "(these are counted in run.json empty_boxes)")
            report.detections += len(dets)
            report.empty_boxes += len(dets) - len(kept)
            swapped = False
            if link:
                with watch("wire"):
                    link.send_frame(frame, boxes, patches)
                with watch("learner_wait"):  # deterministic: the ack of frame - lag
                    weights = link.weights_due(frame)
                if weights is not None:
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
                tracker.update(frame, boxes, descriptors, patches)
            report.frames = frame
            watch.lap(marked=swapped)
        # The tracker's own throughput: the learner's summary may take a moment more.
        report.seconds = time.perf_counter() - start
        report.fps = report.frames / report.seconds if report.seconds > 0 else 0.0
        done = link.end_sequence(report.frames) if link else None
    except BaseException as exc:  # an unreadable frame, SIGTERM, Ctrl-C: keep what was tracked
        partial = out_dir / f"{seq.name}.partial.txt"
        write_results(partial, tracker.results())
        why = "interrupted" if isinstance(exc, (SystemExit, KeyboardInterrupt)) else "failed"
        _warn(f"{seq.name}: {why} after frame {report.frames}; what was tracked is in {partial}")
        raise
    if link:
        report.learner = asdict(done) if done else None
        report.sent, report.dropped = link.stats.sent - sent0, link.stats.dropped - dropped0
        report.wire_bytes = link.stats.bytes_sent - bytes0
        report.swap_delay_ms = [round(d, 3) for d in link.stats.swap_delays_ms[delays0:]]
        if link.stats.lost:
            report.learner_lost = link.stats.lost
            report.learning_stopped_at = 0 if lost_before else link.stats.lost_after_frame
    timing = watch.summary()
    report.stage_ms, report.frame_ms = timing["stage_ms"], timing["frame_ms"]
    rows = tracker.results()
    report.tracks = len({r[1] for r in rows})
    result_path = out_dir / f"{seq.name}.txt"
    write_results(result_path, rows)
    report.results = str(result_path)
    if seq.gt_path is not None:
        gt = read_mot_file(seq.gt_path)
        # A run cut short by --max-frames is scored on the frames it saw.
        report.metrics = evaluate(gt[gt[:, 0] <= report.frames], read_mot_file(result_path))
        (out_dir / f"{seq.name}.metrics.json").write_text(json.dumps(report.metrics, indent=2)
                                                          + "\n")
    (out_dir / f"{seq.name}.run.json").write_text(json.dumps(asdict(report), indent=2) + "\n")
    return report
