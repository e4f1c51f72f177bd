"""Hand-derived cases for ``tracker_proc.metrics`` (TrackEval MOT15 semantics).

Every expected number below is worked out in the comment next to it; none comes from running
TrackEval (benchmarks/check_metrics_vs_trackeval.py does that comparison).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker_proc.boxes import box_iou
from tracker_proc.metrics import evaluate, evaluate_files

A = (0.0, 0.0, 10.0, 10.0)  # a gt box
FAR = (100.0, 100.0, 10.0, 10.0)  # overlaps nothing near A or B
B = (50.0, 0.0, 10.0, 10.0)  # a second gt box, disjoint from A


def rows(*items: tuple) -> np.ndarray:
    """``(frame, id, box[, flag])`` tuples to ``(N, 10)`` MOTChallenge rows."""
    out = []
    for item in items:
        frame, tid, box = item[:3]
        flag = item[3] if len(item) > 3 else 1.0
        out.append([frame, tid, *box, flag, -1, -1, -1])
    return np.asarray(out, dtype=float).reshape(-1, 10)


def test_box_iou_values():
    iou = box_iou(np.array([A]), np.array([A, (0, 0, 10, 5), (5, 0, 10, 10), FAR]))
    # Identical 1; half the box 50/100; shifted by half its width 50/150; disjoint 0.
    assert iou.shape == (1, 4)
    np.testing.assert_allclose(iou[0], [1.0, 0.5, 1 / 3, 0.0])
    assert box_iou(np.zeros((0, 4)), np.array([A])).shape == (0, 1)
    # A zero-area box scores 0, not NaN.
    assert box_iou(np.array([(0, 0, 0, 10)]), np.array([(0, 0, 0, 10)]))[0, 0] == 0.0


def test_perfect_tracking():
    gt = rows(*[(f, 1, A) for f in (1, 2, 3)], *[(f, 2, B) for f in (1, 2, 3)])
    res = gt.copy()
    res[:, 6] = 0.9  # a confidence column, ignored for results
    m = evaluate(gt, res)
    for key in ("MOTA", "MOTP", "IDF1", "IDP", "IDR", "HOTA", "DetA", "AssA", "LocA"):
        assert m[key] == pytest.approx(100.0), key
    assert (m["TP"], m["FP"], m["FN"], m["IDSW"], m["Frag"]) == (6, 0, 0, 0, 0)
    assert (m["MT"], m["PT"], m["ML"], m["GT_IDs"], m["IDs"]) == (2, 0, 0, 2, 2)
    assert all(isinstance(m[k], int) for k in ("TP", "FP", "FN", "IDSW", "MT", "GT_IDs"))


def test_id_switch():
    # One person over 4 frames, tracked perfectly but as id 7 then id 8.
    gt = rows(*[(f, 1, A) for f in (1, 2, 3, 4)])
    res = rows((1, 7, A), (2, 7, A), (3, 8, A), (4, 8, A))
    m = evaluate(gt, res)
    assert (m["TP"], m["FP"], m["FN"], m["IDSW"], m["Frag"], m["MT"]) == (4, 0, 0, 1, 0, 1)
    assert m["MOTA"] == pytest.approx(75.0)  # (4 - 0 - 1) / 4
    # Identity: gt 1 can own only one of ids 7/8 (2 frames each): IDTP 2, IDFN 2, IDFP 2.
    assert (m["IDTP"], m["IDFN"], m["IDFP"]) == (2, 2, 2)
    assert m["IDF1"] == pytest.approx(50.0)  # 2 / (2 + 1 + 1)
    # HOTA: DetA 1 at every alpha; each (1, 7) and (1, 8) pair has A(c) = 2 / (4 + 2 - 2).
    assert m["DetA"] == pytest.approx(100.0)
    assert m["AssA"] == pytest.approx(50.0)
    assert m["HOTA"] == pytest.approx(100.0 * math.sqrt(0.5))


def test_known_fp_and_fn():
    # Frame 1 right, frame 2 the tracker box is elsewhere: 1 TP, 1 FP, 1 FN.
    gt = rows((1, 1, A), (2, 1, A))
    res = rows((1, 5, A), (2, 5, FAR))
    m = evaluate(gt, res)
    assert (m["TP"], m["FP"], m["FN"], m["IDSW"]) == (1, 1, 1, 0)
    assert m["MOTA"] == pytest.approx(0.0)  # (1 - 1 - 0) / 2
    assert m["MOTP"] == pytest.approx(100.0)
    assert m["IDF1"] == pytest.approx(50.0)  # IDTP 1 / (1 + 0.5 + 0.5)
    # Tracked 1 of 2 frames: ratio 0.5 is partly tracked.
    assert (m["MT"], m["PT"], m["ML"]) == (0, 1, 0)
    # DetA = 1 / (1 + 1 + 1); the one pair has A(c) = 1 / (2 + 2 - 1); HOTA = sqrt(1/9).
    assert m["DetA"] == pytest.approx(100 / 3)
    assert m["AssA"] == pytest.approx(100 / 3)
    assert m["HOTA"] == pytest.approx(100 / 3)


def test_partial_overlap_motp_and_hota_alphas():
    # IoU 62.5/100 = 0.625: a CLEAR match; HOTA matches at the 12 alphas 0.05..0.60 only.
    gt = rows((1, 1, A))
    res = rows((1, 1, (0.0, 0.0, 10.0, 6.25)))
    m = evaluate(gt, res)
    assert m["MOTP"] == pytest.approx(62.5)
    assert m["MOTA"] == pytest.approx(100.0)
    assert m["HOTA"] == pytest.approx(100 * 12 / 19)
    assert m["DetA"] == pytest.approx(100 * 12 / 19)
    # LocA is 0.625 where matched and, by TrackEval's convention, 1 where nothing matched.
    assert m["LocA"] == pytest.approx(100 * (12 * 0.625 + 7) / 19)


def test_below_threshold_is_no_match():
    # IoU 45/100 < 0.5: no CLEAR or ID match, but HOTA still matches at alphas <= 0.45.
    gt = rows((1, 1, A))
    res = rows((1, 1, (0.0, 0.0, 10.0, 4.5)))
    m = evaluate(gt, res)
    assert (m["TP"], m["FP"], m["FN"], m["IDTP"]) == (0, 1, 1, 0)
    assert m["MOTA"] == pytest.approx(-100.0)  # (0 - 1) / 1
    assert m["HOTA"] == pytest.approx(100 * 9 / 19)


def test_flag_zero_gt_rows_are_ignored():
    # gt id 2 is flag 0 (and id 3's flag 0.5 truncates to 0, as TrackEval's int cast does).
    gt = rows((1, 1, A), (1, 2, B, 0.0), (2, 1, A), (2, 3, FAR, 0.5))
    # The tracker covers id 1 and also the ignored id 2: for MOT15 that box is a plain FP
    # (there is no distractor removal, unlike MOT16/17/20).
    res = rows((1, 1, A), (1, 9, B), (2, 1, A))
    m = evaluate(gt, res)
    assert (m["GT_Dets"], m["GT_IDs"]) == (2, 1)
    assert (m["TP"], m["FP"], m["FN"]) == (2, 1, 0)
    assert m["MOTA"] == pytest.approx(50.0)  # (2 - 1 - 0) / 2
    # A gt row with flag 0 and nothing on it costs nothing.
    m2 = evaluate(gt, rows((1, 1, A), (2, 1, A)))
    assert (m2["TP"], m2["FP"], m2["FN"]) == (2, 0, 0)
    assert m2["MOTA"] == pytest.approx(100.0)


def test_continuation_bonus_keeps_previous_match():
    # Frame 2: the old track (IoU 0.55) beats a better box of a new id (IoU 0.95).
    gt = rows((1, 1, A), (2, 1, A))
    res = rows((1, 1, A), (2, 1, (0.0, 0.0, 10.0, 5.5)), (2, 2, (0.0, 0.0, 10.0, 9.5)))
    m = evaluate(gt, res)
    assert (m["TP"], m["FP"], m["FN"], m["IDSW"]) == (2, 1, 0, 0)
    assert m["MOTP"] == pytest.approx(100 * (1.0 + 0.55) / 2)


def test_idsw_counts_against_last_match_across_a_gap():
    # Frame 2 the tracker's only box misses (gt unmatched); frame 3 a new id picks it up.
    gt = rows((1, 1, A), (2, 1, A), (3, 1, A))
    res = rows((1, 1, A), (2, 1, FAR), (3, 2, A))
    m = evaluate(gt, res)
    assert (m["TP"], m["FP"], m["FN"], m["IDSW"]) == (2, 1, 1, 1)
    # Tracked, lost, tracked again: 2 starts, Frag 1.
    assert m["Frag"] == 1


def test_frame_without_tracker_boxes_does_not_fragment():
    # TrackEval skips a frame with no tracker boxes at all without resetting the
    # previous-frame state, so the gap at frame 2 is no fragmentation.
    gt = rows((1, 1, A), (2, 1, A), (3, 1, A))
    res = rows((1, 1, A), (3, 1, A))
    m = evaluate(gt, res)
    assert (m["TP"], m["FN"], m["IDSW"], m["Frag"]) == (2, 1, 0, 0)


def test_mt_pt_ml_thresholds():
    # Five gt ids over 5 frames, matched in 5, 4, 1, 0 and 2 frames: ratios 1.0 (MT),
    # 0.8 (PT: MT needs > 0.8), 0.2 (PT: needs >= 0.2), 0.0 (ML), 0.4 (PT).
    boxes = [(60.0 * k, 0.0, 10.0, 10.0) for k in range(5)]
    hits = [5, 4, 1, 0, 2]
    gt, res = [], []
    for k, (box, hit) in enumerate(zip(boxes, hits, strict=True)):
        for f in range(1, 6):
            gt.append((f, k + 1, box))
            if f <= hit:
                res.append((f, k + 1, box))
    m = evaluate(rows(*gt), rows(*res))
    assert (m["MT"], m["PT"], m["ML"]) == (1, 3, 1)
    assert m["MTR"] == pytest.approx(20.0)


def test_identity_uses_global_optimal_matching():
    # Tracker 1 follows A for frames 1-3 and B for 4-5; tracker 2 follows A for 4-5.
    # Co-occurrences (A,1)=3, (A,2)=2, (B,1)=2: greedy would give IDTP 3, optimal is
    # A-2 plus B-1 = 4. gt dets 7, tracker dets 7, so IDF1 = 4 / 7.
    gt = rows(*[(f, 1, A) for f in range(1, 6)], (4, 2, B), (5, 2, B))
    res = rows((1, 1, A), (2, 1, A), (3, 1, A), (4, 1, B), (5, 1, B), (4, 2, A), (5, 2, A))
    m = evaluate(gt, res)
    assert (m["IDTP"], m["IDFN"], m["IDFP"]) == (4, 3, 3)
    assert m["IDF1"] == pytest.approx(100 * 4 / 7)
    # CLEAR: A switches from tracker 1 to 2 at frame 4.
    assert (m["TP"], m["IDSW"]) == (7, 1)
    assert m["MOTA"] == pytest.approx(100 * 6 / 7)


def test_empty_results():
    gt = rows((1, 1, A), (2, 1, A), (2, 2, B))
    m = evaluate(gt, np.zeros((0, 10)))
    assert (m["TP"], m["FP"], m["FN"], m["ML"], m["GT_IDs"], m["IDs"]) == (0, 0, 3, 2, 2, 0)
    for key in ("MOTA", "MOTP", "IDF1", "HOTA", "DetA", "AssA"):
        assert m[key] == 0.0, key
    assert m["LocA"] == pytest.approx(100.0)  # TrackEval's convention for "no matches"
    assert m["MLR"] == pytest.approx(100.0)


def test_empty_ground_truth():
    res = rows((1, 1, A), (2, 1, A))
    m = evaluate(np.zeros((0, 10)), res)
    assert (m["TP"], m["FP"], m["FN"], m["GT_IDs"]) == (0, 2, 0, 0)
    # TrackEval divides by max(1, #gt dets): MOTA = (0 - 2) / 1.
    assert m["MOTA"] == pytest.approx(-200.0)
    assert m["HOTA"] == 0.0 and m["IDF1"] == 0.0
    # Only flag-0 gt behaves the same.
    m2 = evaluate(rows((1, 1, A, 0.0)), res)
    assert (m2["FP"], m2["GT_Dets"]) == (2, 0)


def test_both_empty():
    m = evaluate(np.zeros((0, 10)), np.zeros((0,)))
    assert m["MOTA"] == 0.0 and m["HOTA"] == 0.0 and m["IDF1"] == 0.0
    assert (m["TP"], m["FP"], m["FN"], m["GT_IDs"], m["IDs"]) == (0, 0, 0, 0, 0)


def test_duplicate_id_in_a_frame_raises():
    gt = rows((1, 1, A))
    with pytest.raises(ValueError, match="more than once"):
        evaluate(gt, rows((1, 4, A), (1, 4, B)))
    with pytest.raises(ValueError, match="more than once"):
        evaluate(rows((1, 1, A), (1, 1, B, 0.0)), gt)


def test_row_order_and_id_values_do_not_matter():
    gt = rows((2, 10, B), (1, 3, A), (2, 3, A), (1, 10, B))
    res = rows((1, 40, A), (2, 1, B), (2, 40, A), (1, 1, B))
    m = evaluate(gt, res)
    assert m["MOTA"] == pytest.approx(100.0) and m["HOTA"] == pytest.approx(100.0)
    perm = np.random.default_rng(0).permutation(len(res))
    assert evaluate(gt, res[perm]) == m


def test_evaluate_files(tmp_path):
    gt_file = tmp_path / "gt.txt"
    res_file = tmp_path / "res.txt"
    gt_file.write_text("1,1,0,0,10,10,1,1,1\n2,1,0,0,10,10,1,1,1\n")
    res_file.write_text("1,7,0,0,10,10,1,-1,-1,-1\n2,8,0,0,10,10,1,-1,-1,-1\n")
    m = evaluate_files(gt_file, res_file)
    assert (m["TP"], m["IDSW"]) == (2, 1)
    assert m["MOTA"] == pytest.approx(50.0)
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    assert evaluate_files(gt_file, empty)["FN"] == 2
