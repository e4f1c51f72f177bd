"""The method's constants, as the paper fixes them, in one place both processes read."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"


@dataclass(frozen=True)
class TrackerConfig:
    """Association rules of the DELTA tracker (no motion model)."""

    max_cost: float = 0.59  # cosine distance above which a Hungarian match is discarded
    max_misses: int = 1  # a track may miss one frame; the second consecutive miss ends it
    min_length: int = 12  # tracks with fewer patches are erased from the output


@dataclass(frozen=True)
class LearnerConfig:
    """Self-labelling and optimisation settings of the DELTA learner."""

    buffer_length: int = 19  # L: patches a selective buffer holds
    batch_size: int = 20  # triplets per Adam step
    margin: float = 0.3
    lr: float = 3.28e-5
    easy_positives: bool = False  # ablation: anchor one frame back instead of the oldest patch
    random_negatives: bool = False  # ablation: any other detection of the frame, not the nearest
    seed: int = 0


@dataclass(frozen=True)
class HybridConfig:
    """Association rules of the hybrid tracker (:mod:`tracker_proc.trackers.hybrid`): the DELTA
    descriptor with a constant-velocity motion model. Each default is a published tracker's or
    follows from a principle; README.md lists them with their reasons. Every field is also a
    ``--hybrid-*`` flag of the tracker and of ``launch.py``."""

    high_score: float = field(default=0.5, metadata={
        "help": "detections scoring this or more are confident (ByteTrack's default); -1 "
                "counts as unknown and confident; raw scores (a det file with any other "
                "outside [0, 1]) are calibrated into probabilities from the tracker's own "
                "tracks"})
    low_score: float = field(default=0.1, metadata={
        "help": "weak detections, [low, high), may only continue a track, by overlap"})
    new_track_score: float = field(default=0.6, metadata={
        "help": "score a detection needs to start a track (ByteTrack: high + 0.1)"})
    min_hits: int = field(default=3, metadata={
        "help": "consecutive matches that confirm a tentative track (SORT, DeepSORT)"})
    max_lost_s: float = field(default=2.0, metadata={
        "help": "seconds a confirmed track coasts on its motion model, open to "
                "re-identification, before it ends"})
    memory: int = field(default=8, metadata={
        "help": "patches a track's appearance template averages (all re-described at every "
                "weight swap)"})
    appearance_weight: float = field(default=0.5, metadata={
        "help": "share of appearance in the cost of confirmed tracks, overlap the rest"})
    min_iou: float = field(default=0.3, metadata={
        "help": "IoU an overlap-only match needs (the second stage: tracks followed until "
                "the previous frame, with the detections left, weak ones included)"})
    vouch_iou: float = field(default=0.5, metadata={
        "help": "with --no-hybrid-vouch-unambiguous: matches overlapping their prediction "
                "this much calibrate the appearance gate and carry a learner's label on"})
    vouch_unambiguous: bool = field(default=True, metadata={
        "help": "motion vouches for a match that overlaps its prediction by --hybrid-min-iou "
                "with no rival track or detection at that overlap: such matches calibrate "
                "the appearance gate and carry a learner's label on; off: a fixed overlap, "
                "--hybrid-vouch-iou, which a slow camera or a wobbling detector may not reach"})
    reid_mutual: bool = field(default=False, metadata={
        "help": "a confirmed track's pair that overlap does not back (the track coasting, or an "
                "IoU under --hybrid-min-iou with its prediction) is matched on appearance only "
                "when track and detection are each other's nearest among the pairs motion and "
                "the gate allow (the selective buffers' rule); off (the default: over the suite it "
                "traded identity swaps for fragmented tracks, README): any such pair under "
                "the appearance gate"})
    adaptive_gate: bool = field(default=True, metadata={
        "help": "gate appearance relative to recent true-match costs; off: the constant "
                "--hybrid-gate-prior"})
    gate_k: float = field(default=3.0, metadata={
        "help": "appearance gate: median + k robust deviations of recent vouched costs"})
    gate_window: int = field(default=100, metadata={
        "help": "recent vouched costs the gate is computed from"})
    gate_prior: float = field(default=0.59, metadata={
        "help": "the gate until 20 costs are known (the paper's constant)"})
    std_position: float = field(default=1.0 / 20, metadata={
        "help": "Kalman position noise, a fraction of the box size (DeepSORT)"})
    std_velocity: float = field(default=1.0 / 160, metadata={
        "help": "Kalman velocity noise per reference frame, a fraction of the box size "
                "(DeepSORT)"})
    reference_fps: float = field(default=30.0, metadata={
        "help": "frame rate the noise is given for; slower sequences get proportionally more "
                "process noise per frame"})
    smooth: bool = field(default=True, metadata={
        "help": "report boxes smoothed over the whole track (Rauch-Tung-Striebel, at the end "
                "of the sequence), which uses later detections too"})
    fit_noise: bool = field(default=True, metadata={
        "help": "with --hybrid-smooth: first fit the filter's process and measurement noise to "
                "the sequence's tracks (maximum likelihood of their detections), so that the "
                "smoothing follows this detector and camera; off: the association's noise"})
    filtered_boxes: bool = field(default=True, metadata={
        "help": "without --hybrid-smooth: report the Kalman filter's box, not the detection"})
    interpolate: bool = field(default=True, metadata={
        "help": "report the frames a re-identified track coasted through (smoothed, else "
                "linear), in the results file only: never used to associate"})
    report_min_s: float = field(default=1.0, metadata={
        "help": "seconds of matches a track needs to be in the end-of-sequence results (the "
                "paper erases tracks of under 12 patches); the online rows report a confirmed "
                "track as it goes (--hybrid-report-match-share applies); 0: every confirmed "
                "track"})
    report_match_share: float = field(default=0.5, metadata={
        "help": "a track is reported (online rows and results) only when matched in at least "
                "this share of the frames from its first match to its last, against the "
                "sequence's median track of --hybrid-report-min-s matches: an object is "
                "detected about as often as the others, a background box that fires now and "
                "then is not; 0: off"})
    swap_spread: int = field(default=8, metadata={
        "help": "frames a weight swap is spread over: the tracker's memory is re-described "
                "under the new weights in the background and they are put in use this many "
                "frames after they came (async: then, or as soon after as that is done), so "
                "no frame waits on it, and what the tracker forgets meanwhile is never "
                "re-described; 0: at once, before the frame they came at"})
    share_descriptors: bool = field(default=False, metadata={
        "help": "send the learner the descriptors the tracker computed with each frame, so "
                "that it builds its selective buffers from them (weights --lag frames older) "
                "instead of describing every frame again"})
    buffer_s: float = field(default=19 / 7, metadata={
        "help": "seconds of a track the learner's buffers span, the paper's 19 patches at "
                "PETS09's 7 frames/s: below that rate a stream asks for buffers of fewer "
                "patches, so that a positive lies as far in time from its anchor and tracks "
                "shorter than 19 frames still give triplets; never more than the learner's 19 "
                "(more would only take memory); 0: 19 at every rate"})
    label_tracks: bool = field(default=True, metadata={
        "help": "tell the learner which confirmed track each patch belongs to, so that it "
                "self-labels triplets across the gaps that break its own buffers; a track's "
                "label lasts while motion vouches for its matches (--hybrid-vouch-unambiguous), "
                "and a re-identification starts a new one (off: the "
                "learner's own selective buffers only, as the paper's learner)"})

    def __post_init__(self) -> None:
        """Refuse values the rules cannot work with, naming the flag (``ValueError``)."""
        at_least = {"min_hits": 1, "memory": 1, "gate_window": 1, "max_lost_s": 0, "gate_k": 0,
                    "swap_spread": 0, "report_min_s": 0, "buffer_s": 0}
        above_zero = ("gate_prior", "std_position", "std_velocity", "reference_fps")
        fractions = ("appearance_weight", "min_iou", "vouch_iou", "report_match_share")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            flag = "--hybrid-" + f.name.replace("_", "-")
            if not math.isfinite(value):
                raise ValueError(f"{flag} must be a finite number, got {value}")
            if f.name in at_least and value < at_least[f.name]:
                raise ValueError(f"{flag} must be >= {at_least[f.name]}, got {value:g}")
            if f.name in above_zero and value <= 0:
                raise ValueError(f"{flag} must be > 0, got {value:g}")
            if f.name in fractions and not 0 <= value <= 1:
                raise ValueError(f"{flag} must lie in [0, 1], got {value:g}")

    def learner_buffer(self, frame_rate: float) -> int:
        """Patches a stream at ``frame_rate`` asks the learner's buffers to hold, so that they
        span ``buffer_s`` (at least 2: an anchor and a positive); 0, the learner's own length
        (:class:`LearnerConfig`), where that is no longer (``seq_start``'s ``buffer_length``)."""
        if not self.buffer_s:
            return 0
        n = max(2, round(self.buffer_s * frame_rate))
        return n if n < LearnerConfig.buffer_length else 0
