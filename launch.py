"""``python launch.py``: the same command as ``delta-track`` (:mod:`delta_tracking.launch`), for
a checkout that is not installed."""

import sys

from delta_tracking.launch import main

if __name__ == "__main__":
    sys.exit(main())
