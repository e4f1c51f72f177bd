"""Learner checkpoints: the weights, Adam's state and the counters, so a restarted learner
resumes where its last incarnation was instead of at the pretrained weights.

A checkpoint is two files in the checkpoint folder:

``ckpt-v<version>.npz``
    :meth:`OnlineLearner.training_state`'s arrays, written by ``np.savez`` and read with
    ``allow_pickle=False`` (nothing in it can execute);
``ckpt-v<version>.json``
    its manifest: format, model, counters, every array's shape, and the SHA-256 of the
    ``.npz`` file's bytes.

Each is written atomically (:func:`shared.files.atomic_write`: temporary file, fsync, rename,
fsync of the folder), the manifest last, so a manifest only ever names a complete ``.npz``. A
crash mid-write leaves a ``*.tmp`` file, which is ignored. A checkpoint whose manifest is
unreadable, whose digest does not match its ``.npz``, or whose arrays are not the model's names
and shapes is refused with a message naming the file, and the next older one is tried; with
none valid the learner starts from its pretrained weights.
"""

from __future__ import annotations

import contextlib
import json
import re
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from shared.files import TMP_SUFFIX, atomic_write, file_sha256

FORMAT = "delta-checkpoint"
FORMAT_VERSION = 1
DEFAULT_EVERY = 10  # optimisation steps between checkpoints (README: what it costs)
KEEP = 3  # newest checkpoints kept; older ones are deleted once a newer one is complete
_NAME = re.compile(r"ckpt-v(\d+)\.json")
Log = Callable[[str], object]

if TYPE_CHECKING:  # torch stays unimported until the learner's process has configured it
    from learner_proc.learner import OnlineLearner


class CheckpointError(ValueError):
    """A checkpoint failed a check; the message names the file and the check."""


def _stem(version: int) -> str:
    return f"ckpt-v{version:09d}"


def manifests(folder: Path) -> list[Path]:
    """The checkpoint manifests in ``folder``, newest (highest version) first."""
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir()
             if (m := _NAME.fullmatch(p.name))]
    return [p for _, p in sorted(found, reverse=True)]


def write_checkpoint(folder: Path, learner: OnlineLearner, reason: str) -> Path:
    """Write the learner's training state as a checkpoint; returns the manifest's path."""
    arrays, counters = learner.training_state()
    stem = _stem(counters["version"])
    data = folder / f"{stem}.npz"
    atomic_write(data, lambda f: np.savez(f, **arrays))
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "model": learner.arch,
                **counters, "reason": reason, "file": data.name, "sha256": file_sha256(data),
                "shapes": {k: list(v.shape) for k, v in sorted(arrays.items())}}
    path = folder / f"{stem}.json"
    body = (json.dumps(manifest, indent=1) + "\n").encode()
    atomic_write(path, lambda f: f.write(body))
    return path


def read_checkpoint(path: Path, learner: OnlineLearner,
                    ) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Read and check the checkpoint whose manifest is ``path`` against ``learner``'s model.

    Raises
    ------
    CheckpointError
        The manifest is unreadable, lacks a field or is for another model; the ``.npz`` is
        missing or unreadable, does not match the manifest's SHA-256, holds a member that is
        not an array, or other names, shapes or dtypes than the model's
        weights (and, if any, Adam's full state), or a non-finite value.
    """
    try:
        meta = json.loads(path.read_text())
        data = path.with_name(meta["file"])
        counters = {k: meta[k] for k in ("version", "batches", "skipped")}
        want_sha = meta["sha256"]
        if meta["format"] != FORMAT or meta["format_version"] != FORMAT_VERSION:
            raise CheckpointError(f"{path}: not a {FORMAT} version {FORMAT_VERSION} manifest")
        if not all(type(v) is int and v >= 0 for v in counters.values()):
            raise CheckpointError(f"{path}: counters are not non-negative ints: {counters}")
        if meta["model"] != learner.arch:
            raise CheckpointError(f"{path}: a {meta['model']!r} checkpoint, this learner runs "
                                  f"{learner.arch}")
    except CheckpointError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable manifest ({type(exc).__name__}: {exc})"
                              ) from exc
    if data.parent != path.parent or not data.is_file():
        raise CheckpointError(f"{path}: its data file {data} is missing")
    try:
        got = file_sha256(data)
    except OSError as exc:  # e.g. no permission to read it
        raise CheckpointError(f"{data}: unreadable ({exc})") from exc
    if got != want_sha:
        raise CheckpointError(f"{data}: SHA-256 {got[:16]} does not match its manifest's "
                              f"{str(want_sha)[:16]}: the file is damaged")
    try:
        with np.load(data, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CheckpointError(f"{data}: unreadable ({exc})") from exc
    model, adam = learner.training_shapes()
    want = {**model, **adam} if any(k.startswith("adam:") for k in arrays) else model
    if set(arrays) != set(want):
        extra = sorted(set(arrays) - set(want))[:4]
        missing = sorted(set(want) - set(arrays))[:4]
        raise CheckpointError(f"{data}: not {learner.arch}'s training state: unexpected "
                              f"{extra}, missing {missing}")
    for key, shape in want.items():
        arr = arrays[key]
        if not isinstance(arr, np.ndarray):  # np.load gives a member not named .npy as bytes
            raise CheckpointError(f"{data}: {key!r} is not an array (.npy) member")
        if arr.shape != shape or arr.dtype != np.float32:
            raise CheckpointError(f"{data}: {key!r} is {arr.dtype} {arr.shape}, expected "
                                  f"float32 {shape}")
        if not np.isfinite(arr).all():
            raise CheckpointError(f"{data}: {key!r} holds non-finite values")
    return arrays, counters


def resume(folder: Path, learner: OnlineLearner, log: Log) -> Path | None:
    """Load the newest valid checkpoint of ``folder`` into ``learner``; refused ones are
    logged and skipped. Returns the manifest loaded, or None (the learner is left as it was)."""
    for path in manifests(folder):
        try:
            arrays, counters = read_checkpoint(path, learner)
        except CheckpointError as exc:
            log(f"checkpoint refused, not loaded: {exc}")
            continue
        learner.load_training_state(arrays, counters)
        log(f"resumed from checkpoint {path}: version {counters['version']}, "
            f"{counters['batches']} batches")
        return path
    log(f"no valid checkpoint in {folder}: starting from the pretrained weights")
    return None


def clear(folder: Path) -> int:
    """Delete the checkpoint files in ``folder`` (a fresh start); returns how many."""
    if not folder.is_dir():
        return 0
    gone = 0
    for p in folder.iterdir():
        if re.fullmatch(r"ckpt-v\d+\.(json|npz)", p.name) or (
                p.name.startswith("ckpt-v") and p.name.endswith(TMP_SUFFIX)):
            p.unlink()
            gone += 1
    return gone


class Checkpointer:
    """Writes a checkpoint every ``every`` optimisation steps and on demand, keeping the
    newest :data:`KEEP`.

    Parameters
    ----------
    folder : where checkpoints go (created)
    every : steps between checkpoints; 0 writes only on demand (:meth:`save`)
    """

    def __init__(self, folder: str | Path, every: int = DEFAULT_EVERY, log: Log = print) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.every = every
        self.log = log
        self.written = 0
        self._saved_at: int | None = None  # learner.batches at the last checkpoint

    def start(self, learner: OnlineLearner) -> None:
        """Steps are counted from here (after a resume: from the checkpoint's count)."""
        self._saved_at = learner.batches

    def after_steps(self, learner: OnlineLearner) -> None:
        """Call after a frame that took steps: writes one when ``every`` are due."""
        if self._saved_at is None:
            self._saved_at = 0
        if self.every and learner.batches - self._saved_at >= self.every:
            self.save(learner, f"every {self.every} steps")

    def save(self, learner: OnlineLearner, reason: str) -> Path | None:
        """Write a checkpoint now (unless the newest already holds this version)."""
        if self._saved_at == learner.batches and (self.folder / (
                _stem(learner.version) + ".json")).exists():
            return None
        try:
            path = write_checkpoint(self.folder, learner, reason)
        except OSError:
            self._saved_at = learner.batches  # a full disk: the next try K steps on, not at once
            raise
        self._saved_at = learner.batches
        self.written += 1
        for old in manifests(self.folder)[KEEP:]:
            with contextlib.suppress(OSError):  # the manifest first: it must never name nothing
                old.unlink()
                old.with_suffix(".npz").unlink()
        return path
