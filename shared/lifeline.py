"""A child process that ends with its parent, however the parent ends.

The parent (``launch.py``, :class:`delta_tracking.Learner`) starts the child with its standard
input a pipe it never writes to, and the child watches that pipe: when the parent exits, is
killed (SIGKILL included) or crashes, the kernel closes its end, the child reads end-of-file and
stops itself as SIGTERM would stop it (checkpoint, results, bye). No signal needs to reach the
child, and no process is left behind. (Linux's ``PR_SET_PDEATHSIG`` fires when the parent's
*thread* ends, not its process, and exists on Linux only.)
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

FLAG = "--exit-with-parent"


def add_lifeline_arg(p: argparse.ArgumentParser) -> None:
    """The hidden flag a parent passes to a child it starts with :func:`lifeline_stdin`."""
    p.add_argument(FLAG, action="store_true", help=argparse.SUPPRESS)


def watch_parent(tag: str) -> threading.Thread:
    """Watch standard input in a daemon thread; at end-of-file, SIGTERM this process."""
    def watch() -> None:
        try:
            while os.read(sys.stdin.fileno(), 1 << 12):
                pass  # nothing is ever written; read until the parent's end closes
        except OSError:
            pass
        print(f"[{tag}] the process that started this one is gone: stopping", file=sys.stderr,
              flush=True)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=watch, name="lifeline", daemon=True)
    thread.start()
    return thread
