"""Process-wide torch settings that make a run repeatable, and what decides its float bits."""

from __future__ import annotations

import os
import platform

import torch

from shared.models import resolve_device

# CPU features that change which float kernels torch and oneDNN dispatch to. More than strictly
# needed: two machines that differ in any of them are treated as different float platforms,
# which can only make a comparison less strict, never wrongly strict.
_ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
              "amx_tile", "amx_bf16", "asimd", "sve")


def configure_torch(device: str, threads: int, seed: int) -> torch.device:
    """Fix threads, seeds and deterministic kernels; returns the device to run on.

    ``threads=0`` takes half the cores (the tracker and the learner share the machine). Results
    are repeatable for the same thread count on the same machine; a different count may change
    float sums in the last bits.
    """
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    n = threads if threads > 0 else max(1, (os.cpu_count() or 2) // 2)
    torch.set_num_threads(n)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=False)
    torch.backends.cudnn.benchmark = False
    return resolve_device(device)


def cpu_flags() -> set[str]:
    """The CPU's feature flags as the kernel lists them (empty where ``/proc/cpuinfo`` is not)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def float_platform(device: torch.device | str = "cpu") -> dict[str, str]:
    """What decides the bits of this process's float results besides its inputs and flags.

    Runs are bit-identical only where these agree (and the thread count, which the command line
    holds): the torch build, the SIMD level ATen dispatches to, the CPU features oneDNN picks
    kernels by (and its override), the device.
    """
    dev = torch.device(device)
    return {
        "torch": torch.__version__,
        "machine": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_isa": " ".join(f for f in _ISA_FLAGS if f in cpu_flags()),
        "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", ""),
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else dev.type,
    }
