"""The hybrid tracker's rules: scores, the combined cost, confirmation, coasting and
re-identification, the appearance memory and its re-description, the adaptive gate."""

from __future__ import annotations

import numpy as np
import pytest

from shared.config import HybridConfig, TrackerConfig
from shared.distance import mutual_nearest_neighbours
from tracker_proc.trackers import FrameTracks, learner_buffer, redescribe
from tracker_proc.trackers.appearance import AdaptiveGate, AppearanceMemory
from tracker_proc.trackers.hybrid import (
    CONFIRMED,
    TENTATIVE,
    HybridTracker,
    combined_cost,
    frequent_enough,
    interpolate_gaps,
    match_rate,
    split_by_score,
    vouched_matches,
)

DIM = 16


def _desc(k: int) -> np.ndarray:
    """A unit descriptor, orthogonal for different ``k``."""
    d = np.zeros(DIM, dtype=np.float32)
    d[k] = 1
    return d


def _update(tracker: HybridTracker, frame: int, objects: list[tuple[int, float, float]],
            scores: list[float] | None = None) -> FrameTracks:
    """``objects``: (appearance k, x, y) of 20 x 40 boxes."""
    boxes = np.array([[x, y, 20.0, 40.0] for _, x, y in objects]).reshape(-1, 4)
    desc = np.stack([_desc(k) for k, _, _ in objects]) if objects else np.zeros((0, DIM))
    patches = np.zeros((len(objects), 2, 2, 3), np.uint8)
    return tracker.update(frame, boxes, desc, patches,
                          None if scores is None else np.array(scores))


def _frame(tracker: HybridTracker, frame: int, objects: list[tuple[int, float, float]],
           scores: list[float] | None = None) -> list[int]:
    """The id each detection was given (0: none, or a track not confirmed yet)."""
    return _update(tracker, frame, objects, scores).ids.tolist()


def test_scores_split_confident_weak_and_ignored():
    conf, weak = split_by_score(np.array([-1.0, 0.9, 0.3, 0.05, 0.5, 7.0]), 0.5, 0.1)
    assert conf.tolist() == [0, 1, 4, 5]  # -1 and 7 are not scores in [0, 1]: unknown
    assert weak.tolist() == [2]


def test_combined_cost_scales_each_term_at_its_gate():
    app = np.array([[0.2, 0.5]])
    iou = np.array([[0.8, 0.0]])
    cost = combined_cost(app, iou, gate=0.4, weight=0.5)
    assert cost[0, 0] == pytest.approx(0.5 * 0.2 / 0.4 + 0.5 * 0.2)
    assert cost[0, 1] > 1e5  # beyond the appearance gate: infeasible
    assert combined_cost(np.array([[0.4]]), np.array([[0.0]]), 0.4, 0.5)[0, 0] == 1.0


def test_tracks_are_confirmed_after_min_hits_and_only_confirmed_ones_are_reported():
    tr = HybridTracker(HybridConfig(report_min_s=0, min_hits=3), frame_rate=10)
    for f in range(1, 3):
        _frame(tr, f, [(0, 100 + 2 * f, 50)])
    assert tr.live[0].state == TENTATIVE
    assert tr.results() == []
    _frame(tr, 3, [(0, 106, 50)])
    assert tr.live[0].state == CONFIRMED
    assert [r[0] for r in tr.results()] == [1, 2, 3]  # its tentative frames count too


def test_the_results_keep_the_tracks_matched_for_report_min_s():
    """Seconds of matches, at the sequence's frame rate: a track confirmed but matched for less
    is in the online rows, not in the end-of-sequence results."""
    for report_min_s, reported in ((1.0, [1]), (0.5, [1, 2]), (0.0, [1, 2])):
        tr = HybridTracker(HybridConfig(report_min_s=report_min_s), frame_rate=10)
        online = []
        for f in range(1, 13):  # object 0: 12 frames; object 1: frames 1-6, then gone
            objects = [(0, 100 + 2 * f, 50)] + ([(1, 300 + 2 * f, 50)] if f <= 6 else [])
            online += [i for i in _frame(tr, f, objects) if i]
        assert set(online) == {1, 2}
        assert sorted({r[1] for r in tr.results()}) == reported


def test_match_rates_are_compared_with_the_sequences_median_track():
    assert match_rate([3, 4, 5, 6]) == 1.0
    assert match_rate([1, 2, 3, 8, 13]) == pytest.approx(5 / 13)
    typical = np.array([1.0, 0.9, 0.2])  # median 0.9: half of it is 0.45
    assert frequent_enough(np.array([0.9, 0.45, 0.44, 0.2]), typical, 0.5).tolist() == [
        True, True, False, False]
    # A detector that misses 60% of its boxes lowers every rate alike: all are kept.
    assert frequent_enough(np.array([0.4, 0.35, 0.3]), np.array([0.4, 0.35, 0.3]), 0.5).all()
    assert frequent_enough(np.array([0.1]), np.array([]), 0.5).all()  # nothing to compare with
    assert frequent_enough(np.array([0.1]), typical, 0.0).all()  # the rule off


def _static_box_scene(tr: HybridTracker) -> list[int]:
    """Two people walking, detected in every frame of 40, and a background box at one place
    detected in frames 1-3 (confirmed) and then in every fifth frame, coasting in between;
    returns the ids in the online rows."""
    online = []
    for f in range(1, 41):
        objects = [(0, 100 + 2 * f, 50), (1, 100 + 2 * f, 300)]
        if f <= 3 or f % 5 == 3:
            objects.append((2, 500, 150))
        online += _update(tr, f, objects).online[:, 4].astype(int).tolist()
    return online


def test_a_track_matched_far_less_often_than_the_others_is_not_reported():
    """The background box's track is matched in 10 of its 38 frames (0.26), the people's in
    all of theirs: under half the median, so neither its online rows after its rate fell nor
    its results are reported; with the rule off (0) both are."""
    config = dict(report_min_s=0.5, max_lost_s=1.0)
    tr = HybridTracker(HybridConfig(**config), frame_rate=10)
    online = _static_box_scene(tr)
    box = next(t.track_id for t in tr.tracks() if t.boxes[0][0] == 500)
    assert match_rate(next(t for t in tr.tracks() if t.track_id == box).frames) == (
        pytest.approx(10 / 38))
    assert online.count(box) == 2  # frames 3 and 8: 3 of 3 frames matched, then 4 of 8
    assert box not in {r[1] for r in tr.results()}
    assert len({r[1] for r in tr.results()}) == 2
    off = HybridTracker(HybridConfig(**config, report_match_share=0), frame_rate=10)
    assert _static_box_scene(off).count(box) == 8  # every match from the confirming one
    assert box in {r[1] for r in off.results()}


def test_ids_count_confirmed_tracks_and_online_rows_are_the_filtered_boxes():
    """A track takes its id when it is confirmed: one that ended tentative takes none, so the
    next confirmed track is 2, not 3. The online rows are the confirmed tracks matched in the
    frame, with the Kalman filter's box after the match (the detection's without
    filtered_boxes)."""
    for filtered in (True, False):
        tr = HybridTracker(HybridConfig(min_hits=2, filtered_boxes=filtered), frame_rate=10)
        assert _frame(tr, 1, [(0, 100, 50), (1, 300, 50)]) == [0, 0]
        assert _frame(tr, 2, [(0, 102, 50)]) == [1]  # the other ended tentative
        out = _update(tr, 3, [(2, 500, 50), (0, 104, 51)])
        assert out.ids.tolist() == [0, 1] and out.online.shape == (1, 6)
        assert out.online[0, 4:].tolist() == [1, 1]  # id 1, detection 1
        box = out.online[0, :4]
        if filtered:
            assert box.tolist() == pytest.approx(tr.live[0].predicted_box.tolist())
            assert box.tolist() != [104, 51, 20, 40]
        else:
            assert box.tolist() == [104, 51, 20, 40]
        assert _frame(tr, 4, [(2, 502, 50), (0, 106, 50)]) == [2, 1]


def test_a_tentative_track_ends_at_its_first_miss():
    tr = HybridTracker(HybridConfig(report_min_s=0, min_hits=3), frame_rate=10)
    _frame(tr, 1, [(0, 100, 50)])
    _frame(tr, 2, [])
    assert tr.live == [] and tr.ended == []  # never reported, so nothing of it is kept


def test_an_ended_track_lets_go_of_its_patches():
    """A remembered patch is a view into its frame's patch array: an ended track that kept it
    would keep the whole array, and the tracker would grow with every frame."""
    tr = HybridTracker(HybridConfig(report_min_s=0, min_hits=1, max_lost_s=0.1),
                       frame_rate=10)  # coasts 1 frame
    _frame(tr, 1, [(0, 100, 50), (1, 300, 50)])
    assert len(tr.live[0].memory) == 1
    _frame(tr, 2, [(0, 100, 50)])
    _frame(tr, 3, [(0, 100, 50)])
    assert [t.track_id for t in tr.ended] == [2]  # both confirmed by frame 1, in order
    assert len(tr.ended[0].memory) == 0 and tr.ended[0].memory.template.size == 0
    assert [r[:2] for r in tr.results() if r[1] == 2] == [(1, 2)]  # still reported


def test_confirmed_tracks_coast_max_lost_seconds_then_end():
    tr = HybridTracker(HybridConfig(max_lost_s=0.5), frame_rate=10)  # 5 frames
    for f in range(1, 5):
        _frame(tr, f, [(0, 100, 50)])
    for f in range(5, 10):
        _frame(tr, f, [])
        assert len(tr.live) == 1 and tr.live[0].misses == f - 4
    _frame(tr, 10, [])
    assert tr.live == []


def test_an_occluded_track_coasts_on_its_velocity_and_is_reidentified():
    tr = HybridTracker(HybridConfig(report_min_s=0, max_lost_s=1.0), frame_rate=10)
    ids = [_frame(tr, f, [(0, 10 + 5 * f, 50), (1, 300, 50)]) for f in range(1, 9)]
    assert ids[2] == [1, 2]  # confirmed at their third match
    for f in range(9, 15):  # object 0 hidden for 6 frames, still walking
        ids.append(_frame(tr, f, [(1, 300, 50)]))
        coasting = next(t for t in tr.live if t.track_id == 1)
        # Its prediction walks on (last seen at x = 50): it coasts, it does not stand still.
        assert 50 + 2 * (f - 8) < coasting.predicted_box[0] < 10 + 5 * f + 3
    ids.append(_frame(tr, 15, [(0, 10 + 5 * 15, 50), (1, 300, 50)]))
    assert ids[-1] == [1, 2]  # same identities after the occlusion
    rows = [r for r in tr.results() if r[1] == 1]
    assert [r[0] for r in rows] == list(range(1, 16))  # the gap is filled in the results
    for f, _, x, *_ in rows[2:]:  # smoothed boxes follow the walk, through the gap too
        assert x == pytest.approx(10 + 5 * f, abs=1.0)


def test_mutual_nearest_pairs_are_the_lowest_of_their_row_and_column():
    app = np.array([[0.1, 0.3, 0.5],
                    [0.2, 0.4, 0.15],
                    [0.9, 0.9, 0.9]])
    assert mutual_nearest_neighbours(app) == [(0, 0), (1, 2)]
    assert mutual_nearest_neighbours(np.zeros((0, 3))) == []


@pytest.mark.parametrize("mutual", [True, False])
def test_a_coasting_track_is_reidentified_only_by_its_mutual_nearest(mutual):
    """Track 1 (appearance e0) is missed for a frame; then a detection in its place looks more
    like track 2 (0.2 from it, 0.4 from track 1), which stands next to it (within its motion
    gate) and whose own detection is there as well. Only appearance could link it to the
    coasting track 1, and appearance says it is nearer 2."""
    tr = HybridTracker(HybridConfig(reid_mutual=mutual), frame_rate=10)
    for f in range(1, 6):
        assert _frame(tr, f, [(0, 100, 50), (1, 104, 50)]) in ([0, 0], [1, 2])
    _frame(tr, 6, [(1, 104, 50)])
    boxes = np.array([[100.0, 50, 20, 40], [104, 50, 20, 40]])
    near_2 = np.zeros(DIM, dtype=np.float32)
    near_2[:2] = 0.6, 0.8  # cosine distance 0.4 to e0, 0.2 to e1
    desc = np.stack([near_2, _desc(1)])
    ids = tr.update(7, boxes, desc, np.zeros((2, 2, 2, 3), np.uint8)).ids.tolist()
    assert ids == ([0, 2] if mutual else [1, 2])
    if mutual:  # still coasting, open to a detection that is its own nearest
        assert next(t for t in tr.live if t.track_id == 1).misses == 2
        assert _frame(tr, 8, [(0, 100, 50), (1, 104, 50)]) == [1, 2]


def test_a_look_alike_out_of_motion_reach_is_no_rival():
    """As above, but track 2 stands far off, where its motion model cannot reach the detection:
    the coasting track 1 is the detection's nearest feasible track, and takes it."""
    tr = HybridTracker(HybridConfig(reid_mutual=True), frame_rate=10)
    for f in range(1, 6):
        _frame(tr, f, [(0, 100, 50), (1, 300, 50)])
    _frame(tr, 6, [(1, 300, 50)])
    near_2 = np.zeros(DIM, dtype=np.float32)
    near_2[:2] = 0.6, 0.8
    ids = tr.update(7, np.array([[100.0, 50, 20, 40], [300, 50, 20, 40]]),
                    np.stack([near_2, _desc(1)]), np.zeros((2, 2, 2, 3), np.uint8)).ids
    assert ids.tolist() == [1, 2]


def test_fitted_noise_smooths_a_jittered_walk_closer_to_the_truth():
    # A walk at 3 px a frame, detected with 2 px of wobble: far steadier than DeepSORT's noise
    # at 10 frames/s allows, so its smoother follows the wobble and the fitted one averages it.
    rng = np.random.default_rng(0)
    jitter = rng.normal(0, 2.0, (80, 2))
    errors = {}
    for fit in (False, True):
        tr = HybridTracker(HybridConfig(fit_noise=fit), frame_rate=10)
        for f in range(80):
            _frame(tr, f + 1, [(0, 10 + 3 * f + jitter[f, 0], 50 + jitter[f, 1])])
        rows = np.array(tr.results())
        assert rows[:, 0].tolist() == list(range(1, 81))
        truth = np.column_stack([10 + 3 * np.arange(80), np.full(80, 50)])
        errors[fit] = np.abs(rows[:, 2:4] - truth).mean()
        noise = tr.smoothing_noise
        if fit:
            assert noise["process_scale"] < 0.5 < 1.0 < noise["measurement_scale"]
        else:
            assert noise == {"process_scale": 1.0, "measurement_scale": 1.0}
    assert errors[True] < 0.6 * errors[False]


@pytest.mark.parametrize("smooth", [True, False])
def test_without_interpolation_only_matched_frames_are_reported(smooth):
    tr = HybridTracker(HybridConfig(report_min_s=0, interpolate=False, smooth=smooth),
                       frame_rate=10)
    for f in [1, 2, 3, 4, 7, 8]:
        _frame(tr, f, [(0, 100, 50)])
        if f == 4:
            _frame(tr, 5, [])
            _frame(tr, 6, [])
    _frame(tr, 9, [])  # a trailing miss is never reported
    assert [r[0] for r in tr.results()] == [1, 2, 3, 4, 7, 8]
    assert HybridTracker(HybridConfig(smooth=smooth, filtered_boxes=False)).results() == []


@pytest.mark.parametrize("smooth", [True, False])
def test_a_frame_whose_update_was_stopped_is_not_reported(smooth, monkeypatch):
    """Ctrl-C inside update() (its Hungarian, say): the partial results are those of the frames
    it finished, though the motion state has already moved on."""
    tr = HybridTracker(HybridConfig(report_min_s=0, smooth=smooth), frame_rate=30)
    for f in range(1, 6):
        _frame(tr, f, [(0, 100 + f, 50)])

    def stopped(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr("tracker_proc.trackers.hybrid.min_cost_matching", stopped)
    with pytest.raises(KeyboardInterrupt):
        _frame(tr, 6, [(0, 106, 50)])
    assert sorted({r[0] for r in tr.results()}) == [1, 2, 3, 4, 5]


def test_a_stopped_update_reports_no_track_twice_and_none_it_confirmed(monkeypatch):
    """Stopped after ending a track but before the live list is replaced, the track is in both
    lists: reported once. A track confirmed by the stopped frame's match is not reported."""
    tr = HybridTracker(HybridConfig(report_min_s=0, min_hits=3, max_lost_s=0.1),
                       frame_rate=10)  # coasts 1 frame
    for f in (1, 2):
        _frame(tr, f, [(0, 100, 50), (1, 300, 50)])
    _frame(tr, 3, [(0, 100, 50)])  # confirms track 1; the other, tentative, ends
    _frame(tr, 4, [(0, 100, 50), (1, 300, 50)])  # a new tentative track, T
    _frame(tr, 5, [(1, 300, 50)])  # track 1 misses once
    real_end = HybridTracker._end

    def end_then_stop(self, track):
        real_end(self, track)
        raise KeyboardInterrupt

    monkeypatch.setattr(HybridTracker, "_end", end_then_stop)
    with pytest.raises(KeyboardInterrupt):  # frame 6: track 1 ends, T would be confirmed
        _frame(tr, 6, [(1, 300, 50)])
    assert [t.track_id for t in tr.ended] == [1] and 1 in [t.track_id for t in tr.live]
    rows = tr.results()
    assert len(rows) == len(set((r[0], r[1]) for r in rows))  # no row twice
    assert {r[1] for r in rows} == {1}  # T was confirmed in the stopped frame only


def test_labels_name_confirmed_tracks_only_and_not_weak_detections():
    tr = HybridTracker(HybridConfig(min_hits=3, label_tracks=True), frame_rate=10)
    labels = [_update(tr, f, [(0, 100 + 2 * f, 50)]).labels for f in (1, 2, 3)]
    assert labels == [[0], [0], [1]]  # tentative, tentative, confirmed by this match
    out = _update(tr, 4, [(0, 108, 50), (1, 300, 50)], scores=[0.3, 0.9])
    assert out.labels == [0, 0] and out.ids.tolist() == [1, 0]  # weak; a new tentative track
    assert _update(tr, 5, [(0, 110, 50)]).labels == [1]
    # Without label_tracks the learner is told nothing.
    assert _update(HybridTracker(HybridConfig(label_tracks=False)), 1,
                   [(0, 100, 50)]).labels is None


def test_a_label_spans_what_motion_vouched_for_and_a_reidentification_starts_another():
    tr = HybridTracker(HybridConfig(min_hits=3, label_tracks=True, max_lost_s=1.0),
                       frame_rate=10)
    out = [_update(tr, f, [(0, 100, 50), (1, 300, 50)]) for f in range(1, 6)]
    assert out[-1].labels == [1, 2] and out[-1].ids.tolist() == [1, 2]
    for f in range(6, 9):  # object 0 missed for three frames
        assert _update(tr, f, [(1, 300, 50)]).labels == [2]
    # Back where its motion model expects it: the same label, across the missed frames.
    assert _update(tr, 9, [(0, 100, 50), (1, 300, 50)]).labels == [1, 2]
    for f in range(10, 13):
        _update(tr, f, [(1, 300, 50)])
    # Back 15 px off (IoU 0.14 with its prediction): re-identified by appearance, the same
    # track, but the learner is not told that the two stretches are one object.
    out = [_update(tr, f, [(0, 115, 50), (1, 300, 50)]) for f in (13, 14)]
    assert [o.ids.tolist() for o in out] == [[1, 2], [1, 2]]
    assert [o.labels for o in out] == [[3, 2], [3, 2]]


@pytest.mark.parametrize(("vouch_iou", "label"), [(0.4, 1), (0.5, 2)])
def test_a_label_goes_on_only_as_far_as_motion_vouches(vouch_iou, label):
    """Back 8 px off after two missed frames, IoU 0.43 with its prediction: the same label
    where that overlap vouches for the match, a new one where it does not."""
    tr = HybridTracker(HybridConfig(label_tracks=True, vouch_unambiguous=False,
                                    vouch_iou=vouch_iou), frame_rate=10)
    for f in range(1, 6):
        _update(tr, f, [(0, 100, 50)])
    for f in (6, 7):
        _update(tr, f, [])
    out = _update(tr, 8, [(0, 108, 50)])
    assert out.ids.tolist() == [1] and out.labels == [label]


def test_vouched_matches_by_overlap_or_by_overlap_without_a_rival():
    # Tracks 0, 1 against detections 0, 1: track 1's prediction overlaps both detections.
    iou = np.array([[0.45, 0.0], [0.35, 0.8]])
    matches = [(0, 0), (1, 1)]
    assert vouched_matches(matches, iou, 0.5) == [(1, 1)]
    assert vouched_matches(matches, iou, 0.3, unambiguous=True) == []
    assert vouched_matches(matches, iou, 0.4, unambiguous=True) == [(0, 0), (1, 1)]
    # A rival detection for the track's prediction breaks it too.
    iou = np.array([[0.45, 0.31]])
    assert vouched_matches([(0, 0)], iou, 0.3, unambiguous=True) == []
    assert vouched_matches([(0, 0)], iou, 0.3) == [(0, 0)]


def test_an_unambiguous_match_carries_a_label_a_fixed_overlap_would_break():
    """Back 8 px off after two missed frames (IoU 0.43, as above): an isolated object keeps
    its label; with a second object's track close enough to overlap it, the label breaks."""
    def run(others: list[tuple[int, float, float]], unambiguous: bool = True,
            ) -> tuple[list[int], list[float]]:
        tr = HybridTracker(HybridConfig(label_tracks=True, vouch_unambiguous=unambiguous),
                           frame_rate=10)
        for f in range(1, 6):
            _update(tr, f, [(0, 100, 50), *others])
        for f in (6, 7):
            _update(tr, f, others)
        return _update(tr, 8, [(0, 108, 50), *others]).labels, list(tr.gate.costs)

    assert run([])[0] == [1]
    assert run([(1, 116, 50)])[0][0] not in (0, 1)
    assert run([], unambiguous=False)[0] == [2]
    # The gate trusts the same matches as the labels: the flag's gate also saw frame 8's cost.
    with_flag, without = run([])[1], run([], unambiguous=False)[1]
    assert len(with_flag) == len(without) + 1 and with_flag[:-1] == without


def test_the_overlap_only_stage_gates_before_solving():
    """Weak detections X, Y (stage 2 only) against tracks A, B: IoU A-X 0.38, B-X 0.74, B-Y 0.36,
    A-Y 0. Solved with A-Y still feasible, B takes X and A-Y is discarded afterwards, so A and Y
    both go unmatched; gated first, A-X and B-Y both hold."""
    tr = HybridTracker(HybridConfig(), frame_rate=30)
    boxes = np.array([[100.0, 100, 40, 80], [124, 100, 40, 80]])
    desc, patches = np.stack([_desc(0), _desc(1)]), np.zeros((2, 2, 2, 3), np.uint8)
    for f in range(1, 6):
        tr.update(f, boxes, desc, patches, np.array([0.9, 0.9]))
    weak = np.array([[118.0, 100, 40, 80], [143, 100, 40, 80]])
    assert tr.update(6, weak, desc, patches, np.array([0.3, 0.3])).ids.tolist() == [1, 2]


def test_appearance_keeps_two_crossing_objects_apart():
    """Two objects swap places between frames; motion alone would swap their ids."""
    tr = HybridTracker(HybridConfig(appearance_weight=0.9), frame_rate=10)
    first = [_frame(tr, f, [(0, 100, 50), (1, 110, 50)]) for f in range(1, 6)][-1]
    swapped = _frame(tr, 6, [(1, 100, 50), (0, 110, 50)])
    assert swapped == first[::-1]


def test_weak_detections_only_continue_tracks():
    tr = HybridTracker(HybridConfig(), frame_rate=10)
    for f in range(1, 4):
        _frame(tr, f, [(0, 100, 50)], scores=[0.9])
    ids = _frame(tr, 4, [(0, 101, 50), (1, 300, 50)], scores=[0.3, 0.3])
    assert ids[0] == tr.live[0].track_id and ids[1] == 0
    assert len(tr.live[0].memory) == 3  # the weak patch was not remembered
    assert _frame(tr, 5, [(1, 300, 50)], scores=[0.55])[0] == 0  # below new_track_score


def test_redescribe_recomputes_every_remembered_descriptor():
    tr = HybridTracker(HybridConfig(memory=2), frame_rate=10)
    for f in range(1, 4):
        _frame(tr, f, [(0, 100, 50), (1, 300, 50)])
    calls = []

    def describe(patches):
        calls.append(len(patches))
        return np.tile(_desc(5), (len(patches), 1))

    redescribe(tr, describe)
    assert calls == [4]  # one batch: 2 tracks x 2 remembered patches
    for t in tr.live:
        np.testing.assert_allclose(t.memory.template, _desc(5))


def test_kept_patches_come_back_by_key():
    """What a weight swap makes stale, named by keys that grow with every patch kept; a
    refresh replaces by key and leaves the others as they were."""
    tr = HybridTracker(HybridConfig(memory=2), frame_rate=10)
    for f in range(1, 4):
        _frame(tr, f, [(0, 100, 50), (1, 300, 50)])
    keys, patches = tr.kept()
    assert len(keys) == len(patches) == 4 and len(set(keys)) == 4
    last = max(keys)
    _frame(tr, 4, [(0, 100, 50), (1, 300, 50)])
    new = [k for k in tr.kept()[0] if k not in keys]
    assert len(new) == 2 and min(new) > last
    tr.refresh({new[0]: _desc(7)})  # track 0's newest patch only
    mem = tr.live[0].memory
    np.testing.assert_allclose(mem.descriptors(), np.stack([_desc(0), _desc(7)]))
    np.testing.assert_allclose(tr.live[1].memory.descriptors(), np.stack([_desc(1)] * 2))


def test_memory_template_is_the_normalised_mean_of_the_last_patches():
    mem = AppearanceMemory(2)
    patch = np.zeros((2, 2, 3), np.uint8)
    mem.add(patch, 3 * _desc(0))
    np.testing.assert_allclose(mem.template, _desc(0))
    mem.add(patch, _desc(1))
    np.testing.assert_allclose(mem.template, (_desc(0) + _desc(1)) / np.sqrt(2), rtol=1e-6)
    mem.add(patch, _desc(1))  # the oldest is forgotten
    np.testing.assert_allclose(mem.template, _desc(1))
    with pytest.raises(ValueError):
        mem.set_descriptors(np.zeros((3, DIM)))
    with pytest.raises(ValueError):
        AppearanceMemory(0)


def test_adaptive_gate_follows_the_costs_of_true_matches():
    gate = AdaptiveGate(k=3.0, window=100, prior=0.59, min_samples=20)
    rng = np.random.default_rng(0)
    gate.observe(rng.normal(0.3, 0.02, 10))
    assert gate.value == 0.59  # too few costs yet: the prior
    gate.observe(rng.normal(0.3, 0.02, 90))
    assert gate.value == pytest.approx(0.36, abs=0.015)  # about median + 3 sigma
    # The descriptor learns, true pairs now cost more: the gate moves with them.
    gate.observe(rng.normal(0.45, 0.02, 100))
    assert gate.value == pytest.approx(0.51, abs=0.015)
    gate.observe(np.full(100, 0.01))
    assert gate.value == gate.floor


def test_a_window_shorter_than_min_samples_still_leaves_the_prior():
    gate = AdaptiveGate(k=3.0, window=10, prior=0.59, min_samples=20)
    gate.observe(np.full(9, 0.3))
    assert gate.value == 0.59
    gate.observe([0.3])
    assert gate.value == pytest.approx(0.3)  # a full window: MAD 0, the median


@pytest.mark.parametrize("field,value,message", [
    ("memory", 0, "--hybrid-memory must be >= 1, got 0"),
    ("gate_prior", 0.0, "--hybrid-gate-prior must be > 0, got 0"),
    ("appearance_weight", 1.5, r"--hybrid-appearance-weight must lie in \[0, 1\], got 1.5"),
    ("max_lost_s", float("nan"), "--hybrid-max-lost-s must be a finite number, got nan"),
    ("buffer_s", -1.0, "--hybrid-buffer-s must be >= 0, got -1"),
])
def test_config_refuses_values_the_rules_cannot_work_with(field, value, message):
    with pytest.raises(ValueError, match=message):
        HybridConfig(**{field: value})


def test_the_learners_buffers_span_the_same_time_at_a_slower_rate():
    """The paper's 19 patches at 7 frames/s: fewer at a slower camera (never under 2), the
    learner's own (0) from 7 frames/s up, and always with buffer_s 0."""
    c = HybridConfig()
    assert [c.learner_buffer(fps) for fps in (0.1, 1.75, 3.5, 5, 7, 25)] == [2, 5, 10, 14, 0, 0]
    assert HybridConfig(buffer_s=0).learner_buffer(1.75) == 0
    # What a run asks: the hybrid default's when no config is given, the paper's never.
    assert learner_buffer(None, 1.75) == 5 and learner_buffer(TrackerConfig(), 1.75) == 0


def test_interpolate_gaps_fills_only_short_gaps():
    boxes = [np.array([0.0, 0, 10, 10]), np.array([30.0, 0, 10, 10]),
             np.array([100.0, 0, 10, 10])]
    frames, out = interpolate_gaps([1, 4, 20], boxes, max_gap=5)
    assert frames == [1, 2, 3, 4, 20]
    assert out[1][0] == pytest.approx(10) and out[2][0] == pytest.approx(20)


def test_every_parameter_is_a_flag_documented_in_the_readme():
    import dataclasses
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    readme = (root / "README.md").read_text()
    helptext = subprocess.run([sys.executable, str(root / "launch.py"), "--help"],
                              capture_output=True, text=True, check=True).stdout
    for f in dataclasses.fields(HybridConfig):
        flag = "--hybrid-" + f.name.replace("_", "-")
        assert flag in helptext, flag
        assert f"`{flag}" in readme, f"README.md does not list {flag}"


@pytest.mark.parametrize("entry", [["launch.py"], ["-m", "tracker_proc"]])
def test_a_bad_hybrid_flag_is_refused_before_anything_runs(entry, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, *entry, "--seq", str(tmp_path), "--tracker",
                           "hybrid", "--hybrid-gate-window", "0"], cwd=root,
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "--hybrid-gate-window must be >= 1, got 0" in proc.stderr
