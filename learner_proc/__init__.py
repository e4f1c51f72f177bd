"""The DELTA learner process: keeps selective buffers per stream, self-labels triplets, trains the
descriptor online and publishes its weights. Never imports ``tracker_proc``."""

import sys


def log(line: str) -> None:
    """The learner's log: one line on stderr, flushed, tagged ``[learner]``."""
    print(f"[learner] {line}", file=sys.stderr, flush=True)
