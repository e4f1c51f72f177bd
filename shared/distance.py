"""Cosine distance ``1 - cos``, the one appearance distance of the tracker and the learner.

Two functions, named after what they take and return:

* :func:`cosine_distance_np`: numpy, every pair of rows of two matrices, an ``(M, N)`` float64
  matrix (tracker association, learner buffers and negative mining);
* :func:`paired_cosine_distance_torch`: torch, row ``i`` against row ``i``, a ``(B,)`` tensor
  that autograd follows (the triplet loss);

and :func:`mutual_nearest_neighbours` on such a matrix (the learner's selective buffers, the
tracker's ``reid_mutual``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # tensors are only used through their methods: no torch import at run time
    import torch

__all__ = ["cosine_distance_np", "mutual_nearest_neighbours", "paired_cosine_distance_torch"]


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """``x`` with each row divided by its norm; zero rows stay zero."""
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(norm > 0, norm, 1.0)


def cosine_distance_np(a: np.ndarray, b: np.ndarray | None = None, *,
                       normalize: bool = False) -> np.ndarray:
    """Cosine distance between every row of ``a`` and every row of ``b``, in float64.

    Parameters
    ----------
    a : np.ndarray
        ``(M, D)`` rows, any float dtype (converted to float64 first).
    b : np.ndarray, optional
        ``(N, D)`` rows; None compares ``a`` with itself. Pass None rather than ``a`` twice:
        the product is then one symmetric ``a @ a.T``, which BLAS rounds differently from a
        product of two separate copies.
    normalize : bool
        False: rows are taken as unit vectors and the result is exactly ``1 - a @ b.T``,
        unclipped (rounding may leave it a hair outside ``[0, 2]``). True: rows of any norm
        are divided by it first (a zero row is at distance 1 from everything) and the result
        is clipped to ``[0, 2]``.

    Returns
    -------
    np.ndarray
        ``(M, N)`` float64 distances; 0 for the same direction, 2 for opposite ones.
    """
    a = np.asarray(a, dtype=np.float64)
    b = a if b is None else np.asarray(b, dtype=np.float64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    if not normalize:
        return 1.0 - a @ b.T
    unit_a = _unit_rows(a)
    unit_b = unit_a if b is a else _unit_rows(b)
    return np.clip(1.0 - unit_a @ unit_b.T, 0.0, 2.0)


def paired_cosine_distance_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine distance of each row of ``a`` to the same row of ``b``.

    Parameters
    ----------
    a, b : torch.Tensor
        ``(B, D)`` unit-norm rows.

    Returns
    -------
    torch.Tensor
        ``(B,)`` values ``1 - a_i . b_i``, differentiable.
    """
    return 1.0 - (a * b).sum(dim=1)


def mutual_nearest_neighbours(dist: np.ndarray) -> list[tuple[int, int]]:
    """Pairs ``(row, col)`` where ``col`` is the row's nearest column and ``row`` the column's
    nearest row. Ties go to the lowest index, so the result is deterministic."""
    if dist.size == 0:
        return []
    best_col = np.argmin(dist, axis=1)
    best_row = np.argmin(dist, axis=0)
    return [(r, int(c)) for r, c in enumerate(best_col) if best_row[c] == r]
