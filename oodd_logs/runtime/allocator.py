"""Keep the model's activation buffers in the heap instead of fresh ``mmap``\\ s (glibc only).

A CPU forward pass allocates and frees activation tensors of a few MiB per chunk; above glibc's
mmap threshold each one is a fresh mapping, so every chunk faults in new pages. Raising the mmap
and trim thresholds above that working set lets freed blocks be reused from the heap
(``benchmarks/results/inference_levers.md`` has the measurements).

The setting is process-wide, so only processes this package owns apply it: the ``oodd-logs``
command (:mod:`oodd_logs.cli.main`) and its worker processes (scan pool, Dask tasks, error pool).
A library call never does; a program that wants it calls :func:`tune_allocator` itself.
``OODD_LOGS_MALLOC_TUNING=0`` turns it off. Peak memory is unchanged; up to
:data:`TRIM_THRESHOLD` bytes of freed heap are kept for reuse instead of returned at once.
"""

from __future__ import annotations

import ctypes
import os

from oodd_logs.runtime._libc import linux_libc_function

__all__ = ["tune_allocator", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "ENV_VAR"]

#: set to ``0`` to keep glibc's own thresholds
ENV_VAR = "OODD_LOGS_MALLOC_TUNING"

#: allocations up to this size come from the heap (glibc's own ceiling for the dynamic threshold
#: on 64-bit is 32 MiB; an episode's arrays above this still get their own mapping)
MMAP_THRESHOLD = 64 << 20
#: free heap at the top kept before it is returned to the system
TRIM_THRESHOLD = 256 << 20

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3

_state: bool | None = None


def tune_allocator() -> bool:
    """Set glibc's mmap and trim thresholds once for this process; True if they were set (False
    where the C library is not glibc or :data:`ENV_VAR` is ``0``)."""
    global _state
    if _state is not None:
        return _state
    _state = False
    if os.environ.get(ENV_VAR, "1") == "0":
        return False
    mallopt = linux_libc_function("mallopt")
    if mallopt is None:  # not Linux, or not glibc
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _state = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _state
