#!/usr/bin/env python3
"""A stand-alone tracker that talks to a DELTA learner, written from ``docs/PROTOCOL.md`` alone.

It shares no code with the project (only the standard library, zmq, msgpack, numpy and cv2), so
it doubles as a check that the protocol document is enough to write a client. It:

* reads a MOTChallenge folder (``img1/``, ``det/det.txt``, optional ``seqinfo.ini``),
* says ``hello`` and ``seq_start``, then streams every frame's patches to the learner,
* asks the learner's descriptor service (``describe``) for the descriptors of each frame's
  detections, so it always uses the newest weights without running a CNN itself,
* associates detections with tracks by ``0.5 * (1 - IoU) + 0.5 * cosine distance`` solved
  with a small Hungarian algorithm, gated, with one-miss tolerance,
* writes MOT results and prints one JSON summary line; a run that fails midway (an unreadable
  frame, a silent learner) writes what it tracked beside ``--out`` as ``STEM.partial.txt``
  (``results.txt``: ``results.partial.txt``) and says so.

Usage::

    python examples/external_tracker.py --seq DIR --endpoint EP --out FILE [--max-frames N]
        [--curve-server-key FILE --curve-client-secret FILE]

A learner on another machine speaks only ZeroMQ CURVE (PROTOCOL.md, "Security"): give its public
key and this client's secret key, ZeroMQ certificate files as ``python -m learner_proc keygen``
writes them, the client's public key being in the learner's allow-list.

Exit status: 0 done, 2 bad input, 3 the learner refused something, went silent or broke the
protocol.
"""

from __future__ import annotations

import argparse
import configparser
import contextlib
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import msgpack
import numpy as np
import zmq
import zmq.auth

PROTOCOL_VERSION = 1
# Patch side and normalisation each model takes (PROTOCOL.md, "Handshake"); hello must match.
MODELS = {"alexnet3": (227, "imagenet"), "vgg16": (224, "imagenet")}
WEIGHT_DTYPES = {"<f4", "<f2", "<f8", "<i8", "<i4", "|u1", "<u2"}
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp")


class LearnerError(RuntimeError):
    """The learner refused a message, did not answer in time, or broke the protocol."""


# ------------------------------------------------------------------------------------ wire


def state_digest(tensors: dict[str, np.ndarray]) -> str:
    """PROTOCOL.md, "Digest": SHA-256 over name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        # Python's repr of the shape tuple: "()", "(64,)", "(64, 3, 11, 11)".
        dims = [str(d) for d in arr.shape]
        shape = f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"
        h.update(name.encode("utf-8"))
        h.update(b"\0" + arr.dtype.str.encode("ascii") + b"\0")
        h.update(shape.encode("ascii") + b"\0")
        h.update(arr.tobytes(order="C"))
    return h.hexdigest()


def _unique_keys(pairs: list[tuple]) -> dict:
    """PROTOCOL.md, "Framing": a map that holds a key twice has no meaning; do not act on it."""
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("a map holds the same key twice")
    return out


@dataclass
class WeightsInfo:
    version: int
    digest: str
    tensors: dict[str, np.ndarray] = field(repr=False)


class Learner:
    """One DEALER connection to the learner's ROUTER, and everything it has told us so far.

    Every receive goes through :meth:`_take`, whatever we are waiting for, so pushed weights,
    acks, descriptors and errors may arrive in any interleaving.
    """

    def __init__(self, endpoint: str, stream: str, timeout: float,
                 curve: tuple[bytes, bytes, bytes] | None = None) -> None:
        self.endpoint, self.stream, self.timeout = endpoint, stream, timeout
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        if curve is not None:  # before connect: the handshake is made when connecting
            (self.sock.curve_serverkey, self.sock.curve_publickey,
             self.sock.curve_secretkey) = curve
        self.sock.connect(endpoint)
        self.welcome: dict | None = None
        self.acks: dict[tuple[str, int], int] = {}
        self.replies: dict[int, tuple[int, np.ndarray]] = {}
        self.seq_done: dict | None = None
        self.weights: WeightsInfo | None = None  # the newest weights received
        self.weights_received = 0
        self.versions: set[int] = set()  # every model version any message named
        self.digests: set[str] = set()  # digest of every weights message received
        self.latest_version = 0
        self._request = 0

    # -- sending

    def send(self, fields: dict, *buffers: np.ndarray) -> None:
        header = msgpack.packb({"v": PROTOCOL_VERSION, **fields}, use_bin_type=True)
        self.sock.send_multipart([header, *(np.ascontiguousarray(b) for b in buffers)])

    # -- receiving

    def _saw_version(self, version: int) -> None:
        self.versions.add(version)
        self.latest_version = max(self.latest_version, version)

    def _take(self, parts: list[bytes]) -> None:
        try:
            h = msgpack.unpackb(parts[0], raw=False, object_pairs_hook=_unique_keys)
        except Exception as exc:
            raise LearnerError(
                f"the learner sent a header that is not valid msgpack: {exc}") from None
        if not isinstance(h, dict) or h.get("v") != PROTOCOL_VERSION:
            raise LearnerError(f"the learner speaks another protocol: {str(h)[:80]}")
        try:
            self._dispatch(h, parts[1:])
        except (KeyError, TypeError, ValueError) as exc:
            raise LearnerError(f"the learner sent a malformed {h.get('type')!r} message: "
                               f"{type(exc).__name__}: {exc}") from None

    def _dispatch(self, h: dict, rest: list[bytes]) -> None:
        kind = h.get("type")
        if kind == "weights":
            self._take_weights(h, rest)
        elif kind == "ack":
            self.acks[(h["seq"], h["frame"])] = h["model_version"]
            self._saw_version(h["model_version"])
        elif kind == "descriptors":
            count, dim = h["count"], h["dim"]
            if len(rest) != 1 or len(rest[0]) != count * dim * 4:
                raise LearnerError(f"descriptors: expected one buffer of {count}x{dim} float32")
            d = np.frombuffer(rest[0], dtype="<f4").reshape(count, dim)
            self.replies[h["request"]] = (h["model_version"], d)
            self._saw_version(h["model_version"])
        elif kind == "welcome":
            self.welcome = h
            self._saw_version(h["model_version"])
        elif kind == "seq_done":
            self.seq_done = h
            self._saw_version(h["model_version"])
        elif kind == "error":
            about = h.get("about") or "a message"
            raise LearnerError(f"the learner refused {about} ({h.get('code')}): {h.get('message')}")
        else:  # a newer learner may add messages we do not know; they are safe to skip
            print(f"external_tracker: ignoring unknown message {kind!r}", file=sys.stderr)

    def _take_weights(self, h: dict, parts: list[bytes]) -> None:
        specs = h["tensors"]
        if len(specs) != len(parts):
            raise LearnerError(f"weights: {len(specs)} tensors announced, {len(parts)} sent")
        tensors = {}
        for spec, part in zip(specs, parts, strict=True):
            if spec["dtype"] not in WEIGHT_DTYPES:
                raise LearnerError(f"weights: unsupported dtype {spec['dtype']!r}")
            arr = np.frombuffer(part, dtype=np.dtype(spec["dtype"]))
            tensors[spec["name"]] = arr.reshape(spec["shape"])
        if state_digest(tensors) != h["digest"]:
            raise LearnerError(f"weights version {h['version']}: digest does not match")
        self.weights_received += 1
        self.digests.add(h["digest"])
        self._saw_version(h["version"])
        if self.weights is None or h["version"] >= self.weights.version:
            self.weights = WeightsInfo(h["version"], h["digest"], tensors)

    def wait(self, ready, what: str) -> None:
        """Take in messages until ``ready()``; :class:`LearnerError` after ``timeout`` s."""
        deadline = time.monotonic() + self.timeout
        while not ready():
            left = deadline - time.monotonic()
            if left <= 0:
                raise LearnerError(f"no {what} from the learner at {self.endpoint} within "
                                   f"{self.timeout:g} s (is it running?)")
            if self.sock.poll(int(min(left, 1.0) * 1000) + 1, zmq.POLLIN):
                self._take(self.sock.recv_multipart())

    # -- calls

    def hello(self, model: str, learn: bool) -> dict:
        side, norm = MODELS[model]
        self.send({"type": "hello", "stream": self.stream, "model": model, "patch_size": side,
                   "norm": norm, "learn": learn, "weights": True})
        self.wait(lambda: self.welcome is not None, "welcome")
        return self.welcome

    def seq_start(self, seq: str) -> None:
        self.send({"type": "seq_start", "stream": self.stream, "seq": seq, "reset": True})
        self.wait(lambda: (seq, 0) in self.acks, "ack of seq_start")

    def frame(self, seq: str, frame: int, boxes: np.ndarray, patches: np.ndarray) -> int:
        """Send one frame and wait for its ack; returns the model version the ack names."""
        side = patches.shape[1] if len(patches) else 0
        self.send({"type": "frame", "stream": self.stream, "seq": seq, "frame": frame,
                   "count": len(patches), "patch_size": side,
                   "boxes": [float(v) for v in boxes.reshape(-1)]}, patches)
        self.wait(lambda: (seq, frame) in self.acks, f"ack of frame {frame}")
        return self.acks.pop((seq, frame))

    def describe(self, patches: np.ndarray) -> tuple[int, np.ndarray]:
        """Descriptors of ``patches`` with the learner's current weights, and their version."""
        self._request += 1
        request = self._request
        self.send({"type": "describe", "stream": self.stream, "request": request,
                   "count": len(patches), "patch_size": patches.shape[1]}, patches)
        self.wait(lambda: request in self.replies, f"descriptors for request {request}")
        return self.replies.pop(request)

    def seq_end(self, seq: str, frames: int) -> dict:
        self.seq_done = None
        self.send({"type": "seq_end", "stream": self.stream, "seq": seq, "frames": frames})
        self.wait(lambda: self.seq_done is not None, "seq_done")
        return self.seq_done

    def close(self, said_hello: bool, clean: bool) -> None:
        """Say bye (if hello was said) and close; waits up to 2 s for bye to leave when the
        run ended cleanly, drops whatever is queued otherwise."""
        if said_hello:
            with contextlib.suppress(zmq.ZMQError):
                self.send({"type": "bye", "stream": self.stream})
        self.sock.close(linger=2000 if clean else 0)
        self.ctx.term()


def curve_keys(server_key: str, client_secret: str) -> tuple[bytes, bytes, bytes]:
    """``(server public, client public, client secret)`` from ZeroMQ certificate files."""
    keys = []
    for path, secret in ((server_key, False), (client_secret, True)):
        try:
            public, secret_key = zmq.auth.load_certificate(path)
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not a ZeroMQ certificate ({exc})") from None
        if len(public or b"") != 40 or (secret and len(secret_key or b"") != 40):
            raise ValueError(f"{path}: holds no CURVE {'secret' if secret else 'public'} key")
        keys += [public, secret_key] if secret else [public]
    return keys[0], keys[1], keys[2]


# ------------------------------------------------------------------------------- sequence


def read_sequence(root: Path) -> tuple[str, list[tuple[int, Path]], dict[int, np.ndarray]]:
    """Name, ``(frame, image path)`` in order, and frame -> ``(N, 4)`` 1-based x, y, w, h."""
    det_path = root / "det" / "det.txt"
    if not det_path.is_file():
        raise ValueError(f"{root}: no det/det.txt")
    name, im_dir, im_ext, length = root.name, "img1", None, 0
    ini = root / "seqinfo.ini"
    if ini.is_file():
        cp = configparser.ConfigParser()
        cp.read(ini)
        if cp.has_section("Sequence"):
            sec = cp["Sequence"]
            name = sec.get("name", name)
            im_dir = sec.get("imDir", im_dir)
            im_ext = sec.get("imExt")
            length = int(sec.get("seqLength", "0"))
    img_root = root / im_dir
    if length > 0 and im_ext:
        images = [(f, img_root / f"{f:06d}{im_ext}") for f in range(1, length + 1)]
    else:
        found = sorted(p for p in img_root.glob("*") if p.suffix.lower() in IMAGE_EXTS)
        for p in found:
            if not p.stem.isdigit():
                raise ValueError(f"{p}: an image name must be its frame number (000001"
                                 f"{p.suffix}), or seqinfo.ini must give seqLength and imExt")
        images = [(int(p.stem), p) for p in found]
    if not images:
        raise ValueError(f"{img_root}: no images")
    dets: dict[int, list[list[float]]] = {}
    for lineno, line in enumerate(det_path.read_text().splitlines(), start=1):
        cols = [c for c in line.replace(" ", ",").split(",") if c.strip()]
        if not cols:
            continue
        try:
            values = [float(c) for c in cols]
        except ValueError:
            raise ValueError(f"{det_path}:{lineno}: not a detection line: {line[:60]!r}") from None
        if len(values) < 6:
            raise ValueError(f"{det_path}:{lineno}: {len(values)} columns, a detection needs 6 "
                             f"(frame, id, x, y, w, h): {line[:60]!r}")
        if not all(math.isfinite(v) for v in values[:6]) or values[0] != int(values[0]):
            raise ValueError(f"{det_path}:{lineno}: the frame must be a whole number and the box "
                             f"finite: {line[:60]!r}")
        dets.setdefault(int(values[0]), []).append(values[2:6])
    return name, images, {f: np.asarray(b, dtype=np.float64) for f, b in dets.items()}


def crop(image: np.ndarray, boxes: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """PROTOCOL.md, "Patches": 1-based boxes clipped to the image, empty ones skipped, each
    resized to ``side x side`` with bilinear interpolation. Returns patches and kept indices."""
    height, width = image.shape[:2]
    patches, kept = [], []
    for i, (x, y, w, h) in enumerate(boxes):
        x0, y0 = max(0, int(np.floor(x - 1.0))), max(0, int(np.floor(y - 1.0)))
        x1 = min(width, int(np.ceil(x - 1.0 + w)))
        y1 = min(height, int(np.ceil(y - 1.0 + h)))
        if x1 <= x0 or y1 <= y0:
            continue
        patches.append(cv2.resize(image[y0:y1, x0:x1], (side, side),
                                  interpolation=cv2.INTER_LINEAR))
        kept.append(i)
    if not patches:
        return np.zeros((0, side, side, 3), np.uint8), np.zeros(0, np.int64)
    return np.stack(patches), np.asarray(kept, np.int64)


# ---------------------------------------------------------------------------- association


def hungarian(cost: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost assignment of a rectangular matrix (Kuhn-Munkres with potentials, O(n^2 m)).

    Returns ``min(rows, cols)`` pairs ``(row, col)`` sorted by row.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.size == 0:
        return []
    flip = cost.shape[0] > cost.shape[1]
    c = cost.T if flip else cost
    n, m = c.shape
    u, v = np.zeros(n + 1), np.zeros(m + 1)
    owner = np.zeros(m + 1, dtype=np.int64)  # owner[j]: 1-based row holding column j (0: none)
    way = np.zeros(m + 1, dtype=np.int64)
    for i in range(1, n + 1):
        owner[0], j0 = i, 0
        minv = np.full(m + 1, np.inf)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = owner[j0]
            free = ~used[1:]
            reduced = c[i0 - 1] - u[i0] - v[1:]
            better = free & (reduced < minv[1:])
            minv[1:][better] = reduced[better]
            way[1:][better] = j0
            masked = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(masked)) + 1
            delta = masked[j1 - 1]
            u[owner[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if owner[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            owner[j0] = owner[j1]
            j0 = j1
    pairs = [(int(owner[j]) - 1, j - 1) for j in range(1, m + 1) if owner[j]]
    if flip:
        pairs = [(col, row) for row, col in pairs]
    return sorted(pairs)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of ``x, y, w, h`` boxes ``a`` (M, 4) and ``b`` (N, 4)."""
    ax0, ay0, ax1, ay1 = a[:, 0:1], a[:, 1:2], a[:, 0:1] + a[:, 2:3], a[:, 1:2] + a[:, 3:4]
    bx0, by0, bx1, by1 = b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = np.clip(np.minimum(ax1, bx1) - np.maximum(ax0, bx0), 0, None)
    ih = np.clip(np.minimum(ay1, by1) - np.maximum(ay0, by0), 0, None)
    inter = iw * ih
    union = a[:, 2:3] * a[:, 3:4] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


@dataclass
class Track:
    track_id: int
    box: np.ndarray
    patch: np.ndarray
    descriptor: np.ndarray
    version: int  # model version that computed ``descriptor``
    misses: int = 0
    rows: list[tuple[int, float, float, float, float]] = field(default_factory=list)


class Tracker:
    def __init__(self, max_cost: float, max_misses: int = 1) -> None:
        self.max_cost, self.max_misses = max_cost, max_misses
        self.live: list[Track] = []
        self.ended: list[Track] = []
        self.next_id = 1

    def update(self, frame: int, boxes: np.ndarray, patches: np.ndarray, desc: np.ndarray,
               version: int) -> None:
        matched_t, matched_d = set(), set()
        if self.live and len(boxes):
            t_desc = np.stack([t.descriptor for t in self.live]).astype(np.float64)
            cos = np.clip(1.0 - t_desc @ desc.astype(np.float64).T, 0.0, 2.0)
            cost = 0.5 * (1.0 - iou(np.stack([t.box for t in self.live]), boxes)) + 0.5 * cos
            for t, d in hungarian(cost):
                if cost[t, d] <= self.max_cost:  # gate after the optimal assignment
                    matched_t.add(t)
                    matched_d.add(d)
                    self._extend(self.live[t], frame, boxes[d], patches[d], desc[d], version)
        survivors = []
        for i, track in enumerate(self.live):
            if i not in matched_t:
                track.misses += 1
                if track.misses > self.max_misses:
                    self.ended.append(track)
                    continue
            survivors.append(track)
        for d in range(len(boxes)):
            if d not in matched_d:
                track = Track(self.next_id, boxes[d], patches[d], desc[d], version)
                self.next_id += 1
                self._extend(track, frame, boxes[d], patches[d], desc[d], version)
                survivors.append(track)
        self.live = survivors

    @staticmethod
    def _extend(track: Track, frame: int, box, patch, descriptor, version: int) -> None:
        track.box, track.patch, track.descriptor, track.version = box, patch, descriptor, version
        track.misses = 0
        track.rows.append((frame, *(float(v) for v in box)))

    def results(self, min_length: int) -> list[tuple]:
        rows = []
        for track in self.ended + self.live:
            if len(track.rows) >= min_length:
                rows += [(f, track.track_id, x, y, w, h) for f, x, y, w, h in track.rows]
        return sorted(rows)


def describe_frame(learner: Learner, tracker: Tracker, patches: np.ndarray,
                   ) -> tuple[int, np.ndarray]:
    """Descriptors of this frame's patches from the same model version as every live track's.

    Tracks whose descriptor came from an older version are described again in the same request
    (from their last patch), so detections and tracks are always compared in one space; should
    the learner move on between two requests, it is asked once more.
    """
    n = len(patches)
    for _ in range(4):
        stale = [t for t in tracker.live if t.version != learner.latest_version]
        batch = np.concatenate([patches, *(t.patch[None] for t in stale)]) if stale else patches
        version, desc = learner.describe(batch)
        for track, d in zip(stale, desc[n:], strict=True):
            track.descriptor, track.version = d, version
        if all(t.version == version for t in tracker.live):
            break
    return version, desc[:n]


# ------------------------------------------------------------------------------------ main


def write_results(path: Path, rows: list[tuple]) -> None:
    """MOT rows, written whole or not at all (a temporary file renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        for f, i, x, y, w, h in rows:
            fh.write(f"{f},{i},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,-1,-1,-1\n")
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> dict:
    name, images, dets = read_sequence(Path(args.seq))
    if args.max_frames is not None:
        images = images[:args.max_frames]
    curve = None
    if args.curve_server_key or args.curve_client_secret:
        if not (args.curve_server_key and args.curve_client_secret):
            raise ValueError("--curve-server-key and --curve-client-secret go together")
        curve = curve_keys(args.curve_server_key, args.curve_client_secret)
    learner = Learner(args.endpoint, args.stream, args.timeout, curve)
    tracker = Tracker(args.max_cost)
    out = Path(args.out)
    said_hello = clean = False
    last = 0  # the last frame tracked
    start = time.perf_counter()
    try:
        welcome = learner.hello(args.model, learn=not args.no_learning)
        said_hello = True
        side = welcome["patch_size"]
        learner.seq_start(name)
        n_dets = 0
        for frame, path in images:
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{path}: missing or unreadable")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            boxes = dets.get(frame, np.zeros((0, 4)))
            patches, kept = crop(rgb, boxes, side)
            boxes = boxes[kept]
            n_dets += len(boxes)
            learner.frame(name, frame, boxes, patches)
            if len(patches):
                version, desc = describe_frame(learner, tracker, patches)
            else:
                version, desc = learner.latest_version, np.zeros((0, 0), np.float32)
            tracker.update(frame, boxes, patches, desc, version)
            last = frame
        done = learner.seq_end(name, len(images))
        clean = True
    except BaseException:  # keep what was tracked; the error itself is reported by main
        if last:
            partial = out.with_name(f"{out.stem}.partial.txt")
            with contextlib.suppress(OSError):
                write_results(partial, tracker.results(args.min_length))
                print(f"external_tracker: {name}: stopped after frame {last}; what was tracked "
                      f"is in {partial}", file=sys.stderr)
        raise
    finally:
        learner.close(said_hello, clean)
    rows = tracker.results(args.min_length)
    write_results(out, rows)
    return {
        "sequence": name, "frames": len(images), "detections": n_dets,
        "tracks": len({r[1] for r in rows}), "rows": len(rows),
        "model_versions": sorted(learner.versions),
        "weight_digests": sorted(learner.digests),
        "weights_received": learner.weights_received,
        "latest_weights_version": learner.weights.version if learner.weights else None,
        "learner_batches": done.get("batches"), "learner_triplets": done.get("triplets"),
        "seconds": round(time.perf_counter() - start, 2), "results": str(out),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, help="MOTChallenge sequence folder")
    p.add_argument("--endpoint", required=True, help="the learner's endpoint, e.g. tcp://host:5555")
    p.add_argument("--out", required=True, help="MOT results file to write")
    p.add_argument("--max-frames", type=int, default=None, metavar="N")
    p.add_argument("--model", default="alexnet3", choices=sorted(MODELS))
    p.add_argument("--stream", default=f"external-{os.getpid()}", help="stream id to announce")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="seconds to wait for any one answer from the learner")
    p.add_argument("--max-cost", type=float, default=0.5, help="association gate")
    p.add_argument("--min-length", type=int, default=3, help="shorter tracks are not written")
    p.add_argument("--no-learning", action="store_true", help="hello with learn=false")
    p.add_argument("--curve-server-key", metavar="FILE",
                   help="the learner's CURVE public key (server.key); with --curve-client-secret")
    p.add_argument("--curve-client-secret", metavar="FILE",
                   help="this client's CURVE key pair (NAME.key_secret)")
    args = p.parse_args(argv)
    try:
        summary = run(args)
    except (ValueError, OSError, zmq.ZMQError) as exc:
        print(f"external_tracker: error: {exc}", file=sys.stderr)
        return 2
    except LearnerError as exc:
        print(f"external_tracker: error: {exc}", file=sys.stderr)
        return 3
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
