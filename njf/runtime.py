"""Process-level settings and hardware facts (threads, usable cores, allocator, native bf16)."""
from __future__ import annotations

import ctypes
import ctypes.util
import os

from .errors import OptionsError

# glibc mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


def tune_malloc() -> bool:
    """Keep glibc from mmapping and unmapping the MLP's large temporaries every frame.

    glibc serves allocations above its mmap threshold with fresh ``mmap`` calls and
    returns them on free, so a frame loop pays page faults for every buffer
    (measured here: 1.7-2.5x slower MLP). Raising the thresholds keeps them on the
    heap. The same as ``MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824``.

    Returns
    -------
    bool
        Whether glibc's ``mallopt`` was found and accepted the settings.
    """
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    # mallopt takes C ints: 1 GiB is the largest round trim threshold that fits.
    return bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20) and mallopt(_M_TRIM_THRESHOLD, 1 << 30)
                and mallopt(_M_TOP_PAD, 256 << 20))


#: The most torch threads a command accepts (more than any machine's cores; torch itself overflows past 2**63).
MAX_THREADS = 1024


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS has one (a container or ``taskset``
    limited to 2 of a machine's 64 cores gives 2, where ``os.cpu_count()`` gives 64)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def set_threads(n: int | None) -> int:
    """Set torch's intra-op threads (``None`` or 0 keeps the default); returns the count in force.

    Two threads give up to 2x on a quiet machine but are several times slower than one when
    another process holds a core, so the viewer exposes this as a setting.

    Raises
    ------
    OptionsError
        ``n`` is not an integer from 0 to :data:`MAX_THREADS`.
    """
    import torch

    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_THREADS):
        raise OptionsError(f"--threads must be 0 (torch's choice) or a thread count up to {MAX_THREADS}, got {n!r}")
    if n:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def native_bf16(device_type: str = "cpu") -> bool:
    """Whether ``device_type`` ("cpu" or "cuda") multiplies bf16 matrices natively (CPU: AVX512-BF16 or AMX).

    Without it torch emulates bf16 and a bf16 product is slower than an fp32 one (measured on a 2-core
    Xeon with AVX-512 but no bf16 instructions: 28 GFLOP/s in bf16 against 100 in fp32). oneDNN's own
    ``torch.ops.mkldnn._is_mkldnn_bf16_supported`` is no test of that: it is true wherever oneDNN can
    emulate bf16 (any AVX-512 CPU), so it picked the slow precision on such machines.
    """
    import torch

    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    probes = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if all(callable(p) for p in probes):
        return any(bool(p()) for p in probes)
    return bool(cpu_flags() & {"avx512_bf16", "amx_bf16"})  # pragma: no cover - torch without the probes


def _cpuinfo(key: str) -> str | None:
    """The first ``key : value`` line's value in Linux's ``/proc/cpuinfo``; None elsewhere."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                name, _, value = line.partition(":")
                if name.strip() == key:
                    return " ".join(value.split())
    except OSError:
        pass
    return None


def cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux reports them; empty elsewhere."""
    return set((_cpuinfo("flags") or "").split())


def cpu_name() -> str:
    """The CPU's model name (Linux), or the platform's processor string elsewhere."""
    import platform

    return _cpuinfo("model name") or platform.processor() or "unknown CPU"
