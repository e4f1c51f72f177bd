"""Built-in person detectors for sources without a ``det.txt``: video files and cameras.

Every detector is called on each frame in order, with the RGB uint8 image, and returns an
``(N, 5)`` float64 array of ``x, y, w, h, score`` with 1-based boxes, as
:meth:`tracker_proc.sources.folder.Sequence.frame_detections` does. A score is a probability or -1
(none), as a ``det.txt`` is read (:func:`tracker_proc.motformat.load_detections`): the hybrid
tracker's thresholds are probabilities.

``motion``
    Background subtraction (OpenCV's MOG2) for a static camera: whatever moves and is at least
    person-sized is a detection. Needs nothing but OpenCV; its output is a pure function of the
    frames, so runs stay repeatable.
``hog``
    Dalal and Triggs' HOG people detector with OpenCV's pretrained linear SVM, which ships inside
    OpenCV 4 (OpenCV 5 moved it out of the main modules, to opencv_contrib's ``xobjdetect``).
``torchvision``
    Faster R-CNN (MobileNet-V3 FPN backbone, COCO), its weights fetched once through
    torchvision's weights API into the cache of :mod:`shared.weights`; persons only.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

DETECTORS = ("motion", "hog", "torchvision")

# HOG: the 64x128 window of Dalal and Triggs holds a person 96 px tall with 16 px of margin on all
# four sides (their §3), so a person shorter than 96 px is never seen at the image's own size.
HOG_WINDOW_PERSON_PX = 96
HOG_SCALE_STEP = 1.05  # pyramid step, OpenCV's default: box heights within 2.5% of any size
HOG_STRIDE = (8, 8)  # one HOG cell, the detector's own granularity
HOG_GROUP = 2  # a detection needs 3 overlapping windows (OpenCV's default grouping)
HOG_HIT = 0.0  # the SVM's own decision boundary

# Motion: smallest blob taken for a person, as a fraction of the frame's height, when no
# --min-person is given. 1/24 of 576 px (PETS09) is 24 px, below which a 227 px patch is a
# 10x upsampling of a few pixels: there is little appearance left to describe.
MOTION_MIN_PERSON_FRACTION = 1 / 24
MOTION_WARMUP = 10  # frames the background model learns before anything is reported
PERSON_ASPECT = 0.4  # width / height of a standing person (MOT gt boxes: about 0.36-0.41)

TORCHVISION_SCORE = 0.5  # a COCO detector's score is a class probability: more likely than not


class DetectorError(RuntimeError):
    """A detector cannot run here: its OpenCV module is missing, or its weights are."""


Detector = Callable[[np.ndarray], np.ndarray]


def _as_dets(boxes: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """0-based ``x, y, w, h`` boxes and scores as ``(N, 5)`` rows with 1-based boxes."""
    if len(boxes) == 0:
        return np.zeros((0, 5), dtype=np.float64)
    out = np.zeros((len(boxes), 5), dtype=np.float64)
    out[:, :4] = boxes
    out[:, :2] += 1.0
    out[:, 4] = scores
    return out


class MotionDetector:
    """Moving person-sized blobs of a static camera's frames.

    Foreground is MOG2's (OpenCV's defaults: 500 frames of history, variance threshold 16),
    shadows dropped; an opening removes speckle and a closing with a kernel a quarter of the
    smallest person wide joins a body's parts. Each connected blob at least ``min_person`` px tall
    and 1/4 as wide as a standing person of its height is a box. Its score is -1 (none): the
    fraction of its box that is foreground says how compact the blob is, not how likely it is a
    person, and read as a probability it would keep most blobs from starting a track.

    Parameters
    ----------
    min_person : smallest person height in source pixels (default: 1/24 of the frame's height)
    """

    name = "motion"

    def __init__(self, min_person: float | None = None) -> None:
        self.min_person = min_person
        self._bg = cv2.createBackgroundSubtractorMOG2(detectShadows=True)
        self._frames = 0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        self._frames += 1
        mask = self._bg.apply(image)
        if self._frames <= MOTION_WARMUP:
            return _as_dets(np.zeros((0, 4)), np.zeros(0))
        height = image.shape[0]
        min_h = self.min_person or max(8.0, height * MOTION_MIN_PERSON_FRACTION)
        fg = (mask == 255).astype(np.uint8)  # 127 marks shadows
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        k = max(3, round(min_h * PERSON_ASPECT / 4) | 1)
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8))
        n, _, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
        boxes = [(x, y, w, h) for x, y, w, h, _ in stats[1:n]
                 if h >= min_h and w >= min_h * PERSON_ASPECT / 4]
        return _as_dets(np.asarray(boxes, dtype=np.float64).reshape(-1, 4),
                        np.full(len(boxes), -1.0))


class HogDetector:
    """OpenCV's HOG people detector (OpenCV 4 only), on a frame resized so that a person of
    ``min_person`` source pixels is 96 px tall (the window's person), boxes shrunk from the
    window to the person inside it (16 px margins of 64x128) and scaled back. Scores are -1
    (none): the SVM's margin is not a probability.

    Parameters
    ----------
    min_person : smallest person height to find, in source pixels (default 96: the frame at its
        own size). Smaller values upsample the frame (slower: cost grows with its area).
    """

    name = "hog"

    def __init__(self, min_person: float | None = None) -> None:
        if not hasattr(cv2, "HOGDescriptor"):
            raise DetectorError(
                f"--detector hog: OpenCV {cv2.__version__} has no HOGDescriptor (OpenCV 5 moved "
                "it to opencv_contrib's xobjdetect module; OpenCV 4 has it). Use --detector "
                "motion (static cameras), --detector torchvision, or --det FILE")
        self.scale = HOG_WINDOW_PERSON_PX / float(min_person or HOG_WINDOW_PERSON_PX)
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())

    def __call__(self, image: np.ndarray) -> np.ndarray:
        s = self.scale
        img = image if s == 1.0 else cv2.resize(image, None, fx=s, fy=s,
                                                interpolation=cv2.INTER_LINEAR)
        rects, _margins = self._hog.detectMultiScale(
            img, hitThreshold=HOG_HIT, winStride=HOG_STRIDE, padding=(0, 0),
            scale=HOG_SCALE_STEP, groupThreshold=HOG_GROUP)
        if len(rects) == 0:
            return _as_dets(np.zeros((0, 4)), np.zeros(0))
        r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
        # The person is the window's central 32x96 of 64x128.
        boxes = np.stack([r[:, 0] + r[:, 2] / 4, r[:, 1] + r[:, 3] / 8,
                          r[:, 2] / 2, r[:, 3] * 0.75], axis=1) / s
        return _as_dets(boxes, np.full(len(boxes), -1.0))


class TorchvisionDetector:
    """torchvision's Faster R-CNN MobileNet-V3-Large FPN (COCO), persons scoring above
    ``score`` (default 0.5).

    Parameters
    ----------
    device : where it runs
    weights : a local copy of the ``.pth``; default: fetched once and cached
    state : a state_dict to use instead (tests)
    """

    name = "torchvision"

    def __init__(self, device: str = "cpu", weights: str | os.PathLike | None = None,
                 score: float = TORCHVISION_SCORE, state: dict | None = None,
                 log: Callable[[str], object] = print) -> None:
        import torch
        from torchvision.models import detection

        self.torch = torch
        self.device = torch.device(device)
        self.score = score
        self.model = detection.fasterrcnn_mobilenet_v3_large_fpn(
            weights=None, weights_backbone=None, num_classes=91)
        if state is None:
            state = load_detection_weights(weights, log=log)
        try:
            self.model.load_state_dict(state)
        except (RuntimeError, KeyError) as exc:
            raise DetectorError(f"torchvision detector weights do not fit: {exc}") from exc
        self.model.eval().to(self.device)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        torch = self.torch
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device)
        x = x.permute(2, 0, 1).float().div_(255.0)
        with torch.inference_mode():
            out = self.model([x])[0]
        keep = (out["labels"] == 1) & (out["scores"] >= self.score)  # COCO class 1: person
        xyxy = out["boxes"][keep].cpu().double().numpy()
        boxes = np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], axis=1)
        return _as_dets(boxes, out["scores"][keep].cpu().double().numpy())


def load_detection_weights(weights: str | os.PathLike | None = None,
                           cache_dir: Path | None = None,
                           log: Callable[[str], object] = print) -> dict:
    """The COCO weights of the torchvision detector: ``weights`` when given, else the cached
    copy, else torchvision's download (checked against the sha256 prefix in its name and
    cached). Raises :class:`DetectorError` listing every source tried, as
    :func:`shared.weights.load_pretrained` does."""
    import torch
    from torchvision.models import detection

    from shared.weights import default_cache_dir, download_torchvision_file

    def read(path: Path) -> dict:
        try:
            return torch.load(path, weights_only=True, map_location="cpu")
        except Exception as exc:  # torch raises several types for refused or broken files
            raise DetectorError(f"{path}: refused by torch.load(weights_only=True): "
                                f"{str(exc).splitlines()[0] if str(exc) else exc}") from exc

    if weights is not None:
        path = Path(weights).expanduser()
        if not path.is_file():
            raise DetectorError(f"--detector-weights {path}: no such file")
        return read(path)
    url = detection.FasterRCNN_MobileNet_V3_Large_FPN_Weights.COCO_V1.url
    cache = Path(cache_dir or default_cache_dir()) / url.rsplit("/", 1)[-1]
    if cache.is_file():
        log(f"detector weights from cache {cache}")
        return read(cache)
    try:
        with tempfile.TemporaryDirectory(prefix="delta-det-") as tmp:
            path = download_torchvision_file(url, Path(tmp))
            state = read(path)
            cache.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(OSError):  # no cache is slower, not wrong
                shutil.move(path, cache)
    except DetectorError:
        raise
    except Exception as exc:
        raise DetectorError(
            "could not obtain the torchvision detector's COCO weights; tried:\n"
            f"  - cache {cache}: not present\n"
            f"  - torchvision download: {type(exc).__name__}: {exc}\n"
            "Give --detector-weights PATH (a local copy of "
            f"{url.rsplit('/', 1)[-1]}), or use --detector motion, or --det FILE.") from exc
    log(f"detector weights: torchvision download ok, cached in {cache}")
    return state


def make_detector(name: str, min_person: float | None = None, device: str = "cpu",
                  weights: str | os.PathLike | None = None,
                  log: Callable[[str], object] = print) -> Detector:
    """The detector called ``name`` (one of :data:`DETECTORS`)."""
    if name == "motion":
        return MotionDetector(min_person)
    if name == "hog":
        return HogDetector(min_person)
    if name == "torchvision":
        return TorchvisionDetector(device, weights, log=log)
    raise DetectorError(f"unknown detector {name!r}; one of {', '.join(DETECTORS)}")
