"""DELTA in your own loop: ``tracks = tracker.update(dets, frame)``, as boxmot, norfair and
supervision's ByteTrack are called, while a learner process refines the descriptor online.

Boxes follow boxmot's layout, in pixels of the frame with ``(0, 0)`` its top-left corner:

- detections in: ``(N, 4 | 5 | 6)`` rows of ``x1, y1, x2, y2[, score[, class]]``;
- tracks out: ``(M, 8)`` rows of ``x1, y1, x2, y2, id, score, class, det_index``.

Everything the tracker does per frame is :class:`tracker_proc.run.SequenceRun`'s, the command
line's loop, so a deterministic run through this API gives exactly the rows ``launch.py`` gives
for the same frames and detections.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from delta_tracking.learner import Learner, default_train_threads
from delta_tracking.supervisor import reconnect_wait
from shared.config import HybridConfig, TrackerConfig

if TYPE_CHECKING:
    from tracker_proc.link import LearnerLink
    from tracker_proc.run import SequenceRun

TRACKERS = ("hybrid", "paper")
MODES = ("deterministic", "async")
TRACK_COLUMNS = ("x1", "y1", "x2", "y2", "id", "score", "class", "det_index")
RESULT_COLUMNS = ("frame", "id", "x1", "y1", "x2", "y2")


def detections_to_mot(dets: np.ndarray) -> np.ndarray:
    """``(N, 4 | 5 | 6)`` ``x1, y1, x2, y2[, score[, class]]`` rows as the tracker's ``(N, 5)``
    1-based MOT boxes ``x, y, w, h`` and score (-1, MOT's "none", without one)."""
    mot = np.full((len(dets), 5), -1.0)
    mot[:, 0:2] = dets[:, 0:2] + 1.0
    mot[:, 2:4] = dets[:, 2:4] - dets[:, 0:2]
    if dets.shape[1] > 4:
        mot[:, 4] = dets[:, 4]
    return mot


def mot_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    """1-based MOT ``x, y, w, h`` boxes as 0-based ``x1, y1, x2, y2``."""
    xyxy = np.empty((len(boxes), 4))
    xyxy[:, 0:2] = boxes[:, 0:2] - 1.0
    xyxy[:, 2:4] = xyxy[:, 0:2] + boxes[:, 2:4]
    return xyxy


def _as_detections(dets: Any) -> np.ndarray:
    arr = np.asarray(dets, dtype=np.float64) if dets is not None else np.zeros((0, 4))
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] not in (4, 5, 6):
        raise ValueError(f"detections must be (N, 4), (N, 5) or (N, 6) rows of x1, y1, x2, y2"
                         f"[, score[, class]], got an array of shape {arr.shape}")
    if not np.isfinite(arr).all():
        row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"detection {row} is not finite: {arr[row].tolist()}")
    return arr


def _as_image(frame: Any, rgb: bool) -> np.ndarray:
    import cv2

    image = np.asarray(frame)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"frame must be an H x W x 3 uint8 image, got {image.dtype} "
                         f"{image.shape}")
    return np.ascontiguousarray(image) if rgb else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class Tracker:
    """A multi-object tracker whose appearance descriptor learns while it runs.

    Parameters
    ----------
    tracker : ``"hybrid"`` (default: the DELTA descriptor with motion, occlusion handling and
        re-identification) or ``"paper"`` (the paper's appearance-only rules)
    learning : train the descriptor online in a learner process (False: the pretrained one)
    mode : ``"deterministic"`` (the weights finished at frame *t* are used from frame
        *t* + ``lag``: results are a pure function of the inputs) or ``"async"`` (never waits
        for the learner; frames it has no time for are not learned from)
    lag, model, precision, device, weights, seed, threads : as ``launch.py``'s flags
    config : the rules, :class:`~shared.config.HybridConfig` or
        :class:`~shared.config.TrackerConfig` (the paper's); default: ``tracker``'s defaults
    frame_rate : the source's frames per second (the hybrid tracker counts seconds in frames)
    rgb : frames are RGB (default: BGR, as OpenCV reads them)
    learner : a :class:`~delta_tracking.Learner` several trackers share, or the endpoint of a
        learner that runs elsewhere (``tcp://host:5555``); default: a learner of its own,
        started on first use and stopped by :meth:`close`
    curve_server_key, curve_client_secret : key files for a CURVE learner on another machine
    stream : this tracker's name on the learner (one per camera when they share one)
    name : the sequence's name (the learner logs it; :meth:`save_weights` records it)
    easy_positives, random_negatives : the paper's ablations (a learner of its own only)
    learner_timeout : seconds to wait for the learner before giving up (deterministic)

    Attributes
    ----------
    version : the learner's model version in use (0: pretrained)
    steps : the learner's optimisation steps in the weights in use
    fps : frames tracked per second so far
    frames : frames tracked so far
    """

    def __init__(self, tracker: str = "hybrid", *, learning: bool = True,
                 mode: str = "deterministic", lag: int = 8, model: str = "alexnet3",
                 precision: str = "auto", device: str = "auto",
                 weights: str | os.PathLike | None = None, seed: int = 0, threads: int = 0,
                 config: HybridConfig | TrackerConfig | None = None, frame_rate: float = 30.0,
                 rgb: bool = False, learner: Learner | str | None = None,
                 curve_server_key: str | os.PathLike | None = None,
                 curve_client_secret: str | os.PathLike | None = None,
                 stream: str = "tracker-0", name: str = "sequence",
                 easy_positives: bool = False, random_negatives: bool = False,
                 learner_timeout: float = 300.0) -> None:
        if tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {', '.join(TRACKERS)}, not {tracker!r}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, not {mode!r}")
        if config is None:
            config = TrackerConfig() if tracker == "paper" else HybridConfig()
        wanted = TrackerConfig if tracker == "paper" else HybridConfig
        if not isinstance(config, wanted):
            raise ValueError(f"tracker={tracker!r} takes a {wanted.__name__}, not "
                             f"{type(config).__name__}")
        if not frame_rate > 0:
            raise ValueError(f"frame_rate must be above 0, got {frame_rate}")
        if (curve_server_key or curve_client_secret) and not isinstance(learner, str):
            raise ValueError("curve_server_key and curve_client_secret are for a learner "
                             "named by its endpoint (learner='tcp://host:port')")
        if learner is not None and not learning:
            raise ValueError("learner= was given with learning=False")
        if isinstance(learner, Learner) and learner.model != model:
            raise ValueError(f"the learner serves {learner.model!r}, this tracker {model!r}")
        self.config, self.mode, self.lag, self.model = config, mode, lag, model
        self.precision, self.device, self.weights = precision, device, weights
        self.seed, self.threads, self.frame_rate, self.rgb = seed, threads, frame_rate, rgb
        self.learning, self.stream, self.name = learning, stream, name
        self.learner_timeout = learner_timeout
        self._curve = (curve_server_key, curve_client_secret)
        self._learner = learner
        self._own_learner: Learner | None = None
        if learning and learner is None:
            self._own_learner = Learner(
                model=model, weights=weights, device=device, precision=precision, seed=seed,
                threads=threads, train_threads=default_train_threads(threads, mode),
                easy_positives=easy_positives, random_negatives=random_negatives, once=True)
        elif easy_positives or random_negatives:
            raise ValueError("easy_positives and random_negatives set a learner of this "
                             "tracker's own: give them to the Learner instead")
        self._run: SequenceRun | None = None
        self._link: LearnerLink | None = None
        self._closed = False
        self._results: tuple[int, list] | None = None  # (frames, rows) of the last results()

    # ------------------------------------------------------------------ life cycle

    def start(self) -> Tracker:
        """Load the descriptor and, with learning, start (or join) the learner: done by the
        first :meth:`update` or ``with`` if not called before. Returns ``self``."""
        if self._closed:
            raise RuntimeError("this Tracker is closed")
        if self._run is not None:
            return self
        from shared import protocol as P
        from shared.archs import arch_spec
        from shared.runtime import configure_torch, resolve_precision
        from shared.weights import load_pretrained
        from tracker_proc.describer import HotSwapDescriber
        from tracker_proc.link import LearnerLink
        from tracker_proc.run import SequenceRun
        from tracker_proc.trackers import shares_descriptors

        # As the tracker process does: threads (half the cores beside a learner; BLAS on one),
        # and in deterministic mode seeds and deterministic kernels, for this whole process.
        dev = configure_torch(self.device, self.threads, self.seed, share=self.learning,
                              deterministic=self.mode == "deterministic")
        precision, _ = resolve_precision(self.precision, dev)
        state = load_pretrained(self.model, self.weights, log=_log)
        describer = HotSwapDescriber(self.model, state, dev, precision)
        link = None
        if self.learning:
            spec = arch_spec(self.model)
            hello = P.Hello(stream=self.stream, model=self.model, patch_size=spec.patch_size,
                            norm=spec.norm, descriptors=shares_descriptors(self.config))
            link = LearnerLink(self._endpoint(), hello, mode=self.mode, lag=self.lag,
                               timeout=self.learner_timeout, curve=self._curve_keys(),
                               reconnect_wait=self._reconnect_wait())
            self._link = link
            link.connect()
        self._run = SequenceRun(self.name, describer, config=self.config,
                                frame_rate=self.frame_rate, link=link)
        return self

    def _endpoint(self) -> str:
        learner = self._own_learner or self._learner
        return learner if isinstance(learner, str) else learner.endpoint

    def _reconnect_wait(self) -> float:
        learner = self._own_learner or self._learner
        if isinstance(learner, Learner) and learner.restarts:
            return reconnect_wait(learner.restarts, learner.restart_backoff)
        return 0.0

    def _curve_keys(self):
        if not any(self._curve):
            return None
        from shared.curve import ClientKeys

        return ClientKeys.load(*self._curve)

    def close(self) -> None:
        """End the sequence (the learner's summary is in :attr:`report`), say bye and stop a
        learner of its own. Idempotent; also run at the end of a ``with`` block, an exception
        in it included."""
        if self._closed:
            return
        self._closed = True
        graceful = True
        try:
            if self._run is not None:
                self._run.stop_clock()
                self._run.end_learning()
        except BaseException:
            graceful = False
            raise
        finally:
            if self._link is not None:
                self._link.close()
            if self._own_learner is not None:
                self._own_learner.close(graceful=graceful)

    def __enter__(self) -> Tracker:
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:  # the block's own error is the one to see
            try:
                self.close()
            except Exception as err:
                _log(f"closing after an error: {err}")
            return
        self.close()

    # ------------------------------------------------------------------ frames

    def update(self, dets: Any, frame: Any) -> np.ndarray:
        """Track one frame.

        Parameters
        ----------
        dets : ``(N, 4 | 5 | 6)`` ``x1, y1, x2, y2[, score[, class]]``: scores are
            probabilities, or a detector's raw scores, which the hybrid tracker calibrates from
            the first one outside ``[0, 1]`` on (:mod:`tracker_proc.trackers.scores`); without
            them every detection counts as confident
        frame : ``H x W x 3`` uint8, BGR (``rgb=True``: RGB)

        Returns
        -------
        ``(M, 8)`` float64 ``x1, y1, x2, y2, id, score, class, det_index``: the confirmed
        tracks matched in this frame (the hybrid tracker's: matched about as often as the
        others so far, ``report_match_share``), their boxes as known now (the hybrid tracker's
        motion model, after the match); ``score`` and ``class`` are their detection's (1 and 0 when
        ``dets`` had none), ``det_index`` its row in ``dets``.
        """
        if self._closed:
            raise RuntimeError("this Tracker is closed")
        det = _as_detections(dets)
        image = _as_image(frame, self.rgb)
        self.start()
        assert self._run is not None
        if isinstance(self._learner, Learner):
            self._learner.poll()
        elif self._own_learner is not None:
            self._own_learner.poll()
        step = self._run.step(self._run.report.frames + 1, image, detections_to_mot(det))
        online = step.tracks.online
        index = step.kept[online[:, 5].astype(np.int64)] if len(online) else np.zeros(0, int)
        out = np.zeros((len(online), len(TRACK_COLUMNS)))
        out[:, 0:4] = mot_to_xyxy(online[:, 0:4])
        out[:, 4] = online[:, 4]
        out[:, 5] = det[index, 4] if det.shape[1] > 4 else 1.0
        out[:, 6] = det[index, 5] if det.shape[1] > 5 else 0.0
        out[:, 7] = index
        return out

    def update_with_detections(self, detections: Any, frame: Any) -> Any:
        """:meth:`update` for a ``supervision.Detections`` (the ``supervision`` extra), as
        ``sv.ByteTrack.update_with_detections`` is called: the detections that joined a
        confirmed track, with its id in ``tracker_id`` (their own boxes, scores, classes and
        data kept)."""
        cols = [np.asarray(detections.xyxy, dtype=np.float64).reshape(-1, 4)]
        n = len(cols[0])
        conf, cls = detections.confidence, detections.class_id
        if conf is not None or cls is not None:
            cols.append(np.full((n, 1), -1.0) if conf is None
                        else np.asarray(conf, dtype=np.float64).reshape(n, 1))
        if cls is not None:
            cols.append(np.asarray(cls, dtype=np.float64).reshape(n, 1))
        tracks = self.update(np.hstack(cols), frame)
        index = tracks[:, 7].astype(np.int64)
        tracked = detections[index]
        tracked.tracker_id = tracks[:, 4].astype(np.int64)
        return tracked

    # ------------------------------------------------------------------ results

    @property
    def frames(self) -> int:
        return self._run.report.frames if self._run else 0

    @property
    def version(self) -> int:
        return self._run.describer.version if self._run else 0

    @property
    def steps(self) -> int:
        return self._run.steps if self._run else 0

    @property
    def fps(self) -> float:
        return self._run.fps if self._run else 0.0

    @property
    def report(self) -> dict:
        """What ``run.json`` holds for this sequence so far (swaps, stage times, the learner's
        summary once closed)."""
        from dataclasses import asdict

        return asdict(self._run.report) if self._run else {}

    def _rows(self) -> list:
        if self._run is None:
            return []
        if self._results is None or self._results[0] != self.frames:
            self._results = (self.frames, self._run.results())
        return self._results[1]

    def results(self) -> np.ndarray:
        """The end-of-sequence rows the command line writes to ``SEQ.txt`` (the hybrid
        tracker's smoothed over each whole track, and the frames a re-identified track coasted
        through), as an ``(R, 6)`` float64 array of ``frame, id, x1, y1, x2, y2`` sorted by
        frame, then id."""
        rows = np.array(sorted(self._rows()), dtype=np.float64).reshape(-1, 6)
        out = np.empty_like(rows)
        out[:, 0:2] = rows[:, 0:2]
        out[:, 2:6] = mot_to_xyxy(rows[:, 2:6])
        return out

    def save_results(self, path: str | os.PathLike) -> Path:
        """Write :meth:`results` as the command line writes ``SEQ.txt`` (MOT format,
        ``frame,id,x,y,w,h,1,-1,-1,-1``, 1-based boxes); returns the path."""
        from tracker_proc.motformat import write_results

        write_results(path, self._rows())
        return Path(path)

    def save_weights(self, path: str | os.PathLike) -> str:
        """Write the refined weights to ``path`` (``.npz``, with a digest sidecar
        ``.json``), loadable with ``weights=`` or ``--weights``: the learner's newest when it
        answers (asked for now), else those in use. Returns their digest."""
        from shared.weights import save_weights

        self.start()
        assert self._run is not None
        fetched = self._link.fetch_weights() if self._link and not self._closed else None
        if fetched is not None:
            state, version = fetched.tensors, fetched.version
        else:
            state, version = self._run.describer.state(), self.version
        return save_weights(path, self.model, state, version=version, stream=self.stream,
                            seq=self.name)


def _log(line: str) -> None:
    print(f"[delta] {line}", file=sys.stderr, flush=True)

