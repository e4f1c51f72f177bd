"""Box geometry on MOTChallenge ``x, y, w, h`` boxes: the project's one IoU."""

from __future__ import annotations

import numpy as np

__all__ = ["box_iou"]

_EPS = float(np.finfo(float).eps)


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of every pair of ``x, y, w, h`` boxes, with TrackEval's arithmetic.

    Parameters
    ----------
    boxes_a : np.ndarray
        ``(N, 4)`` boxes (or one box of 4 values).
    boxes_b : np.ndarray
        ``(M, 4)`` boxes (or one box of 4 values).

    Returns
    -------
    np.ndarray
        ``(N, M)`` float64 IoU values; pairs involving a box of non-positive area score 0.
    """
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 4)
    ax0, ay0 = a[:, 0], a[:, 1]
    ax1, ay1 = ax0 + a[:, 2], ay0 + a[:, 3]
    bx0, by0 = b[:, 0], b[:, 1]
    bx1, by1 = bx0 + b[:, 2], by0 + b[:, 3]
    iw = np.minimum(ax1[:, None], bx1[None, :]) - np.maximum(ax0[:, None], bx0[None, :])
    ih = np.minimum(ay1[:, None], by1[None, :]) - np.maximum(ay0[:, None], by0[None, :])
    inter = np.maximum(iw, 0) * np.maximum(ih, 0)
    # Areas from the corners, not from w*h, so that rounding matches TrackEval bit for bit.
    area_a = (ax1 - ax0) * (ay1 - ay0)
    area_b = (bx1 - bx0) * (by1 - by0)
    union = area_a[:, None] + area_b[None, :] - inter
    inter[area_a <= _EPS, :] = 0
    inter[:, area_b <= _EPS] = 0
    inter[union <= _EPS] = 0
    union[union <= _EPS] = 1
    return inter / union
