import numpy as np
import pytest

from shared.config import TrackerConfig
from shared.distance import cosine_distance_np
from tracker_proc.trackers import redescribe
from tracker_proc.trackers.association import min_cost_matching
from tracker_proc.trackers.paper import PaperTracker


def unit(*rows):
    a = np.asarray(rows, dtype=np.float32)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def test_cosine_distance_values():
    a = unit([1, 0], [0, 1])
    b = unit([1, 0], [-1, 0], [1, 1])
    d = cosine_distance_np(a, b, normalize=True)
    np.testing.assert_allclose(d, [[0, 2, 1 - np.sqrt(0.5)], [1, 1, 1 - np.sqrt(0.5)]], atol=1e-6)
    assert cosine_distance_np(a, np.zeros((0, 2)), normalize=True).shape == (2, 0)


def test_cosine_distance_normalizes_and_clips_only_when_asked():
    a = np.array([[3.0, 0.0], [0.0, 0.0]])  # not unit, and a zero row
    b = np.array([[2.0, 0.0], [0.0, -1.0]])
    np.testing.assert_array_equal(cosine_distance_np(a, b, normalize=True), [[0, 1], [1, 1]])
    np.testing.assert_array_equal(cosine_distance_np(a, b), [[-5, 1], [1, 1]])  # 1 - a @ b.T
    assert cosine_distance_np(a, b).dtype == np.float64


def test_cosine_distance_rounds_like_the_plain_products():
    # The learner's nearest-neighbour choices were made on these exact float64 products; a
    # matrix against itself (b=None) is the symmetric product, which BLAS rounds its own way.
    rng = np.random.default_rng(0)
    d = rng.standard_normal((30, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = d[:7] + np.float32(0.01)
    d64, e64 = d.astype(np.float64), e.astype(np.float64)
    np.testing.assert_array_equal(cosine_distance_np(d), 1.0 - d64 @ d64.T)
    np.testing.assert_array_equal(cosine_distance_np(e, d), 1.0 - e64 @ d64.T)
    na, nb = np.linalg.norm(e64, axis=1, keepdims=True), np.linalg.norm(d64, axis=1, keepdims=True)
    np.testing.assert_array_equal(cosine_distance_np(e, d, normalize=True),
                                  np.clip(1.0 - (e64 / na) @ (d64 / nb).T, 0.0, 2.0))


def test_hungarian_is_global_not_greedy():
    # Greedy would take (0,0)=0.1 and leave row 1 with 0.9; the optimum is 0.2 + 0.2.
    cost = np.array([[0.1, 0.2], [0.2, 0.9]])
    matches, ur, uc = min_cost_matching(cost, max_cost=0.59)
    assert matches == [(0, 1), (1, 0)] and ur == [] and uc == []


def test_matches_over_threshold_are_discarded_after_assignment():
    cost = np.array([[0.58, 0.95], [0.95, 0.60]])
    matches, ur, uc = min_cost_matching(cost, max_cost=0.59)
    assert matches == [(0, 0)]
    assert ur == [1] and uc == [1]


def test_threshold_is_inclusive():
    matches, _, _ = min_cost_matching(np.array([[0.59]]), max_cost=0.59)
    assert matches == [(0, 0)]


def step(tr, frame, descs):
    """The id each detection was given (0: none yet)."""
    d = unit(*descs) if descs else np.zeros((0, 2), dtype=np.float32)
    boxes = np.tile([1.0, 1.0, 10.0, 20.0], (len(d), 1))
    patches = np.zeros((len(d), 4, 4, 3), dtype=np.uint8)
    return tr.update(frame, boxes, d, patches).ids.tolist()


def Tracker(config=None):
    return PaperTracker(config or TrackerConfig(min_length=1))


def test_unmatched_detections_start_tracks_and_matches_keep_ids():
    tr = Tracker()
    assert step(tr, 1, [[1, 0], [0, 1]]) == [1, 2]
    assert step(tr, 2, [[0, 1], [1, 0.05]]) == [2, 1]
    assert step(tr, 3, [[-1, 0]]) == [3]  # too far from both (distance >= 1)


def test_track_survives_one_miss_and_ends_after_two():
    tr = Tracker()
    step(tr, 1, [[1, 0]])
    step(tr, 2, [])  # first miss: still live
    assert [t.track_id for t in tr.live] == [1]
    assert step(tr, 3, [[1, 0]]) == [1]
    step(tr, 4, [])
    step(tr, 5, [])  # second consecutive miss: ended
    assert tr.live == []
    assert step(tr, 6, [[1, 0]]) == [2]


def test_matching_uses_most_recent_patch():
    tr = Tracker()
    step(tr, 1, [[1, 0]])
    # Drift in small steps: each is close to the previous patch, the last far from the first.
    angles = np.linspace(0, np.pi / 2, 8)
    for f, a in enumerate(angles[1:], start=2):
        assert step(tr, f, [[np.cos(a), np.sin(a)]]) == [1]


def test_ids_count_confirmed_tracks_only():
    """A track takes its id at its min_length-th patch: one erased as too short takes none, so
    the ids of the results run 1, 2, ... and the online rows start with the id."""
    tr = PaperTracker(TrackerConfig(min_length=3))
    assert step(tr, 1, [[1, 0], [0, 1]]) == [0, 0]
    out = tr.update(2, np.tile([1.0, 1.0, 10.0, 20.0], (1, 1)), unit([0, 1]),
                    np.zeros((1, 4, 4, 3), np.uint8))
    assert out.ids.tolist() == [0] and out.online.shape == (0, 6)
    assert step(tr, 3, [[0, 1]]) == [1]  # the second track's third patch; the first ends
    boxes = np.array([[5.0, 6.0, 10.0, 20.0], [1.0, 2.0, 3.0, 4.0]])
    out = tr.update(4, boxes, unit([1, 0.01], [0, 1]), np.zeros((2, 4, 4, 3), np.uint8))
    assert out.ids.tolist() == [0, 1]  # [1, 0] starts a new track: the first one ended
    assert out.online.tolist() == [[1.0, 2.0, 3.0, 4.0, 1.0, 1.0]]  # box, id, detection
    assert {r[1] for r in tr.results()} == {1}


def test_short_tracks_are_erased_from_results():
    tr = PaperTracker(TrackerConfig(min_length=3))
    step(tr, 1, [[1, 0], [0, 1]])
    step(tr, 2, [[1, 0]])
    step(tr, 3, [[1, 0]])
    rows = tr.results()
    assert {r[1] for r in rows} == {1}
    assert [r[0] for r in rows] == [1, 2, 3]


def test_redescribe_replaces_live_descriptors():
    tr = Tracker()
    step(tr, 1, [[1, 0]])
    redescribe(tr, lambda patches: unit(*[[0, 1]] * len(patches)))
    assert step(tr, 2, [[0, 1]]) == [1]


@pytest.mark.parametrize("n_tracks,n_dets", [(0, 3), (3, 0), (2, 5), (5, 2)])
def test_matching_shapes(n_tracks, n_dets):
    rng = np.random.default_rng(0)
    cost = rng.random((n_tracks, n_dets))
    matches, ur, uc = min_cost_matching(cost, 1.0)
    assert len(matches) == min(n_tracks, n_dets)
    assert len(matches) + len(ur) == n_tracks and len(matches) + len(uc) == n_dets


def test_an_ended_track_lets_go_of_its_patch():
    """Only live tracks are matched: an ended one keeps its rows and no patch or descriptor,
    so a long run's memory does not grow with every track ever started (benchmarks/soak.py)."""
    tr = PaperTracker(TrackerConfig(min_length=1))
    big = np.ones((2, 64, 64, 3), np.uint8)
    tr.update(1, np.ones((2, 4)), unit([1, 0], [0, 1]), big)
    tr.update(2, np.zeros((0, 4)), np.zeros((0, 2), np.float32), big[:0])
    tr.update(3, np.zeros((0, 4)), np.zeros((0, 2), np.float32), big[:0])
    assert not tr.live and len(tr.ended) == 2
    for t in tr.ended:
        assert t.patch.nbytes == 0 and t.descriptor.nbytes == 0 and t.patch.base is None
    assert [r[:2] for r in tr.results()] == [(1, 1), (1, 2)]
