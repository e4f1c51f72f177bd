"""Recordings of the wire: every message between one tracker and the learner, in order.

File layout (format version 1), a stream of msgpack objects:

1. a header map ``{"format": "delta-recording", "version": 1, "stream": str, "created_by": str,
   "meta": map}``; ``meta`` holds what a replay needs to re-create the run (the command lines of
   both processes, as ``launch.py`` passes them)
2. one map per message: ``{"i": n, "dir": "t2l" | "l2t", "seq": str, "frame": int,
   "model_version": int, "parts": [bin, ...]}`` where ``frame`` is the last frame the tracker had
   sent and ``model_version`` the version it was using when the message crossed; ``parts`` are
   the message's ZeroMQ parts exactly as they travelled
3. after each sequence, a map ``{"i": n, "dir": "result", "seq": str, "frame": frames,
   "model_version": int, "parts": [sha256 hex of the results file as bytes]}``

``docs/PROTOCOL.md`` documents the format for other implementations.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack

from shared.files import file_sha256
from shared.protocol import part_bytes, part_view

FORMAT = "delta-recording"
FORMAT_VERSION = 1


class RecordingError(ValueError):
    """A recording is not in the documented format."""


@dataclass(frozen=True)
class Record:
    index: int
    direction: str  # "t2l": tracker to learner, "l2t": learner to tracker
    seq: str
    frame: int
    model_version: int
    parts: list[bytes]

    def fingerprint(self) -> str:
        return fingerprint(self.parts)


def fingerprint(parts: list) -> str:
    """SHA-256 over each part's 8-byte little-endian length and bytes: equal exactly when two
    messages are byte-identical. Takes bytes, memoryviews or zmq.Frames."""
    h = hashlib.sha256()
    for part in parts:
        view = part_view(part)
        h.update(view.nbytes.to_bytes(8, "little"))
        h.update(view)
    return h.hexdigest()


class Recorder:
    """Appends messages to a recording as they cross the tracker's socket."""

    def __init__(self, path: str | os.PathLike, stream: str, side: str = "tracker",
                 meta: dict | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")  # noqa: SIM115 - open for the recorder's lifetime
        self._packer = msgpack.Packer(use_bin_type=True)
        self._fh.write(self._packer.pack({"format": FORMAT, "version": FORMAT_VERSION,
                                          "stream": stream, "created_by": side,
                                          "meta": meta or {}}))
        self._n = 0

    def write(self, direction: str, parts: list, seq: str, frame: int,
              model_version: int) -> None:
        """Record one message; ``direction`` is "out" (tracker sent) or "in" (it received)."""
        raw = [part_bytes(p) for p in parts]
        self._fh.write(self._packer.pack({
            "i": self._n, "dir": "t2l" if direction == "out" else "l2t", "seq": seq,
            "frame": frame, "model_version": model_version, "parts": raw}))
        self._n += 1

    def result(self, seq: str, frames: int, model_version: int, results: Path) -> None:
        """Record the digest of a finished sequence's results file."""
        digest = file_sha256(results).encode()
        self._fh.write(self._packer.pack({
            "i": self._n, "dir": "result", "seq": seq, "frame": frames,
            "model_version": model_version, "parts": [digest]}))
        self._n += 1
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _header(path: str | os.PathLike, fh, unpacker: msgpack.Unpacker) -> dict:
    """The header, checked; closes ``fh`` and raises :class:`RecordingError` if it is wrong."""
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.UnpackException) as exc:
        fh.close()
        raise RecordingError(f"{path}: not a recording ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        fh.close()
        raise RecordingError(f"{path}: not a {FORMAT} file")
    if header.get("version") != FORMAT_VERSION:
        fh.close()
        raise RecordingError(f"{path}: recording format {header.get('version')!r}, "
                             f"this version reads {FORMAT_VERSION}")
    return header


def read_header(path: str | os.PathLike) -> dict:
    """The header of a recording alone; raises :class:`RecordingError`."""
    with open(path, "rb") as fh:
        return _header(path, fh, msgpack.Unpacker(fh, raw=False, max_buffer_size=1 << 30))


def read_recording(path: str | os.PathLike) -> tuple[dict, Iterator[Record]]:
    """The header and an iterator over the records; raises :class:`RecordingError`."""
    fh = open(path, "rb")  # noqa: SIM115 - closed by the iterator when it is exhausted
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=1 << 30)
    header = _header(path, fh, unpacker)

    def records() -> Iterator[Record]:
        with fh:
            n = 0
            try:
                for n, obj in enumerate(unpacker):
                    try:
                        rec = Record(int(obj["i"]), str(obj["dir"]), str(obj["seq"]),
                                     int(obj["frame"]), int(obj["model_version"]),
                                     [bytes(p) for p in obj["parts"]])
                    except (KeyError, TypeError, ValueError):
                        raise RecordingError(f"{path}: record {n} is malformed") from None
                    yield rec
            except (ValueError, msgpack.UnpackException) as exc:
                raise RecordingError(f"{path}: truncated or corrupt after record {n}: "
                                     f"{exc}") from None

    return header, records()
