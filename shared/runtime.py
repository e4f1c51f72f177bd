"""Process-wide torch settings that make a run repeatable, and what decides its float bits."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

import torch
from threadpoolctl import threadpool_limits

from shared.models import resolve_device

# CPU features that change which float kernels torch and oneDNN dispatch to. More than strictly
# needed: two machines that differ in any of them are treated as different float platforms,
# which can only make a comparison less strict, never wrongly strict.
_ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
              "amx_tile", "amx_bf16", "asimd", "sve")


PRECISIONS = ("auto", "fp32", "bf16")


def configure_torch(device: str, threads: int, seed: int, share: bool = True,
                    deterministic: bool = True) -> torch.device:
    """Fix threads, seeds and deterministic kernels; returns the device to run on.

    ``threads=0`` takes half the cores when another process shares the machine (``share``: the
    tracker and the learner), else all of them. Results are repeatable for the same thread
    count on the same machine; a different count may change float sums in the last bits.
    ``deterministic=False`` sets the threads only: the library in a user's process leaves its
    seeds and kernels alone where nothing asked for repeatability (async mode).

    The BLAS libraries loaded by then (numpy's, scipy's and OpenCV's OpenBLAS, or MKL) run on
    the calling thread only (:func:`limit_blas`).
    """
    cores = os.cpu_count() or 2
    n = threads if threads > 0 else max(1, cores // 2 if share else cores)
    torch.set_num_threads(n)
    limit_blas()
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True, warn_only=False)
        torch.backends.cudnn.benchmark = False
    return resolve_device(device)


def limit_blas() -> None:
    """Make the BLAS libraries loaded in this process compute on the calling thread only.

    The CNN owns the cores. What numpy hands BLAS here is small (a frame's detections against a
    tracker's memory of 9216-d descriptors: about 10 MFLOP), but large enough for OpenBLAS to
    split over every core, and its threads then spin waiting for more work for a while after
    each call, on the cores the CNN is describing on: on PETS09 the frames with the most tracks
    described at half speed, and the no-learning p99 frame took 3.3x the median (1.4x with one
    BLAS thread; README, performance). It also keeps the products' bits from depending on the
    machine's core count: OpenBLAS rounds some shapes differently on two threads than on one.
    """
    threadpool_limits(limits=1, user_api="blas")


def release_free_memory() -> None:
    """Hand the allocator's free heap pages back to the system (glibc's ``malloc_trim``; a
    no-op elsewhere).

    A weight swap frees some 10 MB of temporaries in the middle of the heap. glibc keeps freed
    heap memory for reuse and, once a large block has been freed, serves blocks of that size
    from the heap instead of fresh mappings (its dynamic mmap threshold), so the heap fragments
    and the tracker's resident memory grew by about 180 KB a frame with learning (measured with
    ``benchmarks/soak.py``: 819 to 1902 MiB over 6000 frames). Trimming after each swap keeps it
    flat (844 to 870 MiB over 20,000 frames) for about 16 ms a swap, 0.75 ms a frame on average
    there; a fixed low mmap threshold (64 KiB) kept it flat too, but cost 50% more CPU time.
    """
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


_LIBC = _glibc()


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


def resolve_precision(precision: str, device: torch.device | str) -> tuple[str, str]:
    """The arithmetic the CNNs run in, and why: ``("bf16" | "fp32", reason)``.

    ``auto`` takes bfloat16 autocast where the hardware computes it natively (a CPU with AMX or
    AVX-512 bf16 units, a GPU that supports it), where it is three times faster with MOTA
    unchanged on PETS09 (README, performance), and exact float32 elsewhere: bfloat16 emulated
    on other CPUs is slower than float32.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
    if precision != "auto":
        return precision, "asked for"
    dev = torch.device(device)
    if dev.type == "cuda":
        native = torch.cuda.is_bf16_supported()
        return ("bf16", "GPU with bf16") if native else ("fp32", "GPU without bf16")
    units = cpu_bf16_units()
    if units:
        return "bf16", f"CPU has {' and '.join(units)} units"
    return "fp32", "CPU has no bf16 units oneDNN may use"


def cpu_bf16_units() -> list[str]:
    """The CPU's native bfloat16 units that oneDNN may use: none where ``ONEDNN_MAX_CPU_ISA``
    caps it below them, where bfloat16 would only be emulated."""
    probes = (("AMX", "_is_amx_tile_supported"), ("AVX-512 bf16", "_is_avx512_bf16_supported"))
    units = [name for name, probe in probes if getattr(torch.cpu, probe, lambda: False)()]
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").upper()
    if cap and cap != "ALL" and not any(u in cap for u in ("BF16", "AMX")):
        return []
    try:
        usable = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    except (AttributeError, RuntimeError):
        usable = True
    return units if usable else []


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
