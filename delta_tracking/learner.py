"""A learner process started, watched and reaped from Python.

The learner runs in a process of its own, as the paper designs it: it trains while the tracker
tracks, and the two talk over ZeroMQ (docs/PROTOCOL.md). :class:`Learner` starts
``python -m learner_proc`` on a private ``ipc://`` endpoint, restarts it when it dies (as
``launch.py`` does: from its newest checkpoint, with doubling back-off) and stops it on
:meth:`Learner.close`, at the end of a ``with`` block, at interpreter exit, or, through its
lifeline (:mod:`shared.lifeline`), when the process that started it dies, SIGKILL included.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import weakref
from pathlib import Path

from delta_tracking.supervisor import LearnerSupervisor
from shared.lifeline import FLAG as LIFELINE

ROOT = Path(__file__).resolve().parent.parent  # where the packages are: a checkout or site


def child_env() -> dict[str, str]:
    """The environment of a child process: this one's, with the packages' folder on the path
    (run from a checkout, nothing is installed)."""
    path = os.environ.get("PYTHONPATH")
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [path])]))


def spawn_child(cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
    """Start ``cmd`` in a session of its own (a terminal's Ctrl-C reaches the parent only,
    which stops its children in order) on a lifeline: standard input a pipe that closes when
    this process ends, however it ends (:mod:`shared.lifeline`)."""
    return subprocess.Popen([*cmd, LIFELINE], env=env, stdin=subprocess.PIPE,
                            start_new_session=True)


def learner_args(*, model: str = "alexnet3", seed: int = 0, device: str = "auto",
                 threads: int = 0, precision: str = "auto", weights: str | None = None,
                 train_threads: int = 0, easy_positives: bool = False,
                 random_negatives: bool = False) -> list[str]:
    """The learner's flags for these settings (``python -m learner_proc --help``), in the
    order ``launch.py`` gives them: recordings hold them, and a replay re-creates the run."""
    args = ["--model", model, "--seed", str(seed), "--device", device, "--threads",
            str(threads), "--precision", precision]
    if weights:
        args += ["--weights", str(weights)]
    if train_threads:
        args += ["--train-threads", str(train_threads)]
    if easy_positives:
        args.append("--easy-positives")
    if random_negatives:
        args.append("--random-negatives")
    return args


def default_train_threads(threads: int, mode: str) -> int:
    """The learner's threads for its optimisation steps: every core in deterministic mode,
    where the tracker waits for the learner's acks and its core is idle while the learner
    trains (measured 12.6 -> 15.6 frames/s on PETS09 on 2 cores; README, performance); as its
    other threads otherwise (0). An explicit ``threads`` is kept everywhere."""
    return (os.cpu_count() or 1) if threads == 0 and mode == "deterministic" else 0


class Learner:
    """A DELTA learner in a process of its own, for any number of trackers.

    One learner can serve several :class:`delta_tracking.Tracker` streams at once (one per
    camera: ``Tracker(learner=learner, stream="cam-1")``), each with its own selective buffers,
    all training one model whose weights every stream receives.

    Parameters
    ----------
    model, weights, device, precision, seed, threads : as ``launch.py``'s flags of those names
    train_threads : threads for the optimisation steps (0: as ``threads``)
    easy_positives, random_negatives : the paper's ablations
    endpoint : where to bind; default a private ``ipc://`` socket in a temporary folder
    once : exit after the last stream's bye (a learner of one tracker's own)
    restarts, restart_backoff : restart a learner that dies at most this often, the ``i``-th
        restart after ``restart_backoff * 2**i`` seconds, each from its newest checkpoint
    checkpoint_dir, checkpoint_every : where and how often it checkpoints (default: in the
        private folder, every 10 steps)
    save_weights : a folder: each sequence's refined weights go there at its end
    """

    def __init__(self, *, model: str = "alexnet3", weights: str | os.PathLike | None = None,
                 device: str = "auto", precision: str = "auto", seed: int = 0,
                 threads: int = 0, train_threads: int = 0, easy_positives: bool = False,
                 random_negatives: bool = False, endpoint: str | None = None,
                 once: bool = False, restarts: int = 3, restart_backoff: float = 1.0,
                 checkpoint_dir: str | os.PathLike | None = None, checkpoint_every: int = 10,
                 save_weights: str | os.PathLike | None = None) -> None:
        self.model = model
        self.args = learner_args(model=model, seed=seed, device=device, threads=threads,
                                 precision=precision, weights=str(weights) if weights else None,
                                 train_threads=train_threads, easy_positives=easy_positives,
                                 random_negatives=random_negatives)
        self._endpoint = endpoint
        self.once = once
        self.restarts, self.restart_backoff = restarts, restart_backoff
        self.checkpoint_dir = str(checkpoint_dir) if checkpoint_dir else None
        self.checkpoint_every = checkpoint_every
        self.save_weights = str(save_weights) if save_weights else None
        self._folder: str | None = None
        self._supervisor: LearnerSupervisor | None = None
        self._finalizer: weakref.finalize | None = None

    @property
    def endpoint(self) -> str:
        """Where trackers connect; starts the learner on first use."""
        self.start()
        assert self._endpoint is not None
        return self._endpoint

    @property
    def pid(self) -> int | None:
        """The learner process's id (None before it started)."""
        return self._supervisor.proc.pid if self._supervisor else None

    @property
    def running(self) -> bool:
        return self._supervisor is not None and self._supervisor.proc.poll() is None

    def start(self) -> Learner:
        """Start the process, once; returns ``self``."""
        if self._supervisor is not None:
            return self
        self._folder = tempfile.mkdtemp(prefix="delta-learner-")
        if self._endpoint is None:
            self._endpoint = f"ipc://{self._folder}/learner.sock"
        cmd = [sys.executable, "-m", "learner_proc", "--endpoint", self._endpoint, *self.args,
               "--checkpoint-dir", self.checkpoint_dir or f"{self._folder}/checkpoints",
               "--checkpoint-every", str(self.checkpoint_every)]
        if self.once:
            cmd.append("--once")
        if self.save_weights:
            cmd += ["--save-weights", self.save_weights]
        self._supervisor = LearnerSupervisor(
            cmd, child_env(), restarts=self.restarts, backoff=self.restart_backoff,
            again=["--resume"], spawn=spawn_child,
            log=lambda line: print(f"[delta] {line}", file=sys.stderr, flush=True))
        # At interpreter exit, or when this object is collected: never an orphan.
        self._finalizer = weakref.finalize(self, _reap, self._supervisor, self._folder, False)
        return self

    def poll(self) -> None:
        """Notice a learner that died and restart it when due (trackers call it every frame)."""
        if self._supervisor is not None:
            self._supervisor.poll()

    def close(self, graceful: bool = False) -> None:
        """Stop the learner: ``graceful`` waits up to 30 s for a ``once`` learner to exit after
        its last tracker's bye, else it is sent SIGTERM (it checkpoints), then SIGKILL."""
        if self._finalizer is not None and self._finalizer.alive:
            self._finalizer.detach()
            _reap(self._supervisor, self._folder, graceful and self.once)

    def __enter__(self) -> Learner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _reap(supervisor: LearnerSupervisor | None, folder: str | None, graceful: bool) -> None:
    """Stop the learner (``graceful``: it is due to exit by itself) and remove its folder."""
    if supervisor is not None:
        with contextlib.suppress(Exception):  # at interpreter exit, never a traceback
            supervisor.stop(graceful=graceful, grace=None if graceful else 0.0)
            if supervisor.proc.stdin:
                supervisor.proc.stdin.close()
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
