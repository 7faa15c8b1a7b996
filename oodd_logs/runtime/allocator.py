"""Keep the model's activation buffers in the heap instead of fresh ``mmap``\\ s (glibc only).

A CPU forward pass of a chunk allocates a few dozen activation tensors of 1-4 MiB and frees them
again. glibc's ``malloc`` serves allocations above its *mmap threshold* (128 KiB at start, raised
dynamically only up to the largest block freed so far) with a fresh ``mmap`` and returns them with
``munmap`` on free, so every chunk touches new pages: over half a million minor page faults and
~15% of the model's CPU time in the kernel on 2,820 snippets of cpu-classic, measured with
``getrusage`` (``benchmarks/results/inference_levers.md``: 1.15x from this alone). Raising the mmap
threshold and the trim threshold above the working set makes freed blocks go back to the heap
and be reused.

:func:`tune_allocator` is called once per process by the code that runs the model on a CPU
(:meth:`oodd_logs.model.dynamics.MaskedDynamics.masked_errors`, training); it is a no-op where the C
library is not glibc, and ``OODD_MALLOC_TUNING=0`` turns it off. Peak memory is unchanged (the
same blocks are live at the peak); what changes is that up to :data:`TRIM_THRESHOLD` bytes of
freed heap are kept for reuse instead of being returned to the system at once.
"""

from __future__ import annotations

import ctypes
import os

from oodd_logs.runtime._libc import linux_libc_function

__all__ = ["tune_allocator", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

#: allocations up to this size come from the heap (glibc's own ceiling for the dynamic threshold
#: on 64-bit is 32 MiB; an episode's arrays above this still get their own mapping)
MMAP_THRESHOLD = 64 << 20
#: free heap at the top kept before it is returned to the system
TRIM_THRESHOLD = 256 << 20

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3

_state: bool | None = None


def tune_allocator() -> bool:
    """Set glibc's mmap and trim thresholds once for this process; True if they were set."""
    global _state
    if _state is not None:
        return _state
    _state = False
    if os.environ.get("OODD_MALLOC_TUNING", "1") == "0":
        return False
    mallopt = linux_libc_function("mallopt")
    if mallopt is None:  # not Linux, or not glibc
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _state = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _state
