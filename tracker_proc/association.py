"""Appearance-only data association: cosine distance plus the Hungarian algorithm."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def cosine_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise cosine distance ``1 - cos`` between the rows of ``a`` (M, D) and ``b`` (N, D).

    Rows need not be normalised; zero rows are treated as orthogonal to everything.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    na = np.linalg.norm(a, axis=1, keepdims=True)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    cos = (a / np.where(na > 0, na, 1.0)) @ (b / np.where(nb > 0, nb, 1.0)).T
    return np.clip(1.0 - cos, 0.0, 2.0)


def min_cost_matching(cost: np.ndarray, max_cost: float,
                      ) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Hungarian assignment on ``cost`` (rows: tracks, columns: detections), then gating.

    The optimal assignment is solved on the full matrix and matches costing more than
    ``max_cost`` are discarded afterwards, as the paper describes.

    Returns
    -------
    matches : list of (row, col), in row order
    unmatched_rows, unmatched_cols : sorted lists of indices
    """
    rows, cols = cost.shape
    matches: list[tuple[int, int]] = []
    if rows and cols:
        r_idx, c_idx = linear_sum_assignment(cost)
        matches = [(int(r), int(c)) for r, c in zip(r_idx, c_idx, strict=True)
                   if cost[r, c] <= max_cost]
    matched_r = {r for r, _ in matches}
    matched_c = {c for _, c in matches}
    return (matches, [r for r in range(rows) if r not in matched_r],
            [c for c in range(cols) if c not in matched_c])
