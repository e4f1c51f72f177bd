"""The hybrid tracker: the DELTA descriptor combined with motion, for occlusions and re-ids.

Per frame, after every track's Kalman prediction:

1. *Confirmed* tracks (followed or lost) and confident detections: a cost that mixes
   appearance (template against descriptor, under an :class:`AdaptiveGate`) and overlap with
   the predicted box, pairs beyond the motion gate (Mahalanobis) excluded; Hungarian. With
   ``reid_mutual``, a pair that appearance alone would link (the track coasting, or little
   overlap) is matched only when the two are each other's nearest.
2. Confirmed tracks followed until the previous frame, still unmatched, and the detections
   left, confident or not: overlap only (as ByteTrack's second stage; a weak or occluded
   detection is better placed by motion than by its patch).
3. *Tentative* tracks and the confident detections left: overlap and appearance, motion-gated
   as in stage 1.
4. Unmatched tentative tracks end; unmatched confirmed ones coast on their motion model for up
   to ``max_lost_s`` seconds, in which stage 1 can re-identify them. Confident detections left
   start tentative tracks, confirmed after ``min_hits`` matches in a row.

A score of ``-1`` (MOTChallenge's "no score") counts as unknown and confident, so detectors
without scores need no flag. Scores that are not probabilities (any other outside ``[0, 1]``:
a detections file is checked as a whole, else from the first such score on) are calibrated
into probabilities from the tracker's own decisions (:mod:`tracker_proc.trackers.scores`).

A track takes its id when it is confirmed (:mod:`tracker_proc.trackers`); the online rows are
the confirmed tracks matched in the frame, with the Kalman filter's box after the match
(``filtered_boxes``; else the detection's), that are matched often enough to be objects
(``report_match_share``, :func:`frequent_enough`); the results keep those tracks that also have
``report_min_s`` of matches.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from shared.config import HybridConfig
from shared.distance import cosine_distance_np, mutual_nearest_neighbours
from tracker_proc.boxes import box_iou
from tracker_proc.trackers import FrameTracks, Row, frame_tracks
from tracker_proc.trackers.appearance import AdaptiveGate, AppearanceMemory
from tracker_proc.trackers.association import min_cost_matching
from tracker_proc.trackers.kalman import (
    CHI2_95_4DOF,
    ConstantVelocity,
    cxcywh_to_xywh,
    filter_track,
    track_rows,
    xywh_to_cxcywh,
)
from tracker_proc.trackers.noise_fit import fit_noise
from tracker_proc.trackers.scores import EVIDENCE_S, ScoreCalibration, scores_are_raw

TENTATIVE, CONFIRMED = "tentative", "confirmed"
_INFEASIBLE = 1e6


class _Pairs(NamedTuple):
    """``(tracks, detections)`` matrices of one frame: appearance cost, IoU with the predicted
    box, squared Mahalanobis distance."""

    app: np.ndarray
    iou: np.ndarray
    motion: np.ndarray


@dataclass
class HybridTrack:
    """One object hypothesis with a motion state and an appearance memory.

    Attributes
    ----------
    track_id : int
        Its id once confirmed, unique within a sequence; 0 before.
    mean, cov : (8,), (8, 8)
        Kalman state on ``cx, cy, w, h`` and their velocities.
    memory : AppearanceMemory
    state : str
        ``"tentative"`` until ``min_hits`` consecutive matches, then ``"confirmed"``.
    confirmed_at : int
        The frame whose match confirmed it (0: not yet).
    hits : int
        Matches so far.
    misses : int
        Frames since the last match (0: matched this frame).
    frames, boxes : list
        Frames the track was matched in and the detected ``x, y, w, h`` box there (what the
        results are computed from when the sequence ends).
    unlabelled : list
        Raw scores of its detections not labelled yet: objects once it has enough matches,
        not if it ends first (raw scores only; :mod:`~tracker_proc.trackers.scores`).
    learner_label : int
        The identity its patches are labelled with for the learner (``label_tracks``): one
        per stretch of matches that motion vouched for (0: none yet).
    """

    mean: np.ndarray
    cov: np.ndarray
    memory: AppearanceMemory
    track_id: int = 0
    state: str = TENTATIVE
    confirmed_at: int = 0
    hits: int = 0
    misses: int = 0
    frames: list[int] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    unlabelled: list[float] = field(default_factory=list)
    learner_label: int = 0

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def predicted_box(self) -> np.ndarray:
        """The motion model's ``x, y, w, h`` box for the current frame."""
        return cxcywh_to_xywh(self.mean[:4])[0]


def split_by_score(scores: np.ndarray, high: float, low: float,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of confident (score >= ``high``, or unknown) and weak (``low <= s < high``)
    detections; scores outside ``[0, 1]`` are unknown. Detections below ``low`` are neither."""
    s = np.asarray(scores, dtype=np.float64)
    known = (s >= 0) & (s <= 1)
    confident = ~known | (s >= high)
    weak = known & (s >= low) & (s < high)
    return np.flatnonzero(confident), np.flatnonzero(weak)


def vouched_matches(matches: list[tuple[int, int]], iou: np.ndarray, threshold: float, *,
                    unambiguous: bool = False) -> list[tuple[int, int]]:
    """The ``(track, detection)`` matches that motion vouches for.

    ``iou`` is every live track's predicted box against every detection. A match is vouched
    for when its overlap is ``threshold`` or more; with ``unambiguous`` also only when no other
    track's prediction overlaps its detection, and no other detection its track's prediction,
    by ``threshold``: overlap alone would have made the pair, with no rival either way. That
    asks for no overlap a slow camera or a wobbling detector may not reach (at a quarter of
    PETS09's frame rate 46% of the true matches in consecutive frames overlap their prediction
    by less than 0.5), and it leaves out the pairs of a crowd, which overlap alone does not tell
    apart.
    """
    over = iou >= threshold
    return [(t, d) for t, d in matches if over[t, d] and not (
        unambiguous and (over[t].sum() > 1 or over[:, d].sum() > 1))]


def match_rate(frames: list[int]) -> float:
    """The share of the frames from a track's first match to its last that it was matched in
    (``frames``: those of its matches, ascending)."""
    return len(frames) / (frames[-1] - frames[0] + 1)


def frequent_enough(rates: ArrayLike, typical: ArrayLike, share: float) -> np.ndarray:
    """Which tracks of match rates ``rates`` (:func:`match_rate`) are matched at least
    ``share`` times as often as the median of ``typical`` (the sequence's tracks with evidence
    enough to be reported); all of them when ``typical`` is empty or ``share`` is 0.

    An object in view is detected about as often as the others are, whatever the detector's
    recall (40% of the detections dropped at random lowers every track's rate alike), while a
    background box that fires now and then in one place keeps a confirmed track alive on a
    fraction of its frames, coasting in between. Relative to the median, not a fixed rate, so
    that the rule follows the detector; the median holds while such tracks are the minority.
    """
    rates, typical = np.asarray(rates, dtype=np.float64), np.asarray(typical, dtype=np.float64)
    if not share or not typical.size:
        return np.ones(len(rates), dtype=bool)
    return rates >= share * float(np.median(typical))


def combined_cost(appearance: np.ndarray, iou: np.ndarray, gate: float, weight: float,
                  ) -> np.ndarray:
    """Appearance and overlap in one cost, each scaled to ``[0, 1]`` at its gate.

    ``weight * appearance / gate + (1 - weight) * (1 - iou)``; pairs whose appearance is beyond
    ``gate`` are infeasible. A lost track has little or no overlap with anything, so it is
    matched on appearance alone, at a cost no better than ``1 - weight``.
    """
    cost = weight * appearance / gate + (1 - weight) * (1 - iou)
    return np.where(appearance > gate, _INFEASIBLE, cost)


class HybridTracker:
    """Appearance plus motion association (module doc); an
    :class:`~tracker_proc.trackers.OnlineTracker`.

    Parameters
    ----------
    config : HybridConfig
    frame_rate : float
        Of the sequence; converts the seconds of ``max_lost_s`` into frames.
    raw_scores : bool or None
        Whether the detector's scores are raw values to calibrate (True) or probabilities
        (False); None: probabilities until a score other than -1 falls outside ``[0, 1]``.
    """

    def __init__(self, config: HybridConfig | None = None, frame_rate: float = 30.0,
                 raw_scores: bool | None = None) -> None:
        self.config = c = config or HybridConfig()
        self.motion = ConstantVelocity(c.std_position, c.std_velocity,
                                       c.reference_fps / frame_rate)
        self.gate = AdaptiveGate(k=c.gate_k, window=c.gate_window, prior=c.gate_prior)
        self.max_lost = max(1, round(c.max_lost_s * frame_rate))
        self.swap_spread = c.swap_spread
        self.live: list[HybridTrack] = []
        self.ended: list[HybridTrack] = []
        # The model the last results() smoothed with (None: not smoothed).
        self.report_motion: ConstantVelocity | None = None
        self._next_id = 1
        self._keys = itertools.count(1)  # of remembered patches (kept)
        self._learner_labels = itertools.count(1)
        self._done = 0  # the last frame update() finished: an interrupted one is not reported
        self.raw_scores = raw_scores
        self.calibration = ScoreCalibration()
        self.evidence_hits = max(c.min_hits, round(EVIDENCE_S * frame_rate))
        self.report_min_hits = max(1, round(c.report_min_s * frame_rate))
        # Match rates of the ended tracks with report_min_hits matches (final: kept, not
        # recomputed every frame).
        self._ended_rates: list[float] = []

    # -- one frame ---------------------------------------------------------------------------

    def update(self, frame: int, boxes: np.ndarray, descriptors: np.ndarray,
               patches: np.ndarray, scores: np.ndarray | None = None) -> FrameTracks:
        """Associate one frame.

        ``descriptors`` are unit rows, as :mod:`shared.models` returns them. Frames are numbered
        one after the other: :meth:`results` runs the motion model one step per number. The
        labels (``label_tracks``) name the confirmed track a detection entered the memory of
        (not a weak one), else 0: one label per stretch of the track that motion vouched for
        (:meth:`_learner_label`)."""
        c = self.config
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        n = len(boxes)
        raw = np.full(n, -1.0) if scores is None else np.asarray(scores, dtype=np.float64)
        if self.raw_scores is None and scores_are_raw(raw):
            self.raw_scores = True
        scores = self.calibration.probability(raw) if self.raw_scores else raw
        # Frames skipped since the last update (a paced source) are coasted through.
        elapsed = max(1, frame - self._done)
        self._predict(elapsed)
        pairs = self._pairs(boxes, descriptors)
        confident, weak = split_by_score(scores, c.high_score, c.low_score)
        weak_set = set(weak.tolist())
        confirmed = [i for i, t in enumerate(self.live) if t.state == CONFIRMED]
        tentative = [i for i, t in enumerate(self.live) if t.state == TENTATIVE]

        # 1. Confirmed tracks, confident detections: appearance and overlap, motion-gated.
        m1, unmatched, left = self._match(pairs, confirmed, confident.tolist(), appearance=True,
                                          mutual=c.reid_mutual)
        # 2. Tracks followed until last frame, by overlap only, with every detection left.
        recent = [t for t in unmatched if self.live[t].misses == 0]
        m2, _, rest = self._match(pairs, recent, sorted(left + weak.tolist()),
                                  appearance=False)
        left = [d for d in rest if d not in weak_set]
        # 3. Tentative tracks, confident detections left.
        m3, _, left = self._match(pairs, tentative, left, appearance=True)
        matches = m1 + m2 + m3
        costs = [pairs.app[t, d] for t, d in matches]

        # Matches that motion vouches for are true pairs whatever their appearance: they
        # calibrate the gate, and they carry a track's label for the learner on.
        vouched = (vouched_matches(matches, pairs.iou, c.min_iou, unambiguous=True)
                   if c.vouch_unambiguous else vouched_matches(matches, pairs.iou, c.vouch_iou))
        if c.adaptive_gate:
            # Their costs say what a true match costs under the current weights.
            self.gate.observe([pairs.app[t, d] for t, d in vouched
                               if self.live[t].hits >= c.min_hits])
        self._correct([self.live[t] for t, _ in matches], boxes[[d for _, d in matches]])
        joined = [(self.live[t], d) for t, d in matches]
        vouched_tracks = {id(self.live[t]) for t, _ in vouched}
        matched = {t for t, _ in matches}
        survivors: list[HybridTrack] = []
        for i, track in enumerate(self.live):
            if i not in matched:
                track.misses += elapsed
                if track.state == TENTATIVE or track.misses > self.max_lost:
                    self._end(track)
                    continue
            survivors.append(track)
        for d in left:
            if 0 <= scores[d] <= 1 and scores[d] < c.new_track_score:
                continue
            track = self._start(boxes[d])
            survivors.append(track)
            joined.append((track, d))
        ids, labels, shown = [0] * n, [0] * n, []
        for track, d in joined:
            # Weak detections place the box but do not enter the appearance memory.
            self._hit(track, frame, boxes[d], descriptors[d], patches[d],
                      remember=d not in weak_set)
            if self.raw_scores:
                self._label(track, raw[d])
            if track.state != CONFIRMED:
                continue
            ids[d] = track.track_id
            if d not in weak_set:
                labels[d] = self._learner_label(track, id(track) in vouched_tracks)
            shown.append((track, d))
        self.live = survivors
        self._done = frame
        if shown and c.report_match_share:
            # Every frame, the rule the results follow at the end, on the tracks so far.
            often = frequent_enough([match_rate(t.frames) for t, _ in shown],
                                    self._typical_rates(), c.report_match_share)
            shown = [s for s, keep in zip(shown, often, strict=True) if keep]
        online = [(cxcywh_to_xywh(t.mean[:4])[0] if c.filtered_boxes else boxes[d],
                   t.track_id, d) for t, d in shown]
        return frame_tracks(n, online, ids, costs, labels if c.label_tracks else None)

    def _typical_rates(self) -> np.ndarray:
        """Match rates of the confirmed tracks so far with ``report_min_hits`` matches: what
        :func:`frequent_enough` compares a track with."""
        live = [match_rate(t.frames) for t in self.live
                if t.state == CONFIRMED and t.hits >= self.report_min_hits]
        return np.asarray(self._ended_rates + live, dtype=np.float64)

    def _learner_label(self, track: HybridTrack, vouched: bool) -> int:
        """The learner's identity for a confirmed track's patch matched this frame.

        Patches of one label become the learner's positives, so a label claims only what two
        cues agree on: a match that motion vouches for (the evidence the adaptive gate also
        trusts: an overlap of ``min_iou`` with its prediction and no rival, or with
        ``vouch_unambiguous`` off one of ``vouch_iou``; :func:`vouched_matches`) continues the
        track's label, across missed frames too; any other (a re-identification after coasting,
        a jump) may be the tracker's own mistake and starts a new label, so that no triplet
        spans it.
        """
        if not vouched or track.learner_label == 0:
            track.learner_label = next(self._learner_labels)
        return track.learner_label

    def _label(self, track: HybridTrack, raw: float) -> None:
        """Self-label a raw score (:mod:`~tracker_proc.trackers.scores`): an object once its
        track has ``evidence_hits`` matches, with the scores it gathered before."""
        track.unlabelled.append(raw)
        if track.hits >= self.evidence_hits:
            for r in track.unlabelled:
                self.calibration.label(r, True)
            track.unlabelled.clear()

    def _end(self, track: HybridTrack) -> None:
        """Keep a confirmed track for the results only, without its patches (the tracker's
        memory would otherwise grow with every frame's patches); an unconfirmed one is never
        reported, so nothing of it is kept. The raw scores of a track that ended short of
        ``evidence_hits`` are labelled: not objects."""
        for r in track.unlabelled:
            self.calibration.label(r, False)
        track.unlabelled.clear()
        if track.state == CONFIRMED:
            track.memory.clear()
            self.ended.append(track)
            if track.hits >= self.report_min_hits:
                self._ended_rates.append(match_rate(track.frames))

    def _predict(self, steps: int) -> None:
        """Every live track's motion state ``steps`` frames on."""
        if not self.live:
            return
        mean, cov = np.stack([t.mean for t in self.live]), np.stack([t.cov for t in self.live])
        for _ in range(steps):
            mean, cov = self.motion.predict(mean, cov)
        for t, m, p in zip(self.live, mean, cov, strict=True):
            t.mean, t.cov = m, p

    def _pairs(self, boxes: np.ndarray, descriptors: np.ndarray) -> _Pairs:
        """Every live track against every detection, computed once per frame."""
        n, m = len(self.live), len(boxes)
        if not n or not m:
            empty = np.zeros((n, m))
            return _Pairs(empty, empty, empty)
        mean = np.stack([t.mean for t in self.live])
        templates = np.stack([t.memory.template for t in self.live])
        return _Pairs(
            app=cosine_distance_np(templates, descriptors),  # unit rows on both sides
            iou=box_iou(cxcywh_to_xywh(mean[:, :4]), boxes),
            motion=self.motion.gating_distance(mean, np.stack([t.cov for t in self.live]),
                                               xywh_to_cxcywh(boxes)))

    def _match(self, pairs: _Pairs, tracks: list[int], dets: list[int], *, appearance: bool,
               mutual: bool = False) -> tuple[list[tuple[int, int]], list[int], list[int]]:
        """Hungarian matching of ``tracks`` (indices into ``self.live``) with ``dets``; returns
        matches and what is left of both, as indices of the same kind. With ``mutual``, a pair
        that overlap does not back (:meth:`_unbacked`) is matched only when track and
        detection are each other's nearest in appearance among the block's feasible pairs
        (:func:`~shared.distance.mutual_nearest_neighbours`)."""
        if not tracks or not dets:
            return [], list(tracks), list(dets)
        block = np.ix_(tracks, dets)
        if appearance:
            app, iou = pairs.app[block], pairs.iou[block]
            cost = combined_cost(app, iou, self.gate.value, self.config.appearance_weight)
            cost[pairs.motion[block] > CHI2_95_4DOF] = _INFEASIBLE
            if mutual:
                # Appearance alone links these, and a wrong link swaps identities: without
                # learning, over the suite, a quarter of such links between pairs that were not
                # each other's nearest (over every track and detection) were wrong by the
                # ground truth, 3% of the others. Rivals are the pairs motion and the gate
                # leave feasible: a look-alike the motion model cannot reach raises no doubt.
                nearest = np.zeros(cost.shape, dtype=bool)
                for r, k in mutual_nearest_neighbours(np.where(cost < _INFEASIBLE, app, np.inf)):
                    nearest[r, k] = True
                cost[self._unbacked(tracks, iou) & ~nearest] = _INFEASIBLE
            limit = 1.0
        else:
            cost = 1 - pairs.iou[block]
            limit = 1 - self.config.min_iou
            # Gated before solving, so that a pair below it cannot take a track or a detection
            # from a pair above it.
            cost[cost > limit] = _INFEASIBLE
        found, un_t, un_d = min_cost_matching(cost, limit)
        return ([(tracks[r], dets[k]) for r, k in found], [tracks[r] for r in un_t],
                [dets[k] for k in un_d])

    def _unbacked(self, tracks: list[int], iou: np.ndarray) -> np.ndarray:
        """Which pairs overlap does not back, of ``tracks`` against detections whose IoU with
        their predictions is ``iou``: the track coasted through the last frame, or the IoU is
        under ``min_iou``."""
        coasting = np.array([self.live[t].misses > 0 for t in tracks])
        return coasting[:, None] | (iou < self.config.min_iou)

    def _start(self, box: np.ndarray) -> HybridTrack:
        mean, cov = self.motion.initiate(xywh_to_cxcywh(box))
        return HybridTrack(mean[0], cov[0], AppearanceMemory(self.config.memory))

    def _correct(self, tracks: list[HybridTrack], boxes: np.ndarray) -> None:
        """The motion state of every matched track corrected by its box, in one call."""
        if not tracks:
            return
        mean, cov = self.motion.update(np.stack([t.mean for t in tracks]),
                                       np.stack([t.cov for t in tracks]), xywh_to_cxcywh(boxes))
        for t, m, p in zip(tracks, mean, cov, strict=True):
            t.mean, t.cov = m, p

    def _hit(self, track: HybridTrack, frame: int, box: np.ndarray, descriptor: np.ndarray,
             patch: np.ndarray, *, remember: bool) -> None:
        """Count a match (its motion state corrected by :meth:`_correct`, a new track's set by
        :meth:`_start`): the patch remembered, the frame and box recorded, and a track confirmed
        by it given the next id."""
        if remember or not len(track.memory):
            track.memory.add(patch, descriptor, next(self._keys))
        track.hits += 1
        track.misses = 0
        track.frames.append(frame)
        track.boxes.append(np.asarray(box[:4], dtype=np.float64))
        if track.state == TENTATIVE and track.hits >= self.config.min_hits:
            track.state, track.confirmed_at = CONFIRMED, frame
            track.track_id, self._next_id = self._next_id, self._next_id + 1

    # -- weights, results --------------------------------------------------------------------

    def kept(self, lasting: int = 0) -> tuple[list[int], list[np.ndarray]]:
        """Every remembered patch of the live tracks, in track then memory order: a weight swap
        re-describes them all (every template averages them). An update remembers one patch
        a track at most, the oldest forgotten first: after ``lasting`` more, a track still
        remembers those of its patches that that many newer ones would not push out."""
        keys: list[int] = []
        patches: list[np.ndarray] = []
        for track in self.live:
            memory = track.memory
            first = max(0, len(memory) + lasting - memory.patches.maxlen)
            for i, (key, patch) in enumerate(zip(memory.keys, memory.patches, strict=True)):
                if i >= first:
                    keys.append(key)
                    patches.append(patch)
        return keys, patches

    def refresh(self, descriptors: Mapping[int, np.ndarray]) -> None:
        """The live tracks' remembered descriptors replaced by key, their templates with them."""
        for track in self.live:
            memory = track.memory
            if any(k in descriptors for k in memory.keys):
                old = memory.descriptors()
                memory.set_descriptors(np.stack([descriptors.get(k, old[i])
                                                 for i, k in enumerate(memory.keys)]))

    def tracks(self) -> list[HybridTrack]:
        """Every confirmed track so far, ended and live, in id order (each once, even when an
        update was stopped after ending a track and before the live list was replaced)."""
        return sorted({t.track_id: t for t in self.ended + self.live if t.track_id}.values(),
                      key=lambda t: t.track_id)

    @property
    def smoothing_noise(self) -> dict | None:
        """The factors on the noise's standard deviations the last :meth:`results` smoothed
        with (1 and 1: the association's noise), or None when they were not smoothed."""
        m = self.report_motion
        return None if m is None else {"process_scale": m.process_scale,
                                       "measurement_scale": m.measurement_scale}

    @property
    def score_calibration(self) -> dict | None:
        """How raw scores were calibrated (:meth:`ScoreCalibration.state`), or None when the
        scores were probabilities."""
        return self.calibration.state() if self.raw_scores else None

    def results(self, final: bool = True) -> list[Row]:
        """MOT result rows ``(frame, id, x, y, w, h)`` of the tracks that were confirmed.

        With ``smooth`` and ``fit_noise``, the smoother's noise is first fitted to these tracks'
        detections (:func:`tracker_proc.trackers.noise_fit.fit_noise`), once for the whole
        sequence; ``final=False`` skips the fit (seconds on a long run), for results wanted at
        once."""
        c = self.config
        reported = [(t.track_id, *self._matches(t)) for t in self.tracks()
                    if t.confirmed_at <= self._done]
        # A track needs its evidence to be reported: matches enough (report_min_s), as the
        # paper erases tracks of under 12 patches, and matched about as often as the others
        # (report_match_share).
        reported = [r for r in reported if len(r[1]) >= self.report_min_hits]
        if c.report_match_share and reported:
            rates = [match_rate(f) for _, f, _ in reported]
            often = frequent_enough(rates, rates, c.report_match_share)
            reported = [r for r, keep in zip(reported, often, strict=True) if keep]
        measured = [track_rows(f, xywh_to_cxcywh(b)) for _, f, b in reported]
        model = self.motion
        if final and c.smooth and c.fit_noise and reported:
            model = fit_noise(model, measured)
        self.report_motion = model if c.smooth else None
        rows = []
        for (track_id, frames, boxes), track in zip(reported, measured, strict=True):
            for f, b in zip(*self._track_boxes(model, frames, boxes, track), strict=True):
                rows.append((f, track_id, *map(float, b)))
        return rows

    def _matches(self, track: HybridTrack) -> tuple[list[int], np.ndarray]:
        """The frames and ``x, y, w, h`` boxes of the matches of the frames update() finished
        (one it was stopped in is not reported)."""
        n = bisect.bisect_right(track.frames, self._done)
        return track.frames[:n], np.array(track.boxes[:n]).reshape(-1, 4)

    def _track_boxes(self, model: ConstantVelocity, frames: list[int], boxes: np.ndarray,
                     measured: np.ndarray) -> tuple[list[int], np.ndarray]:
        """The frames and boxes a track reports: its matches, and with ``interpolate`` the
        frames it coasted through between two matches. ``boxes`` are the matches' ``x, y, w,
        h``, ``measured`` the same as :func:`tracker_proc.trackers.kalman.track_rows`."""
        c = self.config
        if not (c.smooth or c.filtered_boxes):
            return interpolate_gaps(frames, boxes, self.max_lost) if c.interpolate else (
                frames, boxes)
        states = filter_track(model, measured)
        if c.smooth:
            # The frames from the first match to the last (trailing coasting frames dropped).
            means, _ = model.smooth(*states)
            keep = np.arange(len(measured)) if c.interpolate else np.asarray(frames) - frames[0]
            return (frames[0] + keep).tolist(), cxcywh_to_xywh(means[keep, :4])
        # Without smoothing: the filter's box after each match, gaps filled linearly.
        filtered = cxcywh_to_xywh(states[2][np.asarray(frames) - frames[0], :4])
        return interpolate_gaps(frames, filtered, self.max_lost) if c.interpolate else (
            frames, filtered)


def interpolate_gaps(frames: list[int], boxes: list[np.ndarray], max_gap: int,
                     ) -> tuple[list[int], list[np.ndarray]]:
    """Fill each gap of at most ``max_gap`` frames between two matches linearly."""
    out_f, out_b = [], []
    for i, (f, b) in enumerate(zip(frames, boxes, strict=True)):
        if i:
            gap = f - frames[i - 1]
            if 1 < gap <= max_gap + 1:
                for k in range(1, gap):
                    w = k / gap
                    out_f.append(frames[i - 1] + k)
                    out_b.append((1 - w) * boxes[i - 1] + w * b)
        out_f.append(f)
        out_b.append(b)
    return out_f, out_b
