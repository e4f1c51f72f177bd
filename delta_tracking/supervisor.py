"""A learner process started beside its trackers and restarted when it dies (``launch.py``,
:class:`delta_tracking.Learner`).

A learner that exits with a failure while the tracker still runs is started again on the same
endpoint, at most ``restarts`` times, the ``i``-th restart (from 0) after ``backoff * 2**i``
seconds, so that a learner that keeps failing (a broken GPU, a full disk) is not hammered.
Each restart resumes from the newest valid checkpoint (``--resume``); the tracker reconnects
(:mod:`tracker_proc.link`). Exit status 0 (it finished) and 2 (bad input, which a restart would
meet again) are not restarted, and nothing is restarted once the run is being stopped (a learner
that a Ctrl-C killed before its signal handler was installed exits -15, not a crash).
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable

NO_RESTART = (0, 2)


def backoff_delay(restart: int, base: float) -> float:
    """Seconds to wait before restart number ``restart`` (0, 1, 2, ...): ``base * 2**restart``."""
    return base * 2.0 ** restart


def reconnect_wait(restarts: int, backoff: float) -> float:
    """How long a deterministic tracker waits for a restarted learner: the longest back-off
    plus a minute for the learner to start (import torch, load and check weights and its
    checkpoint: ~5 s on an idle machine, several times that on a loaded one)."""
    return backoff_delay(max(restarts - 1, 0), backoff) + 60.0


def _log(line: str) -> None:
    print(f"[launch] {line}", file=sys.stderr, flush=True)


class LearnerSupervisor:
    """Start, watch and stop the learner.

    Parameters
    ----------
    cmd : the learner's command line
    env : its environment
    restarts : restarts allowed (0: a dead learner stays dead; the tracker goes on without)
    backoff : seconds before the first restart, doubling each time
    first_only : arguments for the first start only (fault injection in tests)
    again : arguments for every restart (``--resume``)
    spawn : starts a process from ``(cmd, env)`` (default: :class:`subprocess.Popen`);
        launch.py's puts each child in a session of its own and stops it on Ctrl-C
    stopping : true once the run is being stopped (launch.py: after the first Ctrl-C or
        SIGTERM); from then on a death is not noticed and a pending restart never starts
    """

    def __init__(self, cmd: list[str], env: dict, *, restarts: int = 3, backoff: float = 1.0,
                 first_only: list[str] | None = None, again: list[str] | None = None,
                 spawn: Callable[[list[str], dict], subprocess.Popen] | None = None,
                 stopping: Callable[[], bool] = lambda: False,
                 log: Callable[[str], None] = _log) -> None:
        self.cmd, self.env = cmd, env
        self.spawn = spawn or (lambda c, e: subprocess.Popen(c, env=e))
        self.restarts, self.backoff = restarts, backoff
        self.again = again or []
        self.log = log
        self.stopping = stopping
        self.restarted = 0
        self._due: float | None = None  # when the pending restart starts
        self._done = False  # exited for good: told, nothing more to do
        self.proc = self.spawn([*cmd, *(first_only or [])], env)

    def poll(self) -> None:
        """Call now and then while the tracker runs: notices a death, restarts when due."""
        if self._done or self.stopping():
            return
        if self._due is not None:
            if time.monotonic() >= self._due:
                self._due = None
                self.restarted += 1
                self.log(f"restarting the learner ({self.restarted} of {self.restarts})")
                self.proc = self.spawn([*self.cmd, *self.again], self.env)
            return
        code = self.proc.poll()
        if code is None:
            return
        if code in NO_RESTART or self.restarted >= self.restarts:
            self._done = True
            if code not in NO_RESTART:
                left = f"no restarts left ({self.restarts} used)" if self.restarts else \
                    "no restarts allowed"
                self.log(f"the learner exited with status {code}; {left}, the tracker goes "
                         "on without learning")
            return
        delay = backoff_delay(self.restarted, self.backoff)
        self.log(f"the learner exited with status {code}; restarting it in {delay:g} s")
        self._due = time.monotonic() + delay

    def stop(self, graceful: bool, grace: float | None = None) -> None:
        """After the tracker: the learner exits by itself after the tracker's bye (within
        ``grace`` seconds: default 30 when ``graceful``, else 3); a stopped, stuck or
        unconnected one gets SIGTERM (it writes a checkpoint), then SIGKILL."""
        self._due = None
        proc = self.proc
        try:
            proc.wait(timeout=grace if grace is not None else 30 if graceful else 3)
            return
        except subprocess.TimeoutExpired:
            pass
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()  # SIGKILL also ends a SIGSTOPped process
            proc.wait()
