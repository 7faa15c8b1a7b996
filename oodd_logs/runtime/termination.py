"""``kill`` ends a scan as cleanly as Ctrl-C does, and worker processes never outlive their parent.

Python's default for SIGTERM and SIGHUP is to die at once: no ``finally``, so a scan killed that
way left its temporary sidecar and ``.rrd`` behind, and the worker processes of ``--workers``
(spawned, blocked on their task queue) kept running as orphans. :func:`terminate_as_interrupt`
turns both signals into :class:`Terminated`, a ``KeyboardInterrupt``, so every cleanup path that
handles Ctrl-C (sinks removing their temporary files, pools terminating their workers) runs for
``kill`` too; the CLI exits with ``128 + signal``. :func:`die_with_parent` makes a worker get
SIGTERM when its parent dies for any reason (Linux; even ``kill -9`` of the parent), so nothing is
left running.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

from oodd_logs.runtime._libc import linux_libc_function

__all__ = ["Terminated", "terminate_as_interrupt", "die_with_parent", "signals_deferred"]

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived; ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(signum: int, frame: Any) -> None:
    raise Terminated(signum)


def terminate_as_interrupt() -> None:
    """Raise :class:`Terminated` in the main thread on SIGTERM / SIGHUP (no-op off the main
    thread, where Python cannot install handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _raise)


def die_with_parent() -> bool:
    """Ask the kernel to send this process SIGTERM when its parent exits (Linux only); True if
    set. For worker processes, whose parent owns the outputs. Call it first thing in the worker:
    if the parent (known to ``multiprocessing``) is already gone, this process exits at once,
    since the kernel's signal only covers a parent that dies after the call."""
    prctl = linux_libc_function("prctl")
    if prctl is None:
        return False
    ok = prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
    import multiprocessing

    parent = multiprocessing.parent_process()
    if ok and parent is not None and parent.pid != os.getppid():
        os._exit(1)  # orphaned before the call: nobody will read this worker's results
    return ok


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGTERM / SIGHUP until the block ends (main thread, POSIX), for starting worker
    processes: a signal in the middle of handing a spawned child its start-up data would cut the
    pipe and make the child print a traceback. The held signal is handled as soon as the block ends."""
    block = getattr(signal, "pthread_sigmask", None)
    sigs = {s for s in (signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None}
    if block is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
