"""Data association: the Hungarian algorithm on a cost matrix, then gating.

The tracker's cost is the cosine distance of descriptors, from :mod:`shared.distance`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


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
