"""Process-wide settings: the float platform a run names, the precision ``auto`` picks, and
the BLAS threads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from shared import runtime
from shared.runtime import float_platform

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("key", ["torch", "machine", "cpu_capability", "device"])
def test_float_platform_names_what_decides_float_bits(key):
    assert float_platform()[key]


def test_float_platform_follows_the_kernel_override(monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert float_platform()["onednn_max_cpu_isa"] == "AVX2"


def test_precision_auto_takes_bf16_only_with_native_units(monkeypatch):
    assert runtime.resolve_precision("fp32", "cpu") == ("fp32", "asked for")
    assert runtime.resolve_precision("bf16", "cpu") == ("bf16", "asked for")
    with pytest.raises(ValueError, match="precision"):
        runtime.resolve_precision("fp16", "cpu")
    monkeypatch.setattr(runtime, "cpu_bf16_units", lambda: ["AMX"])
    assert runtime.resolve_precision("auto", "cpu") == ("bf16", "CPU has AMX units")
    monkeypatch.setattr(runtime, "cpu_bf16_units", lambda: [])
    assert runtime.resolve_precision("auto", "cpu")[0] == "fp32"


def test_a_onednn_cap_below_bf16_means_no_bf16_units(monkeypatch):
    for cap in ("AVX2", "AVX512_CORE"):
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
        assert runtime.cpu_bf16_units() == []


def test_the_processes_run_blas_on_the_calling_thread_only():
    # In a process of its own, importing what the tracker and learner processes import (their
    # BLAS libraries loaded as in a run), asked for two BLAS threads by the environment.
    code = (
        "import json, tracker_proc.__main__, learner_proc.__main__\n"
        "from threadpoolctl import threadpool_info\n"
        "from shared.runtime import configure_torch\n"
        "def blas():\n"
        "    return [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']\n"
        "before = blas()\n"
        "configure_torch('cpu', 0, 0)\n"
        "print(json.dumps([before, blas()]))\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="2", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    before, after = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(after) >= 2  # numpy's and scipy's own copies at least
    if (os.cpu_count() or 1) >= 2:
        assert max(before) == 2  # what the limit has to undo
    assert after == [1] * len(after)
