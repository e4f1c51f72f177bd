"""Process-wide settings: the float platform a run names, and the precision ``auto`` picks."""

from __future__ import annotations

import pytest

from shared import runtime
from shared.runtime import float_platform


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
