"""Cropping detections into fixed-size patches, the unit both processes work on."""

from __future__ import annotations

import cv2
import numpy as np


def box_pixels(box: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """0-based half-open pixel rectangle ``(x0, y0, x1, y1)`` of a 1-based MOT box, clipped to the
    image; ``None`` when nothing of it is left."""
    x, y, w, h = (float(v) for v in box[:4])
    x0 = max(0, int(np.floor(x - 1.0)))
    y0 = max(0, int(np.floor(y - 1.0)))
    x1 = min(width, int(np.ceil(x - 1.0 + w)))
    y1 = min(height, int(np.ceil(y - 1.0 + h)))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def crop_patches(image: np.ndarray, boxes: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crop and resize every box of ``image`` to ``size x size``.

    Parameters
    ----------
    image : (H, W, 3) uint8
    boxes : (N, >=4) array of 1-based ``x, y, w, h``
    size : patch side in pixels

    Returns
    -------
    patches : (M, size, size, 3) uint8, one per box that overlaps the image
    kept : (M,) int indices into ``boxes`` of the patches; boxes left out were empty after clipping
    """
    height, width = image.shape[:2]
    patches: list[np.ndarray] = []
    kept: list[int] = []
    for i, box in enumerate(boxes):
        rect = box_pixels(box, width, height)
        if rect is None:
            continue
        x0, y0, x1, y1 = rect
        patches.append(cv2.resize(image[y0:y1, x0:x1], (size, size),
                                  interpolation=cv2.INTER_LINEAR))
        kept.append(i)
    if not patches:
        return np.zeros((0, size, size, 3), dtype=np.uint8), np.zeros(0, dtype=np.int64)
    return np.stack(patches), np.asarray(kept, dtype=np.int64)
