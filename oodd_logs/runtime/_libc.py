"""The C library's functions on Linux, for the two process-level settings Python has no API for
(glibc's ``mallopt``, ``prctl``): :mod:`oodd_logs.runtime.allocator`, :mod:`oodd_logs.runtime.termination`."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from typing import Any


@functools.cache
def _libc() -> Any:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def linux_libc_function(name: str) -> Any | None:
    """``name`` from the C library on Linux; None on other systems or where this C library has no
    such function (musl has no ``mallopt``)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return getattr(_libc(), name)
    except (OSError, AttributeError):
        return None
