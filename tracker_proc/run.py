"""The tracker's per-sequence loop: read, crop, stream, (maybe swap), describe, associate.

:class:`SequenceRun` does one frame's work at a time for whoever drives it: :func:`track_sequence`
over a :class:`~tracker_proc.sources.Source` (the command line), or :class:`delta_tracking.Tracker`
over a user's own loop. Both get the same rows from the same inputs.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import sys
import time
from collections.abc import Iterator
from collections.abc import Sequence as Seq
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from shared.archs import arch_spec
from shared.config import HybridConfig, TrackerConfig
from shared.protocol import Weights
from shared.runtime import release_free_memory
from tracker_proc.describer import HotSwapDescriber
from tracker_proc.link import LearnerLink
from tracker_proc.metrics import evaluate
from tracker_proc.motformat import read_mot_file, write_results
from tracker_proc.patches import crop_patches
from tracker_proc.sinks import FrameView, Sink
from tracker_proc.sinks.online import OnlineRows
from tracker_proc.sources import Source
from tracker_proc.sources.paced import Pace
from tracker_proc.stopwatch import Stopwatch
from tracker_proc.swap import IdleWorker, StagedSwap
from tracker_proc.trackers import FrameTracks, Row, learner_buffer, make_tracker, redescribe


@dataclass
class SequenceReport:
    """What one sequence run produced; written next to the results as ``<name>.run.json``."""

    sequence: str
    tracker: str = "hybrid"  # whose rules: "hybrid" or "paper" (tracker_proc.trackers)
    frames: int = 0  # the last frame tracked
    tracked: int = 0  # frames tracked: fewer than frames where --realtime skipped some
    # --realtime: frames that arrived while the tracker was busy, skipped, as (first, last)
    # runs; the results and metrics are over every frame up to the last (none: None).
    frames_skipped: int | None = None
    skipped: list[list[int]] | None = None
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
    # The patches the learner's buffers were asked to hold (seq_start's buffer_length: a slow
    # camera, HybridConfig.buffer_s); None: the learner's own length.
    learner_buffer: int | None = None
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
    online: str = ""  # the online rows, appended frame by frame (tracker_proc.sinks.online)
    results_s: float = 0.0  # computing the results after the last frame (the hybrid's fit)
    # The hybrid tracker's smoothing: the factors on its noise's standard deviations it was
    # fitted to (process_scale, measurement_scale; tracker_proc.trackers.noise_fit), 1 and 1
    # when not fitted; None when nothing was smoothed.
    smoothing_noise: dict | None = None
    # The hybrid tracker's calibration of raw detection scores (tracker_proc.trackers.scores):
    # its labels and fit; None when the scores were probabilities (or no score).
    score_calibration: dict | None = None


def _warn(line: str) -> None:
    print(f"[tracker] {line}", file=sys.stderr, flush=True)


def tracker_name(config: TrackerConfig | HybridConfig | None) -> str:
    """Whose rules a config holds: ``"paper"`` or ``"hybrid"`` (the default)."""
    return "paper" if isinstance(config, TrackerConfig) else "hybrid"


class Frame(NamedTuple):
    """One frame as :meth:`SequenceRun.step` decided it.

    ``kept``: the indices of the detections that were described (a box with nothing inside the
    image is not); ``tracks`` index those (``FrameTracks.online``'s detection column too).
    """

    tracks: FrameTracks
    kept: np.ndarray
    swapped: bool


class SequenceRun:
    """One sequence tracked frame by frame.

    Starting it resets the descriptor to its pretrained weights and starts the sequence on the
    learner link, if any; each :meth:`step` crops the frame's detections, streams them to the
    learner, applies the weights due (the tracker re-describes what it keeps), describes them,
    associates them and hands the frame to the sinks. :meth:`end_learning` closes the sequence
    on the link. The report (``run.json``) is filled as it goes.

    Parameters
    ----------
    name : the sequence's name (the learner's too)
    describer : the CNN, whose weights the learner's replace between frames
    config : the tracker's rules (:func:`~tracker_proc.trackers.make_tracker`)
    frame_rate : the source's frames per second (the hybrid tracker's seconds are frames)
    link : the learner, or None to track with the pretrained weights
    sinks : get every frame (:class:`~tracker_proc.sinks.Sink`)
    skipped : detection rows the source left out, by reason (``run.json``)
    raw_scores : the detector's scores are not probabilities (the hybrid tracker calibrates
        them); None: the tracker tells from the scores it sees
    paced : frames come at a camera's pace and the caller hands the run its waits for the next
        frame (:meth:`idle`)

    Where the loop waits (for a paced source's next frame, for a deterministic learner's
    acknowledgement) a staged swap is re-described in those waits, on the loop's own thread,
    rather than on a worker thread that competes with the frames for the cores, and the heap is
    trimmed after a swap there too; elsewhere (async, frames as fast as they come) a worker
    thread does it.
    """

    def __init__(self, name: str, describer: HotSwapDescriber, *,
                 config: TrackerConfig | HybridConfig | None = None, frame_rate: float = 30.0,
                 link: LearnerLink | None = None, sinks: Seq[Sink] = (),
                 skipped: dict[str, int] | None = None, raw_scores: bool | None = None,
                 paced: bool = False) -> None:
        self.describer, self.link, self.sinks = describer, link, list(sinks)
        self.patch_size = arch_spec(describer.arch).patch_size
        self.tracker = make_tracker(config, frame_rate, raw_scores)
        skipped = skipped or {}
        self.report = SequenceReport(sequence=name, tracker=tracker_name(config),
                                     precision=describer.precision,
                                     invalid_boxes=skipped.get("invalid_boxes", 0),
                                     rows_beyond_end=skipped.get("rows_beyond_end", 0))
        # A frame's own time leaves out what it waited for: the learner's ack (deterministic)
        # and, with --realtime, the camera's next frame (the work done in those waits included).
        self.watch = Stopwatch(waits=("learner_wait", "camera_wait", "idle_work"))
        self._base_version: int | None = None  # the weights of the reset: steps count from them
        # The identities of a frame's patches are known once it is associated, after it was
        # sent: they go with the next frame sent (--hybrid-label-tracks).
        self._labels: tuple[int, list[int]] | None = None
        self._incoming: Weights | None = None  # weights taken, to stage once nothing is
        self._staged: StagedSwap | None = None
        # The loop has waits to work in (the class docstring).
        self._waits = paced or (link is not None and link.mode == "deterministic")
        # The frame of a swap whose heap trim waits for the loop's next wait (None: none).
        self._trim_due: int | None = None
        self._worker: ThreadPoolExecutor | IdleWorker | None = None  # re-describes staged swaps
        if describer.reset():
            self.report.swaps.append({"frame": 1, "version": 0, "digest": describer.digest})
        if link:
            link.applied(describer.version)  # 0: reset to the pretrained weights
            self._events0 = len(link.stats.events)
            # A slow camera's hybrid run asks for buffers that span the paper's time.
            asked = learner_buffer(config, frame_rate)
            self.report.learner_buffer = asked or None
            link.start_sequence(name, reset=True, buffer_length=asked)
            s = link.stats
            self._marks = (s.sent, s.dropped, s.resent, s.bytes_sent, len(s.swap_delays_ms))
            self._lost_before = not link.online
        self._start = time.perf_counter()

    @property
    def steps(self) -> int:
        """The learner's optimisation steps in the weights in use, since the sequence began."""
        return 0 if self._base_version is None else self.describer.version - self._base_version

    @property
    def fps(self) -> float:
        """Frames tracked per second so far."""
        return self.report.tracked / max(time.perf_counter() - self._start, 1e-9)

    def step(self, frame: int, image: np.ndarray, dets: np.ndarray) -> Frame:
        """Track frame ``frame`` (1, 2, 3 ...): ``image`` RGB uint8, ``dets`` ``(N, 5)`` rows of
        1-based ``x, y, w, h`` and a score (a probability, or -1 for none)."""
        report, watch, link = self.report, self.watch, self.link
        with watch("crop"):
            patches, kept = crop_patches(image, dets, self.patch_size)
        boxes = dets[kept, :4] if len(kept) else np.zeros((0, 4))
        if len(kept) < len(dets) and not report.empty_boxes:
            outside = dets[np.setdiff1d(np.arange(len(dets)), kept)[0], :4]
            _warn(f"{report.sequence} frame {frame}: box {', '.join(f'{v:g}' for v in outside)} "
                  f"lies outside the {image.shape[1]}x{image.shape[0]} image: skipped "
                  "(these are counted in run.json empty_boxes)")
        scores = dets[kept, 4] if len(kept) else np.zeros(0)
        report.detections += len(dets)
        report.empty_boxes += len(dets) - len(kept)
        swapped = sent = False
        # The learner builds its buffers from the tracker's descriptors where it takes them
        # (the hybrid's share_descriptors), so those are computed before the frame goes.
        share = link is not None and link.takes_descriptors
        if link and not share:
            with watch("wire"):
                sent = link.send_frame(frame, boxes, patches, self._labels)
        if link:
            with watch("learner_wait"):  # deterministic: the ack of frame - lag
                weights = link.weights_due(frame, idle=self._work_in_wait)
            if weights is not None:
                if self._base_version is None:
                    self._base_version = weights.version
                link.hold(weights.version)
                self._incoming = weights  # the newest taken; an older one not staged is moot
            if self._trim_due is not None and self._trim_due < frame:
                with watch("trim"):  # no wait came since the swap (the learner was ahead)
                    self._trim()
            swapped = self._swaps(frame)
        with watch("describe"):
            descriptors = self.describer.describe(patches)
        if share:
            with watch("wire"):
                sent = link.send_frame(frame, boxes, patches, self._labels,
                                       (descriptors, self.describer.version))
        with watch("associate"):
            tracks = self.tracker.update(frame, boxes, descriptors, patches, scores)
        if link and tracks.labels is not None:
            self._labels = (frame, tracks.labels) if sent else None
        report.frames = frame
        report.tracked += 1
        if self.sinks:
            with watch("sinks"):  # the online rows, and what flags ask for (drawing, plots)
                view = FrameView(frame, image, boxes, tracks.ids, tracks.online, tracks.costs,
                                 self.fps, self.describer.version, self.steps)
                for sink in self.sinks:
                    sink.on_frame(view)
        if self._staged is not None:
            self._staged.handover(frame)  # what this frame added to the tracker's memory
            worker = self._worker
            if (self.link.mode == "deterministic" and isinstance(worker, IdleWorker)
                    and worker.pending):
                # What the learner's waits left undone, spread over the frames until it is
                # due (so the swap's own frame is not left all of it).
                with watch("keep_pace"):
                    worker.keep_pace(self._staged.due - frame)
        watch.lap(marked=swapped)
        return Frame(tracks, kept, swapped)

    def _swaps(self, frame: int) -> bool:
        """Before ``frame`` is described: put a staged swap that is due in use, then stage the
        newest weights taken, or swap them in at once (``swap_spread`` 0); returns whether any
        swap work was done (the frame is marked in ``frame_ms``)."""
        spread, worked = self.tracker.swap_spread, False
        staged, deterministic = self._staged, self.link.mode == "deterministic"
        # Deterministic: at the frame it is due, whatever the worker has left; async: at the
        # first frame from then on that the worker is ready by (the class's docstring).
        if staged is not None and frame >= staged.due and (deterministic or staged.ready()):
            self._staged, worked = None, True
            with self.watch("swap"):  # what the worker has left, then the models exchanged
                changed = staged.commit()
            self._in_use(frame, staged.weights, changed, staged=staged.frame)
        if self._incoming is not None and self._staged is None:
            weights, self._incoming, worked = self._incoming, None, True
            if spread:
                if self._worker is None:
                    self._worker = (IdleWorker() if self._waits else
                                    ThreadPoolExecutor(1, thread_name_prefix="redescribe"))
                # Due ``spread`` frames on: what the tracker will have forgotten by then is
                # never re-described.
                with self.watch("stage"):  # noted for the spare model, handed to the worker
                    self._staged = StagedSwap(self.describer, self.tracker, weights, frame,
                                              self._worker, due=frame + spread)
                if not self._staged.changed:  # the weights in use already
                    self._staged = None
                    self.link.applied(self.describer.version)
            else:
                with self.watch("swap"):  # the new weights in use: loaded into the spare, exchanged
                    changed = self.describer.swap(weights.tensors, weights.version,
                                                  weights.digest)
                if changed:
                    with self.watch("redescribe"):
                        redescribe(self.tracker, self.describer.describe)
                self._in_use(frame, weights, changed)
        return worked

    def idle(self, seconds: float) -> float:
        """The caller has ``seconds`` to wait before the next frame arrives (``paced``): the
        heap is trimmed after a swap, and a staged swap re-described, in them; returns the
        seconds still to wait."""
        if not self._work_left():
            return seconds
        with self.watch("idle_work"):
            deadline = time.perf_counter() + seconds
            if self._trim_due is not None:
                self._trim()
            left = max(0.0, deadline - time.perf_counter())
            return self._worker.work_for(left) if isinstance(self._worker, IdleWorker) else left

    def _work_in_wait(self) -> bool:
        """One piece of the work kept for the loop's waits, done while the learner's answer is
        awaited: the heap trimmed, or a slice of a staged swap. Returns whether more is left."""
        if not self._work_left():
            return False
        with self.watch("idle_work"):
            if self._trim_due is not None:
                self._trim()
            else:
                self._worker.work_once()
        return self._work_left()

    def _work_left(self) -> bool:
        return self._trim_due is not None or (isinstance(self._worker, IdleWorker)
                                              and self._worker.pending)

    def _trim(self) -> None:
        """Hand the heap back after a swap (:func:`~shared.runtime.release_free_memory`)."""
        release_free_memory()
        self._trim_due = None

    def _in_use(self, frame: int, weights, changed: bool, staged: int | None = None) -> None:
        """The weights are in use from ``frame`` on: the link told, the swap recorded."""
        self.link.applied(self.describer.version)
        if not changed:
            return
        self.report.swap_ms.append(round(1000 * self.watch.last, 3))
        entry = {"frame": frame, "version": weights.version, "digest": weights.digest}
        if staged is not None:
            entry["staged"] = staged
        self.report.swaps.append(entry)
        # A swap's temporaries would fragment the heap: it is trimmed off the frame's path,
        # in the loop's next wait or on the re-describing thread, idle now.
        if self._waits:
            self._trim_due = frame
        elif isinstance(self._worker, ThreadPoolExecutor):
            self._worker.submit(release_free_memory)
        else:
            with self.watch("trim"):
                self._trim()

    def _let_go(self) -> None:
        """The sequence is over: a swap still staged is never put in use, and the worker goes
        once it has finished with the spare model."""
        if self._staged is not None:
            self._staged.abandon()
            self._staged = None
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def stop_clock(self) -> None:
        """The tracker's own throughput and stage times, once the last frame is tracked (the
        learner's summary may take a moment more)."""
        self._let_go()
        report = self.report
        report.seconds = time.perf_counter() - self._start
        report.fps = report.tracked / report.seconds if report.seconds > 0 else 0.0
        timing = self.watch.summary()
        report.stage_ms, report.frame_ms = timing["stage_ms"], timing["frame_ms"]

    def results(self, final: bool = True) -> list[Row]:
        """The end-of-sequence rows (:meth:`~tracker_proc.trackers.OnlineTracker.results`),
        their time and smoothing in the report."""
        began = time.perf_counter()
        rows = self.tracker.results(final)
        self.report.results_s = time.perf_counter() - began
        self.report.smoothing_noise = self.tracker.smoothing_noise
        self.report.score_calibration = self.tracker.score_calibration
        self.report.tracks = len({r[1] for r in rows})
        return rows

    def end_learning(self, wait: float | None = None) -> None:
        """End the sequence on the learner link: its summary (None if it did not come; async
        waits at most ``wait`` seconds) and what the link counted, in the report. An interrupt
        or a link error during the wait propagates, with the report filled all the same."""
        link, report = self.link, self.report
        if not link:
            return
        done = None
        try:
            done = link.end_sequence(report.frames, wait)
        finally:
            s = link.stats
            sent0, dropped0, resent0, bytes0, delays0 = self._marks
            report.learner = asdict(done) if done else None
            report.sent, report.dropped = s.sent - sent0, s.dropped - dropped0
            report.resent = s.resent - resent0
            report.wire_bytes = s.bytes_sent - bytes0
            report.swap_delay_ms = [round(d, 3) for d in s.swap_delays_ms[delays0:]]
            report.learner_events = s.events[self._events0:]
            lost = [e for e in report.learner_events if e["event"] == "lost"]
            resumed = [e for e in report.learner_events if e["event"] == "reconnected"]
            if self._lost_before:
                report.learner_lost, report.learning_stopped_at = s.lost, 0
            elif lost:
                report.learner_lost, report.learning_stopped_at = lost[0]["why"], lost[0]["frame"]
            if resumed:
                report.learning_resumed_at = resumed[0]["frame"]

    def close_sinks(self, report: SequenceReport | None) -> None:
        """Hand the sinks the end of the sequence (None: it failed; a sink's own error then
        does not hide the run's)."""
        for sink in self.sinks:
            if report is None:
                with contextlib.suppress(Exception):
                    sink.close(None)
            else:
                sink.close(report)

    def keep_partial(self, out_dir: Path, exc: BaseException) -> None:
        """Keep what a failed or stopped run tracked: the rows in ``<name>.partial.txt`` (at
        once: no refinement that takes seconds of a stop's grace), the sinks closed."""
        self._let_go()
        name = self.report.sequence
        partial = out_dir / f"{name}.partial.txt"
        write_results(partial, self.tracker.results(final=False))
        why = "interrupted" if isinstance(exc, (SystemExit, KeyboardInterrupt)) else "failed"
        _warn(f"{name}: {why} after frame {self.report.frames}; what was tracked is in {partial}")
        self.close_sinks(None)


def _frames(seq: Source, n_frames: int, progress: bool | None, pace: Pace | None,
            ) -> Iterator[int] | tqdm:
    """The frame numbers to track, 1 to ``n_frames``, in order: every one, or those ``pace``
    delivers (the newest arrived each time the tracker asks)."""
    numbers = pace.frames(n_frames) if pace else itertools.islice(itertools.count(1), n_frames)
    # disable=None: a bar on a terminal, silence in logs and pipes.
    return tqdm(numbers, desc=seq.name, unit="frame",
                total=n_frames if n_frames < sys.maxsize else None, leave=False,
                disable=None if progress is None else not progress)


def _read(seq: Source, frame: int, last: int) -> np.ndarray | None:
    """Frame ``frame`` of ``seq``, or None once it has ended. A paced source skips frames; a
    video decodes in order only, so the frames after ``last`` before it are decoded and let
    go (as a camera's driver would)."""
    if not seq.random_access:
        for skipped in range(last + 1, frame):
            if seq.read_frame(skipped) is None:
                return None
    return seq.read_frame(frame)


def track_sequence(seq: Source, describer: HotSwapDescriber, out_dir: Path, *,
                   config: TrackerConfig | HybridConfig | None = None,
                   link: LearnerLink | None = None,
                   max_frames: int | None = None, progress: bool | None = None,
                   sinks: Seq[Sink] = (), realtime: bool = False,
                   ) -> SequenceReport:
    """Track ``seq`` from its first frame, writing ``out_dir/<name>.txt`` (and ``.metrics.json``
    when the sequence has ground truth, and ``.run.json``), and each frame's online rows to
    ``out_dir/<name>.online.txt`` as it goes (:mod:`tracker_proc.sinks.online`).

    If a frame cannot be read, or the run is interrupted (SIGTERM, Ctrl-C) before the results are
    written, the rows tracked so far go to ``<name>.partial.txt`` before the exception
    propagates, so no finished work is lost. The results are written before the wait for the
    learner's summary; a run stopped during that wait keeps them (and a ``run.json`` without
    the summary). A source whose ``read_frame`` returns None has ended (a video); a live one
    (``seq.live``, a camera) also ends on Ctrl-C, with its results written as for any other end.

    ``sinks`` get every tracked frame (``on_frame(FrameView)``) and, once the files are written,
    ``close(report)`` (``close(None)`` when the run failed). ``realtime``: the frames are
    delivered at the source's frame rate, those that arrive while the tracker is busy skipped
    (:mod:`tracker_proc.sources.paced`; a live source is paced by its camera already).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    online = OnlineRows(out_dir / f"{seq.name}.online.txt")
    paced = realtime and not seq.live
    run = SequenceRun(seq.name, describer, config=config, frame_rate=seq.info.frame_rate,
                      link=link, sinks=[online, *sinks], skipped=seq.skipped,
                      raw_scores=seq.raw_scores, paced=paced)
    report, watch = run.report, run.watch
    report.online = str(online.path)
    n_frames = seq.num_frames if max_frames is None else min(max_frames, seq.num_frames)
    # A built-in detector (video, camera) is a stage of its own; a det.txt lookup is not timed.
    detect = (lambda: watch("detect")) if seq.detects else contextlib.nullcontext
    pace = None
    if paced:
        def wait_for_camera(seconds: float) -> None:
            left = run.idle(seconds)  # a staged swap's re-describing first
            with watch("camera_wait"):
                time.sleep(left)
        pace = Pace(seq.info.frame_rate, sleep=wait_for_camera)
    try:
        bar = _frames(seq, n_frames, progress, pace)
        for frame in bar:
            with watch("decode"):
                image = _read(seq, frame, report.frames)
            if image is None:  # the stream ended (a video's frame count is an estimate)
                if not seq.live and frame <= seq.num_frames < sys.maxsize:
                    report.frames_expected = seq.num_frames  # a truncated file, most likely
                    _warn(f"{seq.where}: the stream ended after frame {frame - 1}, before the "
                          f"{seq.num_frames} frames the file states (truncated?); what was "
                          "decoded is tracked (run.json frames_expected)")
                break
            with detect():
                dets = seq.frame_detections(frame)
            run.step(frame, image, dets)
            if not bar.disable:
                bar.set_postfix(fps=f"{run.fps:.1f}", steps=run.steps, refresh=False)
    except KeyboardInterrupt as exc:
        if not seq.live:
            run.keep_partial(out_dir, exc)
            raise
        _warn(f"{seq.name}: stopped after frame {report.frames}")
    except BaseException as exc:  # an unreadable frame, SIGTERM: keep what was tracked
        run.keep_partial(out_dir, exc)
        raise
    run.stop_clock()
    if pace is not None:
        report.frames_skipped = pace.frames_skipped
        report.skipped = [list(r) for r in pace.skipped]
    # The results before the wait for the learner's summary (up to --learner-timeout): a second
    # Ctrl-C, a SIGTERM or a kill during that wait must not cost what was tracked.
    try:
        rows = run.results()
    except BaseException as exc:  # stopped during the hybrid's noise fit: the rows without it
        run.keep_partial(out_dir, exc)
        raise
    result_path = out_dir / f"{seq.name}.txt"
    write_results(result_path, rows)
    report.results = str(result_path)
    if seq.gt_path is not None:
        # Parsed when the sequence was loaded (a malformed line stopped it before tracking).
        try:
            gt = read_mot_file(seq.gt_path) if seq.gt is None else seq.gt
            # A run cut short by --max-frames is scored on the frames it saw.
            report.metrics = evaluate(gt[gt[:, 0] <= report.frames], read_mot_file(result_path))
        except Exception as exc:  # scoring must not cost run.json or the plots
            report.metrics_error = f"{type(exc).__name__}: {exc}"
            _warn(f"{seq.name}: could not score against {seq.gt_path}: {report.metrics_error}; "
                  f"run.json has no metrics")
        else:
            if pace is not None:  # scored over every frame, the skipped ones too
                report.metrics["frames_skipped"] = report.frames_skipped
            (out_dir / f"{seq.name}.metrics.json").write_text(
                json.dumps(report.metrics, indent=2) + "\n")
    interrupted: BaseException | None = None
    try:
        run.end_learning()
    except BaseException as exc:  # interrupted, or no summary in time: run.json goes without
        interrupted = exc
    (out_dir / f"{seq.name}.run.json").write_text(json.dumps(asdict(report), indent=2) + "\n")
    if interrupted is not None:
        _warn(f"{seq.name}: stopped while waiting for the learner's summary; the results of "
              f"its {report.frames} frames are in {result_path} (run.json has no learner "
              "summary)")
        run.close_sinks(None)
        raise interrupted
    run.close_sinks(report)
    return report
