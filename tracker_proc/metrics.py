"""MOTChallenge tracking metrics (CLEAR MOT, Identity, HOTA) for one 2D MOT 2015 sequence.

A numpy/scipy re-implementation that reproduces TrackEval's numbers for
``MotChallenge2DBox`` with ``BENCHMARK='MOT15'``, including its tie-breaking and epsilon
conventions, so that figures computed here can be compared with published ones.

What TrackEval does for MOT15, and therefore what is done here:

* ground-truth rows whose column 7 (``flag``, truncated to an integer) is 0 are dropped;
  there is no class filter on the ground truth and, unlike MOT16/17/20, no removal of
  tracker boxes that match distractor-class ground truth;
* ids and frames are truncated to integers; an id seen twice in one frame is an error
  (checked on the ground truth before the flag filter, as TrackEval does);
* similarity is the IoU of ``x, y, w, h`` boxes;
* CLEAR and Identity match at IoU >= 0.5, HOTA averages over alpha = 0.05, 0.10, ..., 0.95.

Scores are returned as TrackEval prints them: percentages (0..100, HOTA-family values being
the mean over the alphas) and integer counts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from tracker_proc.boxes import box_iou
from tracker_proc.motformat import read_mot_file

__all__ = ["evaluate", "evaluate_files"]

_EPS = float(np.finfo(float).eps)
MATCH_THRESHOLD = 0.5
#: HOTA's localisation thresholds, built exactly as TrackEval builds them.
HOTA_ALPHAS = np.arange(0.05, 0.99, 0.05)


@dataclass
class _Frames:
    """A sequence after preprocessing, frame by frame.

    ``gt_ids[k]`` and ``tr_ids[k]`` are contiguous labels (0..num_gt_ids-1 and
    0..num_tr_ids-1), in file order within frame k; ``sims[k]`` is their IoU matrix.
    Only frames holding at least one gt or tracker box are kept: an empty frame changes no
    metric.
    """

    gt_ids: list[np.ndarray]
    tr_ids: list[np.ndarray]
    sims: list[np.ndarray]
    num_gt_ids: int
    num_tr_ids: int
    num_gt_dets: int
    num_tr_dets: int


def _as_rows(arr: np.ndarray, name: str, min_cols: int) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 10), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < min_cols:
        raise ValueError(f"{name}: expected an (N, >={min_cols}) array of MOTChallenge rows, "
                         f"got shape {arr.shape}")
    return arr


def _check_unique(frames: np.ndarray, ids: np.ndarray, what: str) -> None:
    if len(ids) == 0:
        return
    pairs, counts = np.unique(np.stack([frames, ids], axis=1), axis=0, return_counts=True)
    if np.any(counts > 1):
        frame, track = pairs[np.argmax(counts > 1)]
        raise ValueError(f"{what} has id {track} more than once in frame {frame}")


def _preprocess(gt: np.ndarray, res: np.ndarray) -> _Frames:
    gt = _as_rows(gt, "gt", 7)  # needs the flag column
    res = _as_rows(res, "res", 6)
    gt_frames = np.trunc(gt[:, 0]).astype(np.int64)
    gt_ids = np.trunc(gt[:, 1]).astype(np.int64)
    tr_frames = np.trunc(res[:, 0]).astype(np.int64)
    tr_ids = np.trunc(res[:, 1]).astype(np.int64)
    _check_unique(gt_frames, gt_ids, "ground truth")
    _check_unique(tr_frames, tr_ids, "tracker output")
    if res.shape[1] >= 8 and len(res) and np.trunc(res[:, 7]).max() > 1:
        raise ValueError("tracker output: column 8 (class) must be <= 1; MOTChallenge "
                         "evaluates the pedestrian class only")

    # MOT15: keep gt rows whose flag, truncated to int, is non-zero; no class filter and no
    # distractor removal of tracker boxes.
    keep = np.trunc(gt[:, 6]) != 0
    gt, gt_frames, gt_ids = gt[keep], gt_frames[keep], gt_ids[keep]

    # Contiguous labels in order of the original id, as TrackEval relabels them.
    gt_uniq, gt_lab = np.unique(gt_ids, return_inverse=True)
    tr_uniq, tr_lab = np.unique(tr_ids, return_inverse=True)

    # Group rows by frame keeping file order within a frame (TrackEval's order, which
    # decides Hungarian tie-breaks).
    gt_order = np.argsort(gt_frames, kind="stable")
    tr_order = np.argsort(tr_frames, kind="stable")
    all_frames = np.union1d(gt_frames, tr_frames)
    gt_lo = np.searchsorted(gt_frames[gt_order], all_frames, side="left")
    gt_hi = np.searchsorted(gt_frames[gt_order], all_frames, side="right")
    tr_lo = np.searchsorted(tr_frames[tr_order], all_frames, side="left")
    tr_hi = np.searchsorted(tr_frames[tr_order], all_frames, side="right")

    out = _Frames([], [], [], len(gt_uniq), len(tr_uniq), len(gt), len(res))
    for k in range(len(all_frames)):
        gi = gt_order[gt_lo[k]:gt_hi[k]]
        ti = tr_order[tr_lo[k]:tr_hi[k]]
        out.gt_ids.append(gt_lab[gi].astype(np.int64))
        out.tr_ids.append(tr_lab[ti].astype(np.int64))
        out.sims.append(box_iou(gt[gi, 2:6], res[ti, 2:6]))
    return out


def _clear(d: _Frames) -> dict[str, float]:
    """CLEAR MOT counts and scores (fractions) for one sequence."""
    r: dict[str, float] = {"TP": 0, "IDSW": 0, "MT": 0, "PT": 0, "ML": 0, "Frag": 0,
                           "MOTP_sum": 0.0}
    if d.num_tr_dets == 0 or d.num_gt_dets == 0:
        r["ML"] = d.num_gt_ids if d.num_tr_dets == 0 else 0
    else:
        n = d.num_gt_ids
        seen = np.zeros(n)
        matched = np.zeros(n)
        frag_starts = np.zeros(n)
        last_tr = np.full(n, np.nan)  # last tracker id ever matched: scores IDSW
        prev_tr = np.full(n, np.nan)  # tracker id matched in the previous scored frame
        for g, t, sim in zip(d.gt_ids, d.tr_ids, d.sims, strict=True):
            if len(g) == 0:
                continue
            seen[g] += 1
            if len(t) == 0:
                # TrackEval skips such frames without clearing prev_tr, so a gap with no
                # tracker boxes neither breaks the continuation bonus nor counts a Frag.
                continue
            # Keep last frame's pairs first (bonus 1000), then maximise IoU; only pairs at
            # or above the threshold (less eps) may match.
            score = 1000.0 * (t[None, :] == prev_tr[g][:, None]) + sim
            score[sim < MATCH_THRESHOLD - _EPS] = 0
            rows, cols = linear_sum_assignment(-score)
            ok = score[rows, cols] > _EPS
            rows, cols = rows[ok], cols[ok]
            mg, mt = g[rows], t[cols]

            before = last_tr[mg]
            r["IDSW"] += int(np.sum(~np.isnan(before) & (mt != before)))
            matched[mg] += 1
            was_untracked = np.isnan(prev_tr)
            last_tr[mg] = mt
            prev_tr[:] = np.nan
            prev_tr[mg] = mt
            frag_starts += was_untracked & ~np.isnan(prev_tr)
            r["TP"] += len(rows)
            if len(rows):
                r["MOTP_sum"] += float(sum(sim[rows, cols]))
        ratio = matched[seen > 0] / seen[seen > 0]
        r["MT"] = int(np.sum(ratio > 0.8))
        r["PT"] = int(np.sum(ratio >= 0.2)) - r["MT"]
        r["ML"] = n - r["MT"] - r["PT"]
        r["Frag"] = int(np.sum(frag_starts[frag_starts > 0] - 1))
    tp, idsw = r["TP"], r["IDSW"]
    fn = d.num_gt_dets - tp
    fp = d.num_tr_dets - tp
    r["FN"], r["FP"] = fn, fp
    n_ids = max(1.0, r["MT"] + r["PT"] + r["ML"])
    n_gt = max(1.0, tp + fn)
    r["MOTA"] = (tp - fp - idsw) / n_gt
    r["MODA"] = (tp - fp) / n_gt
    r["MOTP"] = r["MOTP_sum"] / max(1.0, tp)
    r["sMOTA"] = (r["MOTP_sum"] - fp - idsw) / n_gt
    r["CLR_Re"] = tp / n_gt
    r["CLR_Pr"] = tp / max(1.0, tp + fp)
    r["MTR"] = r["MT"] / n_ids
    r["PTR"] = r["PT"] / n_ids
    r["MLR"] = r["ML"] / n_ids
    del r["MOTP_sum"]
    return r


def _identity(d: _Frames) -> dict[str, float]:
    """IDF1, IDP, IDR (fractions) and the ID counts for one sequence.

    TrackEval solves a (G+T) x (G+T) assignment in which each gt id may instead go to its
    own "unmatched" column and each tracker id to its own "unmatched" row.  Its total cost
    is ``sum(gt dets) + sum(tracker dets) - 2 * sum(co-occurrences of the matched pairs)``,
    so it is minimised by the maximum-weight matching of gt ids to tracker ids over the
    co-occurrence counts, which is what is solved here (same IDTP, hence same IDFN/IDFP).
    """
    idtp = 0
    if d.num_tr_dets and d.num_gt_dets:
        co = np.zeros((d.num_gt_ids, d.num_tr_ids))
        for g, t, sim in zip(d.gt_ids, d.tr_ids, d.sims, strict=True):
            # TrackEval's Identity uses >= threshold with no epsilon, unlike CLEAR.
            rows, cols = np.nonzero(sim >= MATCH_THRESHOLD)
            co[g[rows], t[cols]] += 1
        rows, cols = linear_sum_assignment(co, maximize=True)
        idtp = int(co[rows, cols].sum())
    idfn = d.num_gt_dets - idtp
    idfp = d.num_tr_dets - idtp
    return {
        "IDTP": idtp, "IDFN": idfn, "IDFP": idfp,
        "IDR": idtp / max(1.0, idtp + idfn),
        "IDP": idtp / max(1.0, idtp + idfp),
        "IDF1": idtp / max(1.0, idtp + 0.5 * idfp + 0.5 * idfn),
    }


def _hota(d: _Frames) -> dict[str, np.ndarray]:
    """HOTA family per alpha (fractions, arrays over :data:`HOTA_ALPHAS`)."""
    n_alpha = len(HOTA_ALPHAS)
    tp = np.zeros(n_alpha)
    loc_sum = np.zeros(n_alpha)
    ass_a = np.zeros(n_alpha)
    ass_re = np.zeros(n_alpha)
    ass_pr = np.zeros(n_alpha)
    if d.num_tr_dets and d.num_gt_dets:
        # Global alignment: per-frame IoU normalised Jaccard-style, summed per id pair.
        soft = np.zeros((d.num_gt_ids, d.num_tr_ids))
        gt_count = np.zeros((d.num_gt_ids, 1))
        tr_count = np.zeros((1, d.num_tr_ids))
        for g, t, sim in zip(d.gt_ids, d.tr_ids, d.sims, strict=True):
            denom = sim.sum(0)[None, :] + sim.sum(1)[:, None] - sim
            norm = np.zeros_like(sim)
            ok = denom > _EPS
            norm[ok] = sim[ok] / denom[ok]
            soft[g[:, None], t[None, :]] += norm
            gt_count[g] += 1
            tr_count[0, t] += 1
        align = soft / (gt_count + tr_count - soft)

        # One matching per frame (alpha-independent), then thresholded at each alpha.
        pair_g, pair_t, pair_sim = [], [], []
        for g, t, sim in zip(d.gt_ids, d.tr_ids, d.sims, strict=True):
            if len(g) == 0 or len(t) == 0:
                continue
            rows, cols = linear_sum_assignment(-(align[g[:, None], t[None, :]] * sim))
            pair_g.append(g[rows])
            pair_t.append(t[cols])
            pair_sim.append(sim[rows, cols])
        pg = np.concatenate(pair_g) if pair_g else np.zeros(0, np.int64)
        pt = np.concatenate(pair_t) if pair_t else np.zeros(0, np.int64)
        ps = np.concatenate(pair_sim) if pair_sim else np.zeros(0)
        for a, alpha in enumerate(HOTA_ALPHAS):
            hit = ps >= alpha - _EPS
            tp[a] = np.count_nonzero(hit)
            loc_sum[a] = float(np.sum(ps[hit]))
            keys, counts = np.unique(pg[hit] * d.num_tr_ids + pt[hit], return_counts=True)
            kg, kt = keys // d.num_tr_ids, keys % d.num_tr_ids
            gc, tc = gt_count[kg, 0], tr_count[0, kt]
            denom_tp = max(1.0, tp[a])
            ass_a[a] = np.sum(counts * counts / np.maximum(1, gc + tc - counts)) / denom_tp
            ass_re[a] = np.sum(counts * counts / np.maximum(1, gc)) / denom_tp
            ass_pr[a] = np.sum(counts * counts / np.maximum(1, tc)) / denom_tp
    fn = d.num_gt_dets - tp
    fp = d.num_tr_dets - tp
    det_re = tp / np.maximum(1, tp + fn)
    det_pr = tp / np.maximum(1, tp + fp)
    det_a = tp / np.maximum(1, tp + fn + fp)
    return {
        "HOTA": np.sqrt(det_a * ass_a), "DetA": det_a, "AssA": ass_a,
        "DetRe": det_re, "DetPr": det_pr, "AssRe": ass_re, "AssPr": ass_pr,
        # LocA is 1 where nothing matched, as in TrackEval.
        "LocA": np.maximum(1e-10, loc_sum) / np.maximum(1e-10, tp),
    }


_PERCENT = ("MOTA", "MOTP", "MODA", "sMOTA", "CLR_Re", "CLR_Pr", "MTR", "PTR", "MLR",
            "IDF1", "IDR", "IDP")
_COUNTS = ("TP", "FP", "FN", "IDSW", "MT", "PT", "ML", "Frag", "IDTP", "IDFP", "IDFN")


def evaluate(gt: np.ndarray, res: np.ndarray) -> dict[str, float]:
    """Score one sequence's tracker output against its ground truth, as TrackEval does for MOT15.

    Parameters
    ----------
    gt : np.ndarray
        ``(N, 10)`` ground-truth rows ``frame, id, x, y, w, h, flag, ...`` as returned by
        :func:`tracker_proc.motformat.read_mot_file`; rows with ``flag`` 0 are ignored.
    res : np.ndarray
        ``(M, 10)`` tracker rows ``frame, id, x, y, w, h, conf, ...``. Either array may be
        empty.

    Returns
    -------
    dict[str, float]
        Percentages (0..100): ``HOTA, DetA, AssA, DetRe, DetPr, AssRe, AssPr, LocA`` (each
        the mean over the 19 alphas), ``MOTA, MOTP, MODA, sMOTA, CLR_Re, CLR_Pr, MTR, PTR,
        MLR, IDF1, IDR, IDP``. Integer counts: ``TP, FP, FN, IDSW, MT, PT, ML, Frag, IDTP,
        IDFP, IDFN, Dets, GT_Dets, IDs, GT_IDs``. With no ground truth MOTA is
        ``-100 * FP`` (TrackEval divides by ``max(1, #gt)``).

    Raises
    ------
    ValueError
        If an id occurs twice in a frame, if a tracker row has a class (column 8) above 1,
        or if ``gt`` is not ``(N, >=7)`` or ``res`` not ``(N, >=6)``.
    """
    d = _preprocess(gt, res)
    clear = _clear(d)
    ident = _identity(d)
    hota = _hota(d)
    out: dict[str, float] = {}
    for key, arr in hota.items():
        out[key] = 100.0 * float(np.mean(arr))
    for key in _PERCENT:
        out[key] = 100.0 * float({**clear, **ident}[key])
    for key in _COUNTS:
        out[key] = int({**clear, **ident}[key])
    out["Dets"] = d.num_tr_dets
    out["GT_Dets"] = d.num_gt_dets
    out["IDs"] = d.num_tr_ids
    out["GT_IDs"] = d.num_gt_ids
    return out


def evaluate_files(gt_path: str | os.PathLike, res_path: str | os.PathLike) -> dict[str, float]:
    """:func:`evaluate` on two MOTChallenge text files (``gt.txt`` and a results file).

    Parameters
    ----------
    gt_path : str or os.PathLike
        Ground-truth file (``frame,id,x,y,w,h,flag,...``).
    res_path : str or os.PathLike
        Tracker results file; may be empty.

    Returns
    -------
    dict[str, float]
        As :func:`evaluate`.
    """
    return evaluate(read_mot_file(gt_path), read_mot_file(res_path))
