"""Snippet errors of ONE log on several processes: how a single large log uses every core.

A scan spends nearly all its time in the model (``benchmarks/results/scan_speed.md``): every
snippet goes through the network once per inference mask. Files are the natural unit of
parallel work for a fleet (:mod:`oodd_logs.scan.parallel`), but one long log (an hour of a robot at
50 Hz, or a foreign log that is one continuous episode) is one file. :class:`ErrorPool` cuts the
log's snippets into blocks and computes their errors on a spawn-context pool of processes with
one torch thread each, while the calling process reads, encodes, judges and writes; results
come back in submission order, so the scan's output is the same as a serial one (each block is
computed by the same code, on the same rows).

Processes, not threads: the work is many small matmuls, and a second torch thread on a busy
machine waits for its sibling instead of working (measured in ``scan_speed.md``); processes
with one thread each do not wait on one another.

Memory: at most ``max_pending`` blocks are in flight (the caller waits for the oldest when the
window is full), so what the pool holds is bounded by blocks, not by the log.
"""

from __future__ import annotations

import multiprocessing
import pickle
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from oodd_logs.errors import OoddError

__all__ = ["ErrorPool", "PendingErrors", "WorkerDied"]


class WorkerDied(OoddError):
    """A process computing snippet errors died (killed for memory, say); the scan of the file stops."""


def _result(part: Future) -> np.ndarray:
    try:
        return part.result()
    except BrokenProcessPool:
        raise WorkerDied(
            "a worker process computing snippet errors died (killed for memory?); scan with fewer --workers"
        ) from None

# Per-worker state, set once by _init: (model, masks, batch_size, precision, per_variable, whitening)
_state: tuple[Any, np.ndarray, int, str, bool, Any] | None = None


def _init(model_pickle: bytes, masks: np.ndarray, threads: int, batch_size: int, precision: str,
          per_variable: bool = False, whitening: Any = None) -> None:
    global _state
    from oodd_logs.runtime.allocator import tune_allocator
    from oodd_logs.runtime.termination import die_with_parent

    die_with_parent()  # first: an orphan would block on its task queue forever
    tune_allocator()  # this process is ours: the CPU forward passes reuse heap blocks
    import torch

    torch.set_num_threads(threads)
    model = pickle.loads(model_pickle)
    model.eval()
    _state = (model, masks, batch_size, precision, per_variable, whitening)


def _errors(snippets: np.ndarray) -> Any:
    from oodd_logs.model.dynamics import snippet_errors

    assert _state is not None, "worker not initialised"
    model, masks, batch_size, precision, per_variable, whitening = _state
    return snippet_errors(model, snippets, masks, batch_size=batch_size, device="cpu", precision=precision,
                          per_variable=per_variable, whitening=whitening)


class PendingErrors:
    """The errors of one submitted snippet array, on their way: ``(S, M)`` once gathered (and
    ``(S, V)`` per state variable when the pool computes them)."""

    def __init__(self, parts: Sequence[Future], num_masks: int, num_variables: int | None = None) -> None:
        self._parts = list(parts)
        self._num_masks = num_masks
        self._num_variables = num_variables

    def get(self) -> np.ndarray:
        """The ``(S, M)`` errors."""
        errors = self.results()
        return errors[0] if isinstance(errors, tuple) else errors

    def results(self) -> Any:
        """The ``(S, M)`` errors, or ``(errors, variable_errors)`` from a pool made with ``per_variable``."""
        if self._num_variables is None:
            if not self._parts:
                return np.zeros((0, self._num_masks), dtype=np.float64)
            return np.concatenate([_result(p) for p in self._parts])
        if not self._parts:
            return np.zeros((0, self._num_masks)), np.zeros((0, self._num_variables))
        done = [_result(p) for p in self._parts]
        return np.concatenate([d[0] for d in done]), np.concatenate([d[1] for d in done])


class ErrorPool:
    """``workers`` processes computing :func:`~oodd_logs.model.dynamics.snippet_errors` for one scan.

    Args:
        model: the :class:`~oodd_logs.model.dynamics.MaskedDynamics` (copied into every worker once).
        masks: ``(M, Δ)`` bool inference masks.
        workers: processes.
        threads: torch threads per worker.
        batch_size: snippets per ``snippet_errors`` batch inside a worker.
        precision: ``fp32`` or ``bf16``, the network the workers run
            (:meth:`~oodd_logs.model.dynamics.MaskedDynamics.masked_errors`).
        block: snippets per task; a 500-step episode at stride 1 is two tasks of ~235.
        max_pending: blocks in flight before :meth:`submit` waits (default ``4 x workers``).
        per_variable: also compute each state variable's errors (:meth:`PendingErrors.results`).
        whitening: the inference state's whitening, when its errors are whitened.

    Use as a context manager; leaving it on an exception terminates the workers at once.
    """

    def __init__(
        self,
        model: Any,
        masks: np.ndarray,
        *,
        workers: int,
        threads: int = 1,
        batch_size: int = 512,
        precision: str = "fp32",
        block: int = 256,
        max_pending: int | None = None,
        per_variable: bool = False,
        whitening: Any = None,
    ) -> None:
        if workers < 1 or threads < 1 or block < 1:
            raise ValueError(f"workers, threads and block must be >= 1, got {workers}, {threads}, {block}")
        self.workers = workers
        self.block = block
        self.num_masks = int(np.asarray(masks).shape[0])
        self.max_pending = max_pending or 4 * workers
        self._inflight: deque[Future] = deque()
        self.num_variables = int(model.num_state_variables) if per_variable else None
        # pickled here, once: every worker unpickles its own copy of the (small) network. An
        # executor, not multiprocessing.Pool: a dead worker breaks its futures (an error) where
        # Pool would wait for its task forever.
        blob = pickle.dumps(model.cpu())
        self._pool = ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init,
            initargs=(blob, np.asarray(masks, dtype=bool), threads, batch_size, precision, per_variable, whitening),
        )

    def submit(self, snippets: np.ndarray) -> PendingErrors:
        """Queue ``(S, Δ, F)`` snippets; waits while ``max_pending`` blocks are in flight."""
        snippets = np.ascontiguousarray(snippets, dtype=np.float32)
        parts = []
        for i in range(0, len(snippets), self.block):
            while len(self._inflight) >= self.max_pending:
                _result(self._inflight.popleft())
            from oodd_logs.runtime.termination import signals_deferred

            with signals_deferred():  # a submit may start a worker: never cut its start-up pipe
                part = self._pool.submit(_errors, snippets[i : i + self.block])
            self._inflight.append(part)
            parts.append(part)
        return PendingErrors(parts, self.num_masks, self.num_variables)

    def close(self) -> None:
        """Let the workers finish and exit."""
        self._pool.shutdown(wait=True)

    def terminate(self) -> None:
        """Stop now (an error or Ctrl-C in the caller): drop queued blocks, end the workers."""
        procs = list(getattr(self._pool, "_processes", {}).values())  # the executor has no public kill
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)

    def __enter__(self) -> ErrorPool:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()
