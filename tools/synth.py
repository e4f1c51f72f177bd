"""Deterministic synthetic MOTChallenge sequences for the demo and the tests.

The real benchmarks cannot be shipped, so this module draws a small static-camera "pedestrian"
scene instead: a smooth textured background and ``K`` upright people-like figures, each with its
own clothing pattern so that an appearance descriptor has something to learn. Figures wander with
smooth random walks, bounce off the borders, cross each other (drawn in depth order, ground truth
keeps both), and may walk in late or walk out early. Detections are the ground-truth boxes with
jitter, misses and false positives.

The folder written follows :mod:`tracker_proc.sources.folder`::

    NAME/img1/000001.jpg ...      JPEG, quality 95
    NAME/det/det.txt              frame,-1,x,y,w,h,score,-1,-1,-1
    NAME/gt/gt.txt                frame,id,x,y,w,h,1,-1,-1,-1
    NAME/seqinfo.ini

Boxes are 1-based (``x, y`` = 0-based top-left + 1) and lie inside the image. Everything is a pure
function of the arguments: the same call gives byte-identical files.

Usage::

    python -m tools.synth OUT_DIR [--frames N] [--objects K] [--seed S]
"""

from __future__ import annotations

import argparse
import colorsys
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tracker_proc.boxes import box_iou

FRAME_RATE = 30
JPEG_QUALITY = 95
# A figure is emitted (gt and detections) only while this much of its box is inside the image, so
# that walking in or out does not produce sliver boxes no detector would fire on.
MIN_VISIBLE_FRACTION = 0.25
_GOLDEN = 0.618033988749895


@dataclass
class _Figure:
    """One synthetic person: fixed appearance, size and lifetime, plus its motion state."""

    width: int
    height: int
    template: np.ndarray  # (height, width, 3) float32 BGR
    mask: np.ndarray  # (height, width) bool: where the figure covers the background
    enter: int  # 0-based frame index of its first appearance
    exit: int | None  # 0-based frame index at which it starts walking out, or None
    pos: np.ndarray  # (2,) float64 top-left x, y (0-based, may be outside while entering)
    vel: np.ndarray  # (2,) float64 px / frame
    noise: float  # std of the per-frame velocity kick
    entering: bool = False
    exit_sign: float = 0.0  # set at ``exit``: -1 walks out left, +1 right
    exit_speed: float = 0.0
    dead: bool = False
    # Per 0-based frame while visible: the clipped integer box, and the unclipped top-left the
    # template is pasted at (they differ while walking in or out).
    boxes: dict[int, tuple[int, int, int, int]] = field(default_factory=dict)
    origins: dict[int, tuple[int, int]] = field(default_factory=dict)


def _bgr(h: float, s: float, v: float) -> np.ndarray:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, s, v)
    return np.array([b, g, r], dtype=np.float32) * 255.0


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cell: int, ch: int = 1) -> np.ndarray:
    """Value noise in [0, 1]: a coarse random grid upsampled bicubically to ``(h, w[, ch])``."""
    gh, gw = max(2, h // cell + 2), max(2, w // cell + 2)
    coarse = rng.random((gh, gw, ch), dtype=np.float32)
    out = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(out, 0.0, 1.0).reshape(h, w, ch) if ch > 1 else np.clip(out, 0.0, 1.0)


def _background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A static, fixed-per-seed backdrop: a sky-to-ground gradient with coloured smooth noise.

    Its saturation is kept low so that the figures, not the backdrop, carry the colour.
    """
    top = _bgr(rng.random(), 0.15 + 0.15 * rng.random(), 0.75 + 0.2 * rng.random())
    bottom = _bgr(rng.random(), 0.1 + 0.15 * rng.random(), 0.35 + 0.2 * rng.random())
    t = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    img = (1.0 - t) * top + t * bottom
    img = np.broadcast_to(img, (height, width, 3)).copy()
    # Mostly luminance texture with a little chroma: a busy but not garish scene.
    cell = max(8, width // 8)
    luma = _smooth_noise(rng, height, width, cell=cell)[..., None] - 0.5
    chroma = _smooth_noise(rng, height, width, cell=2 * cell, ch=3) - 0.5
    fine = _smooth_noise(rng, height, width, cell=5)[..., None] - 0.5
    img += 90.0 * luma + 30.0 * chroma + 25.0 * fine
    # A few faint horizontal "pavement" lines give the lower half some structure.
    for _ in range(3):
        y = int(rng.integers(height // 2, height))
        img[y : y + 2] *= 0.9
    return np.clip(img, 0, 255).astype(np.float32)


def _figure_appearance(
    rng: np.random.Generator, width: int, height: int, hue: float
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a person-like template: head blob, patterned torso, plain trousers with a leg gap.

    Returns the ``(height, width, 3)`` float32 BGR template and its boolean coverage mask.
    """
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    head_h = max(4, round(0.17 * height))
    torso_end = round(0.55 * height)

    # Clothing colours: the torso's main hue comes from a golden-ratio spread over objects so
    # that figures stay distinguishable; the others are random but pushed away from it.
    col_a = _bgr(hue, 0.55 + 0.45 * rng.random(), 0.45 + 0.55 * rng.random())
    col_b = _bgr(hue + 0.3 + 0.4 * rng.random(), 0.3 + 0.7 * rng.random(), 0.2 + 0.8 * rng.random())
    col_c = _bgr(rng.random(), 0.2 + 0.6 * rng.random(), 0.15 + 0.6 * rng.random())
    skin = _bgr(0.05 + 0.04 * rng.random(), 0.3 + 0.3 * rng.random(), 0.35 + 0.6 * rng.random())
    hair = _bgr(0.08, 0.5 * rng.random(), 0.05 + 0.4 * rng.random())

    img = np.zeros((height, width, 3), dtype=np.float32)
    mask = np.zeros((height, width), dtype=bool)

    # Torso pattern.
    ty, tx = yy[head_h:torso_end], xx[head_h:torso_end]
    period = max(3.0, float(rng.uniform(0.05, 0.12) * height))
    kind = int(rng.integers(0, 4))
    if kind == 0:  # horizontal stripes
        sel = (ty // period) % 2 == 0
    elif kind == 1:  # vertical stripes
        sel = (tx // (period * 0.7)) % 2 == 0
    elif kind == 2:  # checks
        sel = ((ty // period) + (tx // period)) % 2 == 0
    else:  # blotches
        sel = _smooth_noise(rng, torso_end - head_h, width, cell=max(3, int(period))) > 0.5
    img[head_h:torso_end] = np.where(sel[..., None], col_a, col_b)
    mask[head_h:torso_end] = True

    # Trousers, split into two legs over their lower two thirds, with dark shoes.
    img[torso_end:] = col_c
    mask[torso_end:] = True
    gap = max(1, width // 8)
    split = torso_end + (height - torso_end) // 3
    mid = width // 2
    mask[split:, mid - gap // 2 - gap % 2 : mid + gap // 2] = False
    img[height - max(2, height // 25) :] *= 0.35

    # Head: hair over the top half of an ellipse; narrower than the shoulders.
    cx, ry, rx = (width - 1) / 2.0, head_h / 2.0, 0.24 * width
    head = ((xx - cx) / rx) ** 2 + ((yy - ry) / ry) ** 2 <= 1.0
    img[head] = skin
    img[head & (yy < ry * 0.8)] = hair
    mask |= head

    # Fixed fine texture (fabric, shading) and a side-lit gradient, so patches are not flat.
    img += rng.normal(0.0, 7.0, img.shape).astype(np.float32)
    img *= (0.85 + 0.3 * xx / max(1, width - 1))[..., None]
    return np.clip(img, 0, 255), mask


def _visible_box(
    x: float, y: float, w: int, h: int, width: int, height: int
) -> tuple[int, int, int, int] | None:
    """The 0-based integer box clipped to the image, or None when too little of it shows."""
    x0, y0 = round(x), round(y)
    cx0, cy0 = max(0, x0), max(0, y0)
    cx1, cy1 = min(width, x0 + w), min(height, y0 + h)
    if cx1 <= cx0 or cy1 <= cy0:
        return None
    if (cx1 - cx0) * (cy1 - cy0) < MIN_VISIBLE_FRACTION * w * h:
        return None
    return cx0, cy0, cx1 - cx0, cy1 - cy0


def _make_figures(
    rng: np.random.Generator, num_frames: int, num_objects: int, width: int, height: int
) -> list[_Figure]:
    """Sizes, looks, lifetimes and starting states of all figures.

    Figures 0 and 1 are put on a collision course so that every sequence has a crossing; with
    three or more figures the last walks in late, and with four or more the one before it walks
    out early, so that births and deaths are exercised too.
    """
    scale = min(width / 480.0, height / 320.0)
    max_speed = 3.5 * scale
    figs: list[_Figure] = []
    hue0 = rng.random()
    for i in range(num_objects):
        h = min(max(10, round(rng.uniform(60.0, 120.0) * scale)), height - 2)
        w = int(np.clip(round(h / 2.5 * rng.uniform(0.9, 1.1)), 4, width - 2))
        template, mask = _figure_appearance(rng, w, h, hue0 + i * _GOLDEN)

        enter, exit_, entering = 0, None, False
        if i >= 2:
            must_leave = i == num_objects - 2 and num_objects >= 4
            late = i == num_objects - 1 or (rng.random() < 0.25 and not must_leave)
            leaves = must_leave or rng.random() < 0.25
            if late and num_frames >= 8:
                enter, entering = int(rng.integers(1, max(2, num_frames // 2))), True
            elif leaves and num_frames >= 8:
                exit_ = int(rng.integers(num_frames // 5, num_frames // 3 + 1))

        if i < 2:
            # Collision course: opposite thirds, same centre height, speeds chosen to meet
            # around mid-sequence (never slower than 1 px/frame so long sequences still cross).
            cy = rng.uniform(0.35, 0.65) * height
            cx = (0.3 if i == 0 else 0.7) * width
            speed = float(np.clip(0.4 * width / max(1, num_frames), scale, max_speed))
            if i == 1:
                cy = figs[0].pos[1] + figs[0].height / 2.0 + rng.uniform(-0.1, 0.1) * h
            pos = np.array([cx - w / 2.0, np.clip(cy - h / 2.0, 0, height - h)])
            vel = np.array([speed if i == 0 else -speed, 0.0])
            noise = 0.08 * scale
        elif entering:
            from_left = rng.random() < 0.5
            x = -0.85 * w if from_left else width - 0.15 * w
            pos = np.array([x, rng.uniform(0, height - h)])
            vel = np.array([rng.uniform(1.5, 3.0) * scale * (1 if from_left else -1), 0.0])
            noise = 0.3 * scale
        else:
            pos = np.array([rng.uniform(0, width - w), rng.uniform(0, height - h)])
            vel = rng.normal(0.0, 1.5 * scale, 2)
            noise = 0.3 * scale
        figs.append(_Figure(w, h, template, mask, enter, exit_, pos, vel, noise, entering))
    return figs


def _simulate(
    rng: np.random.Generator, figs: list[_Figure], num_frames: int, width: int, height: int
) -> None:
    """Step every figure through the sequence, filling ``fig.boxes`` (0-based frame -> box)."""
    scale = min(width / 480.0, height / 320.0)
    max_speed = 3.5 * scale
    for t in range(num_frames):
        for f in figs:
            if t < f.enter or f.dead:
                continue
            box = _visible_box(float(f.pos[0]), float(f.pos[1]), f.width, f.height, width, height)
            if box is not None:
                f.boxes[t] = box
                f.origins[t] = (round(float(f.pos[0])), round(float(f.pos[1])))
            leaving = f.exit is not None and t >= f.exit
            if leaving and f.exit_sign == 0.0:
                # Head for the nearer side, fast enough to be gone a few frames before the end
                # (starting in the first third, that needs at most a jog: < 8 px/frame at 480).
                left = f.pos[0] + f.width / 2.0 < width / 2.0
                dist = f.pos[0] + f.width if left else width - f.pos[0]
                f.exit_sign = -1.0 if left else 1.0
                f.exit_speed = float(np.clip(dist / max(1, num_frames - t - 4),
                                             2.0 * scale, 8.0 * scale))

            # Random walk with mild drag; vertical motion damped since walkers mostly go sideways.
            f.vel += rng.normal(0.0, f.noise, 2) * (1.0, 0.6)
            f.vel *= (0.99, 0.95)
            sp = float(np.hypot(*f.vel))
            if sp > max_speed:
                f.vel *= max_speed / sp
            # Keep heading in or out, and fast enough to finish doing so.
            if f.entering:
                f.vel[0] = (1.0 if f.pos[0] < 0 else -1.0) * max(abs(f.vel[0]), 1.5 * scale)
            elif leaving:
                f.vel[0] = f.exit_sign * max(abs(f.vel[0]), f.exit_speed)
            f.pos += f.vel

            if f.entering and 0 <= f.pos[0] <= width - f.width:
                f.entering = False
            if leaving and (f.pos[0] + f.width <= 0 or f.pos[0] >= width):
                f.dead = True
            # Bounce off the borders (x only once fully inside and not walking out).
            axes = (1,) if (f.entering or leaving) else (0, 1)
            for a in axes:
                lim = (width - f.width) if a == 0 else (height - f.height)
                if f.pos[a] < 0:
                    f.pos[a], f.vel[a] = -f.pos[a], abs(f.vel[a])
                elif f.pos[a] > lim:
                    f.pos[a], f.vel[a] = 2 * lim - f.pos[a], -abs(f.vel[a])
                f.pos[a] = float(np.clip(f.pos[a], 0, max(0, lim)))


def _render(
    rng: np.random.Generator, bg: np.ndarray, figs: list[_Figure], t: int
) -> np.ndarray:
    """Frame ``t`` as uint8 BGR: figures pasted far-to-near (by bottom edge) over the backdrop."""
    height, width = bg.shape[:2]
    frame = bg.copy()
    present = [f for f in figs if t in f.boxes]
    for f in sorted(present, key=lambda f: (f.boxes[t][1] + f.boxes[t][3], f.height)):
        x0, y0 = f.origins[t]
        # Source window of the template that lands inside the image.
        sx0, sy0 = max(0, -x0), max(0, -y0)
        sx1, sy1 = min(f.width, width - x0), min(f.height, height - y0)
        patch = f.template[sy0:sy1, sx0:sx1] * float(1.0 + np.clip(rng.normal(0, 0.04), -0.1, 0.1))
        m = f.mask[sy0:sy1, sx0:sx1]
        region = frame[y0 + sy0 : y0 + sy1, x0 + sx0 : x0 + sx1]
        region[m] = patch[m]
    return np.clip(frame, 0, 255).astype(np.uint8)


def _detections(
    rng: np.random.Generator,
    gt: list[tuple[int, int, int, int]],
    width: int,
    height: int,
    min_h: float,
    max_h: float,
    det_miss_rate: float,
    false_positive_rate: float,
    box_jitter: float,
) -> list[tuple[float, float, float, float, float]]:
    """One frame's detections as 0-based ``(x, y, w, h, score)``.

    Each gt box is missed with ``det_miss_rate``; otherwise its edges are jittered and it scores
    0.7-1. Each gt box also spawns, with ``false_positive_rate``, a spurious person-sized box on the
    background (away from the gt) scoring 0.5-0.8, so false positives score lower on average as
    with real detectors.
    """
    out: list[tuple[float, float, float, float, float]] = []

    def clip(x: float, y: float, w: float, h: float) -> tuple[float, float, float, float]:
        x0, y0 = max(0.0, x), max(0.0, y)
        x1, y1 = min(float(width), x + w), min(float(height), y + h)
        return x0, y0, max(2.0, x1 - x0), max(2.0, y1 - y0)

    for x, y, w, h in gt:
        if rng.random() < det_miss_rate:
            continue
        j = rng.normal(0.0, box_jitter, 4)
        bx, by, bw, bh = clip(x + j[0], y + j[1], w + j[2], h + j[3])
        # max(2, ...) in clip may push a box at the far edge out by a hair; pull it back.
        bx, by = min(bx, width - bw), min(by, height - bh)
        out.append((bx, by, bw, bh, float(rng.uniform(0.7, 1.0))))
    for _ in range(int(rng.binomial(len(gt), false_positive_rate)) if gt else 0):
        for _try in range(10):
            h = float(np.clip(rng.uniform(min_h, max_h), 4, height))
            w = min(float(width), h / 2.5 * float(rng.uniform(0.8, 1.2)))
            box = (float(rng.uniform(0, width - w)), float(rng.uniform(0, height - h)), w, h)
            if (box_iou(box, gt) < 0.1).all():
                out.append((*box, float(rng.uniform(0.5, 0.8))))
                break
    return out


def make_sequence(
    out_dir: str | os.PathLike,
    name: str = "SYNTH-01",
    num_frames: int = 60,
    num_objects: int = 5,
    width: int = 480,
    height: int = 320,
    seed: int = 0,
    det_miss_rate: float = 0.05,
    false_positive_rate: float = 0.05,
    box_jitter: float = 2.0,
) -> Path:
    """Write a synthetic MOTChallenge sequence and return its folder ``out_dir / name``.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Parent folder; created if needed.
    name : str
        Sequence name: the folder name and ``seqinfo.ini``'s ``name``.
    num_frames : int
        Number of frames (>= 1).
    num_objects : int
        Number of figures over the whole sequence (>= 0); some may enter late or leave early.
    width, height : int
        Image size in pixels (>= 64 each); figure heights (60-120 px at 480x320) scale with it.
    seed : int
        Seed of everything random: same arguments give byte-identical files.
    det_miss_rate : float
        Probability in [0, 1] that a visible figure gets no detection in a frame.
    false_positive_rate : float
        Expected false positives per visible figure per frame, in [0, 1].
    box_jitter : float
        Std in pixels of the noise added to each detection's x, y, w and h (>= 0).

    Returns
    -------
    Path
        The sequence folder, loadable with :func:`tracker_proc.sources.folder.load_sequence`.

    Raises
    ------
    ValueError
        On an argument out of range.
    """
    if num_frames < 1 or num_objects < 0 or width < 64 or height < 64:
        raise ValueError(
            f"need num_frames >= 1, num_objects >= 0, width and height >= 64; got "
            f"{num_frames}, {num_objects}, {width}x{height}"
        )
    for label, rate in (("det_miss_rate", det_miss_rate),
                        ("false_positive_rate", false_positive_rate)):
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"{label} must be in [0, 1], got {rate}")
    if box_jitter < 0:
        raise ValueError(f"box_jitter must be >= 0, got {box_jitter}")

    # Independent streams, so that e.g. changing det_miss_rate leaves the images unchanged.
    bg_ss, fig_ss, walk_ss, light_ss, det_ss = np.random.SeedSequence(seed).spawn(5)
    bg = _background(np.random.default_rng(bg_ss), width, height)
    figs = _make_figures(np.random.default_rng(fig_ss), num_frames, num_objects, width, height)
    _simulate(np.random.default_rng(walk_ss), figs, num_frames, width, height)

    root = Path(out_dir) / name
    img_dir = root / "img1"
    for sub in (img_dir, root / "det", root / "gt"):
        sub.mkdir(parents=True, exist_ok=True)
    for stale in img_dir.glob("*.jpg"):  # a rerun with fewer frames must not leave extras
        stale.unlink()

    light_rng, det_rng = np.random.default_rng(light_ss), np.random.default_rng(det_ss)
    scale = min(width / 480.0, height / 320.0)
    det_lines: list[str] = []
    gt_lines: list[str] = []
    for t in range(num_frames):
        frame = _render(light_rng, bg, figs, t)
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"cv2.imencode failed on frame {t + 1}")
        (img_dir / f"{t + 1:06d}.jpg").write_bytes(buf.tobytes())

        gt = [(i + 1, f.boxes[t]) for i, f in enumerate(figs) if t in f.boxes]
        for oid, (x, y, w, h) in gt:
            gt_lines.append(f"{t + 1},{oid},{x + 1},{y + 1},{w},{h},1,-1,-1,-1\n")
        dets = _detections(det_rng, [b for _, b in gt], width, height, 60 * scale,
                           120 * scale, det_miss_rate, false_positive_rate, box_jitter)
        for x, y, w, h, s in dets:
            det_lines.append(
                f"{t + 1},-1,{x + 1:.2f},{y + 1:.2f},{w:.2f},{h:.2f},{s:.3f},-1,-1,-1\n"
            )

    (root / "det" / "det.txt").write_text("".join(det_lines))
    (root / "gt" / "gt.txt").write_text("".join(gt_lines))
    (root / "seqinfo.ini").write_text(
        "[Sequence]\n"
        f"name={name}\n"
        "imDir=img1\n"
        f"frameRate={FRAME_RATE}\n"
        f"seqLength={num_frames}\n"
        f"imWidth={width}\n"
        f"imHeight={height}\n"
        "imExt=.jpg\n"
    )
    return root


def main(argv: list[str] | None = None) -> int:
    """CLI: write one synthetic sequence and print its folder."""
    p = argparse.ArgumentParser(prog="python -m tools.synth", description=__doc__.splitlines()[0])
    p.add_argument("out_dir", metavar="OUT_DIR", help="parent folder of the sequence")
    p.add_argument("--name", default="SYNTH-01", help="sequence name (default: %(default)s)")
    p.add_argument("--frames", type=int, default=60, help="number of frames (default: %(default)s)")
    p.add_argument("--objects", type=int, default=5,
                   help="number of figures (default: %(default)s)")
    p.add_argument("--width", type=int, default=480, help="image width (default: %(default)s)")
    p.add_argument("--height", type=int, default=320, help="image height (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    args = p.parse_args(argv)
    try:
        root = make_sequence(args.out_dir, name=args.name, num_frames=args.frames,
                             num_objects=args.objects, width=args.width, height=args.height,
                             seed=args.seed)
    except ValueError as exc:
        p.error(str(exc))
    print(root)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
