"""The DELTA wire protocol: message types, their encoding, validation and versioning.

Both processes, and any external tracker, speak this over one ZeroMQ ROUTER (learner, binds) /
DEALER (each tracker, connects) pair. Every message is a multipart ZeroMQ message whose first part
is a msgpack map (the *header*) and whose further parts are raw little-endian buffers. Nothing on
the wire is ever pickled. ``docs/PROTOCOL.md`` is the normative description; this module is its
reference implementation and must stay in step with it.

Decoding is strict: :func:`decode` either returns a typed message or raises
:class:`ProtocolError` saying what is wrong, so a bad message can be answered and dropped without
touching any state.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from shared.digest import state_digest

PROTOCOL_VERSION = 1

# Limits a peer may rely on; anything beyond them is refused with an error, not processed.
MAX_HEADER_BYTES = 1 << 20
MAX_PATCHES = 512
MAX_PATCH_SIDE = 512
MAX_TENSORS = 64
MAX_TENSOR_BYTES = 1 << 28
MAX_NAME_LEN = 128

# Bytes-like parts as pyzmq hands them over (bytes, memoryview, zmq.Frame exposes .buffer).
Part = Any


class ProtocolError(ValueError):
    """A message does not follow the protocol; ``str(error)`` says what is wrong."""


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """Tracker → learner, first message of a stream: who it is and what it will send."""

    TYPE: ClassVar[str] = "hello"
    stream: str
    model: str
    patch_size: int
    norm: str = "imagenet"
    learn: bool = True
    weights: bool = True  # whether the stream wants weight updates pushed to it
    # Whether it would send its own descriptors with each frame (§4 frame), if the learner
    # takes them (the welcome says).
    descriptors: bool = False


@dataclass(frozen=True)
class Welcome:
    """Learner → tracker, answer to :class:`Hello`: the model the learner serves right now."""

    TYPE: ClassVar[str] = "welcome"
    stream: str
    model: str
    patch_size: int
    norm: str
    model_version: int
    digest: str
    batch_size: int
    buffer_length: int
    # The hello offered descriptors and this learner takes them: frames may carry them.
    descriptors: bool = False


@dataclass(frozen=True)
class SeqStart:
    """Tracker → learner: a sequence begins; ``reset`` restores the pretrained weights."""

    TYPE: ClassVar[str] = "seq_start"
    stream: str
    seq: str
    reset: bool = True
    # Optional (PROTOCOL.md §4 seq_start): the most patches this stream's buffers hold, when
    # fewer than the learner's own length (a slow camera); 0: the learner's.
    buffer_length: int = 0


@dataclass(frozen=True)
class Frame:
    """Tracker → learner: every patch of one frame, in detection order.

    ``patches`` is ``(N, S, S, 3)`` uint8 RGB, travelling as one raw buffer; ``boxes`` is
    ``(N, 4)`` ``x, y, w, h`` in 1-based pixels of the source frame (informational).
    ``labels`` (optional): the tracker's identities for the patches of frame ``labels_frame``,
    the frame it sent before this one (known only once that frame was associated), one int per
    patch, 0 for none; the learner may self-label triplets from them (docs/PROTOCOL.md §4).
    ``descriptors`` (optional, to a learner whose welcome took them): the tracker's ``(N, D)``
    float32 unit descriptors of the patches, under its model version ``descriptors_version``;
    the learner builds its selective buffers from them instead of describing the patches again.
    """

    TYPE: ClassVar[str] = "frame"
    stream: str
    seq: str
    frame: int
    boxes: np.ndarray = field(repr=False)
    patches: np.ndarray = field(repr=False)
    labels_frame: int = 0
    labels: tuple[int, ...] | None = None
    descriptors: np.ndarray | None = field(default=None, repr=False)
    descriptors_version: int = 0


@dataclass(frozen=True)
class Ack:
    """Learner → tracker: frame ``frame`` is fully processed; the model is at ``model_version``.

    Every :class:`Weights` message up to ``model_version`` was sent before this on the same pipe.
    """

    TYPE: ClassVar[str] = "ack"
    stream: str
    seq: str
    frame: int
    model_version: int


@dataclass(frozen=True)
class SeqEnd:
    """Tracker → learner: the sequence is over after ``frames`` frames."""

    TYPE: ClassVar[str] = "seq_end"
    stream: str
    seq: str
    frames: int


@dataclass(frozen=True)
class SeqDone:
    """Learner → tracker, answer to :class:`SeqEnd`: what the learner did with the sequence."""

    TYPE: ClassVar[str] = "seq_done"
    stream: str
    seq: str
    frames: int
    triplets: int
    batches: int
    model_version: int
    losses: list[float] = field(default_factory=list)
    # Optional (PROTOCOL.md §10): steps skipped since the seq_start because their loss, a
    # gradient or the new weights were not finite; sent only when not 0.
    skipped: int = 0


@dataclass(frozen=True)
class Weights:
    """Learner → tracker: a full set of descriptor weights.

    ``trained_through`` names the stream, sequence and frame whose processing produced them;
    ``digest`` is :func:`shared.digest.state_digest` of ``tensors``.
    """

    TYPE: ClassVar[str] = "weights"
    model: str
    version: int
    digest: str
    tensors: dict[str, np.ndarray] = field(repr=False)
    stream: str = ""
    seq: str = ""
    frame: int = 0


@dataclass(frozen=True)
class GetWeights:
    """Any peer → learner: send me the current weights (how a late joiner catches up)."""

    TYPE: ClassVar[str] = "get_weights"
    stream: str


@dataclass(frozen=True)
class Describe:
    """Client → learner: describe these patches with the current weights (descriptor service)."""

    TYPE: ClassVar[str] = "describe"
    stream: str
    request: int
    patches: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Descriptors:
    """Learner → client, answer to :class:`Describe`: ``(N, D)`` float32, L2-normalised rows."""

    TYPE: ClassVar[str] = "descriptors"
    stream: str
    request: int
    model_version: int
    descriptors: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Bye:
    """Tracker → learner: the stream is finished; its state may be dropped."""

    TYPE: ClassVar[str] = "bye"
    stream: str


@dataclass(frozen=True)
class Error:
    """Learner → client: the message ``about`` was refused and dropped; ``message`` says why."""

    TYPE: ClassVar[str] = "error"
    code: str
    message: str
    about: str = ""


Message = (Hello | Welcome | SeqStart | Frame | Ack | SeqEnd | SeqDone | Weights | GetWeights
           | Describe | Descriptors | Bye | Error)
MESSAGE_TYPES: dict[str, type] = {
    cls.TYPE: cls
    for cls in (Hello, Welcome, SeqStart, Frame, Ack, SeqEnd, SeqDone, Weights, GetWeights,
                Describe, Descriptors, Bye, Error)
}


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


# Optional fields added to v1 (§10) that are left out of the header when at their default.
_OMITTED_AT_DEFAULT: dict[str, tuple[str, ...]] = {"seq_done": ("skipped",),
                                                    "seq_start": ("buffer_length",),
                                                    "hello": ("descriptors",),
                                                    "welcome": ("descriptors",)}


def _header(msg: Message, **fields: Any) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": msg.TYPE, **fields}, use_bin_type=True)


def _le(arr: np.ndarray, dtype: str) -> np.ndarray:
    """C-contiguous little-endian copy only when needed, so most sends are zero-copy."""
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<"))


def encode(msg: Message) -> list[Part]:
    """Encode a message as multipart parts: a msgpack header, then raw buffers.

    Buffers are returned as numpy arrays, which pyzmq sends without copying (``copy=False``).
    """
    if isinstance(msg, Frame):
        patches = _le(msg.patches, "u1")
        boxes = np.asarray(msg.boxes, dtype=np.float64).reshape(-1, 4)
        n, s = (patches.shape[0], patches.shape[1]) if patches.ndim == 4 else (0, 0)
        extra: dict[str, Any] = {} if msg.labels is None else {
            "labels_frame": int(msg.labels_frame), "labels": [int(i) for i in msg.labels]}
        parts: list[Part] = [patches]
        if msg.descriptors is not None:
            d = _le(msg.descriptors, "f4").reshape(n, -1)
            extra.update(dim=int(d.shape[1]), descriptors_version=int(msg.descriptors_version))
            parts.append(d)
        head = _header(msg, stream=msg.stream, seq=msg.seq, frame=int(msg.frame), count=int(n),
                       patch_size=int(s), boxes=boxes.ravel().tolist(), **extra)
        return [head, *parts]
    if isinstance(msg, Describe):
        patches = _le(msg.patches, "u1")
        n, s = (patches.shape[0], patches.shape[1]) if patches.ndim == 4 else (0, 0)
        head = _header(msg, stream=msg.stream, request=int(msg.request), count=int(n),
                       patch_size=int(s))
        return [head, patches]
    if isinstance(msg, Descriptors):
        d = _le(msg.descriptors, "f4")
        head = _header(msg, stream=msg.stream, request=int(msg.request),
                       model_version=int(msg.model_version), count=int(d.shape[0]),
                       dim=int(d.shape[1]) if d.ndim == 2 else 0)
        return [head, d]
    if isinstance(msg, Weights):
        names = sorted(msg.tensors)
        arrays = [np.ascontiguousarray(msg.tensors[k]) for k in names]
        arrays = [a.astype(a.dtype.newbyteorder("<"), copy=False) for a in arrays]
        specs = [{"name": k, "dtype": a.dtype.str, "shape": list(a.shape)}
                 for k, a in zip(names, arrays, strict=True)]
        head = _header(msg, model=msg.model, version=int(msg.version), digest=msg.digest,
                       tensors=specs, stream=msg.stream, seq=msg.seq, frame=int(msg.frame))
        return [head, *arrays]
    fields = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    for name in _OMITTED_AT_DEFAULT.get(msg.TYPE, ()):
        if fields[name] == 0:  # so that a peer that never uses it sends the bytes it always did
            del fields[name]
    return [_header(msg, **fields)]


# --------------------------------------------------------------------------------------------
# Decoding and validation
# --------------------------------------------------------------------------------------------


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlist = 3, 60, 60, 8


def _show(value: Any) -> str:
    """A short repr of a peer's value for an error message: bounded in size and depth, so a
    hostile header can neither blow up the reply nor recurse without end."""
    return _REPR.repr(value)


def part_view(part: Part) -> memoryview:
    """A byte view of a part without copying (zmq.Frame, bytes, memoryview or numpy array)."""
    view = memoryview(getattr(part, "buffer", part))
    # memoryview cannot cast a view with a zero in its shape (a frame without detections).
    return view.cast("B") if view.nbytes else memoryview(b"")


def part_bytes(part: Part) -> bytes:
    """A part's bytes, copied: for keeping a message after its frame is released."""
    return bytes(part_view(part))


def _get(h: Mapping[str, Any], key: str, kind: type | tuple[type, ...], *, default: Any = ...,
         ) -> Any:
    if key not in h:
        if default is not ...:
            return default
        raise ProtocolError(f"{h['type']}: missing field '{key}'")
    value = h[key]
    # bool is an int subclass: a bool where an int is asked for is a type error, not 1 or 0.
    if kind is int and isinstance(value, bool):
        raise ProtocolError(f"{h['type']}: field '{key}' must be int, got bool")
    if not isinstance(value, kind):
        want = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ProtocolError(
            f"{h['type']}: field '{key}' must be {want}, got {type(value).__name__}")
    return value


def _name(h: Mapping[str, Any], key: str, *, allow_empty: bool = False) -> str:
    value = _get(h, key, str, default="" if allow_empty else ...)
    if len(value) > MAX_NAME_LEN or (not value and not allow_empty):
        raise ProtocolError(f"{h['type']}: field '{key}' must be 1 to {MAX_NAME_LEN} characters")
    return value


def _nonneg(h: Mapping[str, Any], key: str, *, lower: int = 0, upper: int = 2**53) -> int:
    value = _get(h, key, int)
    if not lower <= value <= upper:
        raise ProtocolError(f"{h['type']}: field '{key}' out of range {lower}..{upper}: {value}")
    return value


def _buffer_length(h: Mapping[str, Any]) -> int:
    """``seq_start``'s optional ``buffer_length``: 0 (absent), or at least 2 patches (an anchor
    and a positive)."""
    if "buffer_length" not in h:
        return 0
    value = _nonneg(h, "buffer_length")
    if value == 1:
        raise ProtocolError("seq_start: field 'buffer_length' must be 0 or at least 2, got 1")
    return value


def _patches(h: Mapping[str, Any], parts: Sequence[Part]) -> np.ndarray:
    count = _nonneg(h, "count", upper=MAX_PATCHES)
    side = _nonneg(h, "patch_size", upper=MAX_PATCH_SIDE)
    if len(parts) != 1:
        raise ProtocolError(
            f"{h['type']}: expected 1 patch buffer after the header, got {len(parts)}")
    buf = part_view(parts[0])
    expected = count * side * side * 3
    if buf.nbytes != expected:
        raise ProtocolError(
            f"{h['type']}: patch buffer has {buf.nbytes} bytes, {count} patches of "
            f"{side}x{side}x3 need {expected}")
    if count and not side:
        raise ProtocolError(f"{h['type']}: patch_size must be positive")
    return np.frombuffer(buf, dtype=np.uint8).reshape(count, side, side, 3)


def _descriptors(h: Mapping[str, Any], part: Part) -> np.ndarray:
    """The ``(count, dim)`` little-endian float32 buffer of a ``frame`` or ``descriptors``."""
    count, dim = _nonneg(h, "count", upper=MAX_PATCHES), _nonneg(h, "dim", upper=1 << 20)
    if part_view(part).nbytes != count * dim * 4:
        raise ProtocolError(f"{h['type']}: descriptor buffer has {part_view(part).nbytes} "
                            f"bytes, {count}x{dim} float32 need {count * dim * 4}")
    d = np.frombuffer(part_view(part), dtype="<f4").reshape(count, dim)
    if not np.isfinite(d).all():
        raise ProtocolError(f"{h['type']}: descriptors hold non-finite values")
    return d


def _int_list(h: Mapping[str, Any], key: str, upper: int) -> list[int]:
    """A list of at most ``upper`` ints in ``0..2**53``."""
    values = _get(h, key, list)
    if len(values) > upper:
        raise ProtocolError(f"{h['type']}: field '{key}' holds {len(values)} values, at most "
                            f"{upper}")
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 2**53
               for v in values):
        raise ProtocolError(f"{h['type']}: field '{key}' must hold ints in 0..2**53 only")
    return values


def _float_list(h: Mapping[str, Any], key: str, length: int) -> np.ndarray:
    values = _get(h, key, list)
    if len(values) != length:
        raise ProtocolError(
            f"{h['type']}: field '{key}' must hold {length} numbers, got {len(values)}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ProtocolError(f"{h['type']}: field '{key}' must hold numbers only")
    arr = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ProtocolError(f"{h['type']}: field '{key}' holds a non-finite number")
    return arr


_DTYPES = {"<f4", "<f2", "<f8", "<i8", "<i4", "|u1", "<u2"}


def _weights(h: Mapping[str, Any], parts: Sequence[Part]) -> Weights:
    specs = _get(h, "tensors", list)
    if len(specs) > MAX_TENSORS:
        raise ProtocolError(f"weights: more than {MAX_TENSORS} tensors")
    if len(parts) != len(specs):
        raise ProtocolError(f"weights: {len(specs)} tensors announced, {len(parts)} buffers sent")
    tensors: dict[str, np.ndarray] = {}
    for spec, part in zip(specs, parts, strict=True):
        if not isinstance(spec, dict):
            raise ProtocolError("weights: each tensor spec must be a map")
        spec = {"type": "weights", **spec}
        name = _name(spec, "name")
        dtype = _get(spec, "dtype", str)
        shape = _get(spec, "shape", list)
        if dtype not in _DTYPES:
            raise ProtocolError(f"weights: tensor '{name}' has unsupported dtype {_show(dtype)}")
        if len(shape) > 8 or not all(type(d) is int and 0 <= d <= MAX_TENSOR_BYTES
                                     for d in shape):
            raise ProtocolError(f"weights: tensor '{name}' has a bad shape {_show(shape)}")
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize  # exact ints: no int64 wrap-around
        buf = part_view(part)
        if nbytes > MAX_TENSOR_BYTES or buf.nbytes != nbytes:
            raise ProtocolError(f"weights: tensor '{name}' has {buf.nbytes} bytes, shape {shape} "
                                f"of {dtype} needs {nbytes}")
        if name in tensors:
            raise ProtocolError(f"weights: tensor '{name}' appears twice")
        tensors[name] = np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape)
    digest = _get(h, "digest", str)
    if state_digest(tensors) != digest:
        raise ProtocolError("weights: digest does not match the tensors")
    return Weights(model=_name(h, "model"), version=_nonneg(h, "version"), digest=digest,
                   tensors=tensors, stream=_name(h, "stream", allow_empty=True),
                   seq=_name(h, "seq", allow_empty=True), frame=_nonneg(h, "frame"))


# max_bin_len=0 / max_ext_len=0 refuse every bin and ext but the empty ones; these hooks refuse
# those too, and a map that holds a key twice (at any depth: which copy counts would otherwise
# depend on the peer's msgpack library).


def _strict_map(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[Any] = set()
        twice = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise ProtocolError(f"header map holds the key {_show(twice)} twice")
    for k, v in pairs:
        if not isinstance(k, str):
            raise ProtocolError(f"header map key must be str, got {type(k).__name__}")
        if isinstance(v, bytes):
            raise ProtocolError(f"header field {_show(k)} is msgpack bin, not allowed")
    return out


def _strict_list(items: list[Any]) -> list[Any]:
    if any(isinstance(v, bytes) for v in items):
        raise ProtocolError("header holds msgpack bin, not allowed")
    return items


def _no_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"header holds msgpack ext (type {code}), not allowed")


def decode(parts: Sequence[Part]) -> Message:
    """Decode and validate one multipart message (without the ROUTER identity part).

    Raises
    ------
    ProtocolError
        Whatever is wrong: not msgpack (or msgpack with bin, ext, a non-str or repeated map key),
        wrong protocol version, unknown type, a missing or mistyped field, a buffer whose size
        does not match its announced shape, a limit exceeded. Decoding looks at the message
        alone, never at any session: what it refuses is ``bad_message`` (PROTOCOL.md §8).
    """
    if not parts:
        raise ProtocolError("empty message")
    raw = part_view(parts[0])
    if raw.nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"header is {raw.nbytes} bytes, limit {MAX_HEADER_BYTES}")
    try:
        h = msgpack.unpackb(raw, raw=False, strict_map_key=True, max_bin_len=0,
                            max_ext_len=0, object_pairs_hook=_strict_map,
                            list_hook=_strict_list, ext_hook=_no_ext)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"header is not valid msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(h, dict):
        raise ProtocolError(f"header must be a msgpack map, got {type(h).__name__}")
    if type(h.get("v")) is not int or h["v"] != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {_show(h.get('v'))}, "
                            f"this peer speaks {PROTOCOL_VERSION}")
    kind = h.get("type")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {_show(kind)}")
    rest = parts[1:]
    if kind not in ("frame", "describe", "descriptors", "weights") and rest:
        raise ProtocolError(f"{kind}: takes no buffers, got {len(rest)}")

    if kind == "hello":
        return Hello(stream=_name(h, "stream"), model=_name(h, "model"),
                     patch_size=_nonneg(h, "patch_size", upper=MAX_PATCH_SIDE),
                     norm=_name(h, "norm"), learn=_get(h, "learn", bool, default=True),
                     weights=_get(h, "weights", bool, default=True),
                     descriptors=_get(h, "descriptors", bool, default=False))
    if kind == "welcome":
        return Welcome(stream=_name(h, "stream"), model=_name(h, "model"),
                       patch_size=_nonneg(h, "patch_size"), norm=_name(h, "norm"),
                       model_version=_nonneg(h, "model_version"), digest=_get(h, "digest", str),
                       batch_size=_nonneg(h, "batch_size"),
                       buffer_length=_nonneg(h, "buffer_length"),
                       descriptors=_get(h, "descriptors", bool, default=False))
    if kind == "seq_start":
        return SeqStart(stream=_name(h, "stream"), seq=_name(h, "seq"),
                        reset=_get(h, "reset", bool, default=True),
                        buffer_length=_buffer_length(h))
    if kind == "frame":
        descriptors = None
        if "dim" in h:  # a second buffer: the tracker's descriptors of the patches
            if len(rest) != 2:
                raise ProtocolError(f"frame: with 'dim', expected a patch buffer and a "
                                    f"descriptor buffer after the header, got {len(rest)}")
            descriptors, rest = _descriptors(h, rest[1]), rest[:1]
        patches = _patches(h, rest)
        boxes = _float_list(h, "boxes", 4 * patches.shape[0]).reshape(-1, 4)
        frame = _nonneg(h, "frame", lower=1)
        labels = None
        if "labels" in h:
            labels = tuple(_int_list(h, "labels", upper=MAX_PATCHES))
            if _nonneg(h, "labels_frame", lower=1) >= frame:
                raise ProtocolError(f"frame: labels_frame {h['labels_frame']} is not before "
                                    f"frame {frame}")
        return Frame(stream=_name(h, "stream"), seq=_name(h, "seq"), frame=frame, boxes=boxes,
                     patches=patches,
                     labels_frame=h["labels_frame"] if labels is not None else 0,
                     labels=labels, descriptors=descriptors,
                     descriptors_version=_nonneg(h, "descriptors_version")
                     if descriptors is not None else 0)
    if kind == "ack":
        return Ack(stream=_name(h, "stream"), seq=_name(h, "seq"), frame=_nonneg(h, "frame"),
                   model_version=_nonneg(h, "model_version"))
    if kind == "seq_end":
        return SeqEnd(stream=_name(h, "stream"), seq=_name(h, "seq"), frames=_nonneg(h, "frames"))
    if kind == "seq_done":
        losses = _get(h, "losses", list, default=[])
        return SeqDone(stream=_name(h, "stream"), seq=_name(h, "seq"),
                       frames=_nonneg(h, "frames"), triplets=_nonneg(h, "triplets"),
                       batches=_nonneg(h, "batches"), model_version=_nonneg(h, "model_version"),
                       losses=[float(x) for x in _float_list({**h, "losses": losses}, "losses",
                                                             len(losses))],
                       skipped=_nonneg(h, "skipped") if "skipped" in h else 0)
    if kind == "weights":
        return _weights(h, rest)
    if kind == "get_weights":
        return GetWeights(stream=_name(h, "stream"))
    if kind == "describe":
        return Describe(stream=_name(h, "stream"), request=_nonneg(h, "request"),
                        patches=_patches(h, rest))
    if kind == "descriptors":
        if len(rest) != 1:
            raise ProtocolError(f"descriptors: expected one buffer after the header, got "
                                f"{len(rest)}")
        d = _descriptors(h, rest[0])
        return Descriptors(stream=_name(h, "stream"), request=_nonneg(h, "request"),
                           model_version=_nonneg(h, "model_version"), descriptors=d)
    if kind == "bye":
        return Bye(stream=_name(h, "stream"))
    return Error(code=_name(h, "code"), message=_get(h, "message", str),
                 about=_get(h, "about", str, default=""))


def weights_message(model: str, version: int, tensors: Mapping[str, np.ndarray], *,
                    stream: str = "", seq: str = "", frame: int = 0) -> Weights:
    """Build a :class:`Weights` message, computing the digest."""
    tensors = dict(tensors)
    return Weights(model=model, version=version, digest=state_digest(tensors), tensors=tensors,
                   stream=stream, seq=seq, frame=frame)
