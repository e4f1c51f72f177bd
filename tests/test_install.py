"""``pip install .`` (not editable) into a fresh venv, then, outside the checkout, only the
installed package: ``delta_tracking`` tracks with learning, the two console commands answer, and
nothing but the library and its processes' packages is installed (no ``tools``, no ``launch``).

The fresh venv sees this environment's site-packages through a ``.pth`` file, so that pip
finds torch and the other dependencies already satisfied instead of installing some 5 GB
again; the project itself is built and installed as a user's ``pip install .`` would.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

from tools.synth import make_sequence

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

USER_SCRIPT = """
import os, sys
from pathlib import Path
import cv2
import numpy as np
import delta_tracking
from delta_tracking import Tracker

seq = Path(sys.argv[1])
dets = np.loadtxt(seq / "det" / "det.txt", delimiter=",", ndmin=2)
with Tracker(threads=1) as t:
    for f in range(1, 101):
        frame = cv2.imread(str(seq / "img1" / f"{f:06d}.jpg"))
        rows = dets[dets[:, 0] == f]
        xyxy = np.column_stack([rows[:, 2] - 1, rows[:, 3] - 1, rows[:, 2] - 1 + rows[:, 4],
                                rows[:, 3] - 1 + rows[:, 5], rows[:, 6]])
        tracks = t.update(xyxy, frame)
        assert tracks.ndim == 2 and tracks.shape[1] == 8, tracks.shape
    pid = t._own_learner.pid
    print("version", t.version, "steps", t.steps, "frames", t.frames)
print("learner", pid, "alive" if os.path.exists(f"/proc/{pid}") else "gone")
print("from", delta_tracking.__file__)
"""


def test_pip_install_in_a_fresh_venv(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], check=True, capture_output=True, text=True)
    Path(site.stdout.strip(), "_delta_test_deps.pth").write_text(
        sysconfig.get_paths()["purelib"] + "\n")
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", str(ROOT)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=900)
    assert pip.returncode == 0, pip.stderr[-3000:]

    away = tmp_path / "elsewhere"  # outside the checkout: nothing of it is on the path
    away.mkdir()
    seq = make_sequence(away, name="SYNTH-I", num_frames=100, num_objects=6, seed=3,
                        det_miss_rate=0.0, false_positive_rate=0.0)
    (away / "user.py").write_text(textwrap.dedent(USER_SCRIPT))
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(Path.home())}
    run = subprocess.run([str(py), "user.py", str(seq)], cwd=away, env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in run.stdout.splitlines())
    version = int(lines["version"].split()[0])
    assert version > 0, run.stdout  # the learner published weights and the tracker swapped
    assert lines["learner"].endswith("gone")
    assert lines["from"].startswith(site.stdout.strip())  # the installed copy, not the checkout

    for command in ("delta-track", "delta-learner"):
        help_ = subprocess.run([str(venv / "bin" / command), "--help"], cwd=away, env=env,
                               capture_output=True, text=True, timeout=120)
        assert help_.returncode == 0 and "usage:" in help_.stdout, help_.stderr
    for module in ("tools", "launch"):
        probe = subprocess.run([str(py), "-c", f"import {module}"], cwd=away, env=env,
                               capture_output=True, text=True)
        assert probe.returncode != 0 and "ModuleNotFoundError" in probe.stderr
    installed = {p.name for p in Path(site.stdout.strip()).iterdir()}
    assert {"delta_tracking", "tracker_proc", "learner_proc", "shared"} <= installed
    assert not {"tools", "launch.py", "tests", "benchmarks", "examples"} & installed
