"""Time-grid alignment of foreign logs: topics sampled onto fixed-rate steps, episodes cut by time.

Each step takes, for every field, the latest message at or before its time, never a later one.
:class:`_Topic` keeps one topic's values compactly and counts its repeated and late messages.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator, Mapping, Sequence

import numpy as np

from oodd_logs.io.fields import FieldRef
from oodd_logs.io.reader import Episode

__all__ = ["SILENCE_INTERVALS", "align_latest", "step_grid", "split_episodes"]

#: A state topic silent for longer than this many of its median message intervals (inside an
#: episode) has lost messages: the grid steps in the silence are lost steps, and the episode is split.
SILENCE_INTERVALS = 2.5


# ---------------------------------------------------------------------------------------- alignment
def align_latest(grid_ns: np.ndarray, times_ns: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample a topic onto step times: each step takes the latest message at or before it, never a later one.

    Args:
        grid_ns: ``(K,)`` int64 step times, ns.
        times_ns: ``(n,)`` int64 message times, ns, sorted ascending (ties: the later one in
            ``values`` order wins, as it was logged last).
        values: ``(n, w)`` the messages' values.

    Returns:
        ``(K, w)`` values (row 0's where there is none yet) and ``(K,)`` bool: the step has a value.
    """
    idx = np.searchsorted(times_ns, grid_ns, side="right") - 1
    valid = idx >= 0
    if len(times_ns) == 0:
        return np.zeros((len(grid_ns), values.shape[1] if values.ndim == 2 else 0)), valid
    return values[np.maximum(idx, 0)], valid


def step_grid(anchor_ns: int, last_ns: int, dt_ns: int) -> np.ndarray:
    """``(K,)`` int64 step times ``anchor + k * dt`` for every ``k >= 0`` with time ``<= last_ns``."""
    if last_ns < anchor_ns:
        return np.zeros(0, dtype=np.int64)
    k = (int(last_ns) - int(anchor_ns)) // int(dt_ns)
    return int(anchor_ns) + np.arange(k + 1, dtype=np.int64) * int(dt_ns)


def split_episodes(times_ns: np.ndarray, gap_ns: int | None = None, markers_ns: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Episode time ranges ``[start, end)`` of a log, ns.

    Args:
        times_ns: sorted message times of the state topics, ns.
        gap_ns: a silence longer than this between consecutive ``times_ns`` ends an episode.
        markers_ns: times of marker messages; each starts a new episode (a message at the
            marker's own time belongs to the new one).
    """
    if len(times_ns) == 0:
        return []
    cuts = [int(times_ns[0])]
    if gap_ns is not None:
        gaps = np.flatnonzero(np.diff(times_ns) > gap_ns)
        cuts.extend(int(times_ns[g + 1]) for g in gaps)
    if markers_ns is not None and len(markers_ns):
        inside = markers_ns[(markers_ns > times_ns[0]) & (markers_ns <= times_ns[-1])]
        cuts.extend(int(m) for m in inside)
    bounds = sorted(set(cuts)) + [int(times_ns[-1]) + 1]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


class _Column:
    """One referenced field of one topic: where its values sit in that topic's rows."""

    __slots__ = ("ref", "role", "width", "offset", "is_array")

    def __init__(self, ref: FieldRef, role: str) -> None:
        self.ref = ref
        self.role = role  # "state", "action" or "ground_truth"
        self.width = 0
        self.offset = 0
        self.is_array = False  # resolved to an array: features are named per element

    def names(self) -> list[str]:
        if self.is_array:
            return [self.ref.element_name(i) for i in range(self.width)]
        return [str(self.ref)]


class _Topic:
    """What is kept of one topic: message times and the referenced fields' values, compact.

    :meth:`settle` puts the messages in time order once the file is read, drops later copies of a
    log time already read (the first copy is kept), and keeps the times of what it found.
    """

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.columns: list[_Column] = []
        self.row_width: int | None = None  # fixed by the first message
        self.times = array("q")
        self.values = array("d")
        self.skipped: dict[str, int] = {}
        self._settled: tuple[np.ndarray, np.ndarray] | None = None
        self.late_ns = np.zeros(0, dtype=np.int64)  # times of messages read after a later one
        self.dup_ns = np.zeros(0, dtype=np.int64)  # times read again (the copies dropped)
        self.conflict_ns = np.zeros(0, dtype=np.int64)  # of those, the copies whose values differ
        self.interval_ns: float | None = None  # median time between messages

    def settle(self) -> None:
        """Sort by time (stably), drop repeated times (keeping the first copy read), note the rest."""
        t = np.frombuffer(self.times, dtype=np.int64) if len(self.times) else np.zeros(0, dtype=np.int64)
        w = self.row_width or 0
        v = np.frombuffer(self.values, dtype=np.float64).reshape(len(t), w) if len(t) else np.zeros((0, w))
        if len(t) > 1:
            order = np.argsort(t, kind="stable")
            st = t[order]
            dup = np.zeros(len(t), dtype=bool)
            dup[1:] = st[1:] == st[:-1]
            if dup.any():
                first = np.maximum.accumulate(np.where(dup, 0, np.arange(len(t))))
                vs = v[order]
                same = (vs == vs[first]) | (np.isnan(vs) & np.isnan(vs[first]))
                self.dup_ns = st[dup]
                self.conflict_ns = st[dup & ~same.all(axis=1)]
            # read after a later message (and not a repeated time): put back in order
            seen_max = np.maximum.accumulate(t)
            late = np.zeros(len(t), dtype=bool)
            late[1:] = t[1:] < seen_max[:-1]
            late[order[dup]] = False
            self.late_ns = np.sort(t[late])
            keep = order[~dup]
            t, v = t[keep], v[keep]
            if len(t) > 1:
                self.interval_ns = float(np.median(np.diff(t)))
        self._settled = (t, v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (n,) int64 sorted and distinct, values (n, row_width) float64): the settled messages."""
        if self._settled is None:
            self.settle()
        assert self._settled is not None
        return self._settled


#: What :meth:`ForeignLog.iter_episodes` says of a topic's repeated, disagreeing and late messages.
_COPY_WORDS = (
    "read more than once; the extra copies dropped, the first kept",
    "have copies that disagree; the first read was kept",
    "read out of time order; put back in order",
)


def _dt_ns(rate_hz: float) -> int:
    return max(1, int(round(1e9 / rate_hz)))


def _gather(aligned: Mapping[str, np.ndarray], cols: Sequence[_Column], n: int) -> np.ndarray:
    """``(n, sum(widths))`` the columns' aligned values side by side, in ``cols`` order."""
    if not cols:
        return np.zeros((n, 0))
    return np.concatenate([aligned[c.ref.topic][:, c.offset : c.offset + c.width] for c in cols], axis=1)


def _runs(
    eid: int, start_ns: int, grid: np.ndarray, ok: np.ndarray, obs: np.ndarray, act: np.ndarray | None, gt: np.ndarray
) -> Iterator[Episode]:
    """The maximal runs of usable steps of one episode, as Episodes (``first_step`` = grid index)."""
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]])
    md = {"episode_id": str(eid), "start_time_ns": str(int(start_ns)), "source": "mcap"}
    for s, e in zip(starts.tolist(), stops.tolist(), strict=True):
        sl, tr = slice(s, e + 1), slice(s, e)
        n = e - s
        yield Episode(
            episode_id=eid,
            observations=obs[sl],
            actions=None if act is None else act[tr],
            rewards=np.full(n, np.nan),
            terminations=np.zeros(n, dtype=bool),
            truncations=np.zeros(n, dtype=bool),
            # transition t -> t+1 is perturbed when the truth says so at step t+1
            perturbed=gt[s + 1 : e + 1].copy(),
            log_times_ns=grid[sl].copy(),
            first_step=int(s),
            metadata=md,
            complete=True,
        )
