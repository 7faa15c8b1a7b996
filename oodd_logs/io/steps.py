"""The steps of episode logs: parsing one step message, and keeping an episode's steps while it is read.

:func:`_parse_step` checks a message against the step schema (fast path for valid ones);
:class:`_Accumulator` holds an open episode's steps, :class:`_Done` what is kept of one handed
out, so later copies of its steps are recognised; the ``_warn_*`` helpers count and name what is
wrong in a :class:`~oodd_logs.io.reader.ReadReport`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from oodd_logs.io.reader import ReadReport


class _Accumulator:
    """The steps of one open episode, as Python lists until the episode completes.

    ``index`` maps each step read to its position in the lists, so a later copy is dropped at once
    (built only once a step is not the latest so far: an episode read in order never needs it);
    ``final_step`` is the step of the final observation once read, and ``below`` counts the
    distinct steps read up to it, so the episode is complete when ``below == final_step + 1``,
    whatever order its chunks came in.
    """

    __slots__ = (
        "steps", "obs", "act", "rew", "term", "trunc", "pert", "times", "prints", "index",
        "final", "final_step", "below", "max_step", "late", "dups", "conflicts", "start_ns",
    )

    def __init__(self, start_ns: int) -> None:
        self.steps: list[int] = []
        self.obs: list[Any] = []
        self.act: list[Any] = []
        self.rew: list[Any] = []
        self.term: list[bool] = []
        self.trunc: list[bool] = []
        self.pert: list[bool] = []
        self.times: list[int] = []
        self.prints: list[int] = []  # fingerprint of each step's message (bytes and log time)
        self.index: dict[int, int] | None = None  # built once a step comes that is not after all others
        self.final = False
        self.final_step: int | None = None
        self.below = 0
        self.max_step = -1
        self.late: list[int] = []  # steps read after a later step of the episode
        self.dups: list[int] = []  # steps read again (copies dropped)
        self.conflicts: list[int] = []  # of those, the copies that differ from the one kept
        self.start_ns = start_ns  # the episode's start on the log clock, from its first message read


@dataclass
class _Done:
    """What is kept of an episode already handed out: enough to recognise later copies of its steps."""

    final_step: int
    prints: dict[int, int]  # step -> fingerprint, for the steps read (sparse: a step index may be huge)
    dups: list[int] = field(default_factory=list)
    conflicts: list[int] = field(default_factory=list)
    strays: list[int] = field(default_factory=list)
    start_ns: int = 0

    @classmethod
    def of(cls, acc: _Accumulator) -> _Done:
        final = acc.final_step if acc.final_step is not None else acc.max_step
        prints = {s: fp for s, fp in zip(acc.steps, acc.prints, strict=True) if s <= final}
        return cls(final, prints, start_ns=acc.start_ns)

    def late_copy(self, step: int, fp: int) -> None:
        """A step read after its episode was handed out: a copy (or a conflicting one)."""
        known = self.prints.get(step)
        if step > self.final_step or known is None:
            self.strays.append(step)
            return
        self.dups.append(step)
        if known != fp:
            self.conflicts.append(step)


_INT64 = 1 << 63
_NUMBER_TYPES = {float, int}


def _json_number(v: Any) -> bool:
    """A JSON number a float array can hold: float, or int within int64 (bools are not numbers here)."""
    t = type(v)
    return t is float or (t is int and -_INT64 <= v < _INT64)


def _json_value(v: Any, what: str) -> Any:
    """A step's observation or action: null, a number, or a flat list of numbers."""
    if v is None or _json_number(v):
        return v
    if type(v) is list:
        types = set(map(type, v))  # C-speed scan; most arrays are all float
        if types <= _NUMBER_TYPES and (int not in types or all(-_INT64 <= x < _INT64 for x in v if type(x) is int)):
            return v
    raise ValueError(f"{what} is not a number or a flat array of numbers")


def _ok_value(v: Any) -> bool:
    """``v`` is what :func:`_json_value` accepts (the fast check; the slow one says why not)."""
    t = type(v)
    if t is list:
        types = set(map(type, v))  # C-speed scan; most arrays are all float
        return types <= _NUMBER_TYPES and (int not in types or all(-_INT64 <= x < _INT64 for x in v if type(x) is int))
    return v is None or t is float or (t is int and -_INT64 <= v < _INT64)


def _parse_step(payload: Any) -> tuple[int, int, Any, Any, Any, bool, bool, bool]:
    """(episode_id, step, observation, action, reward, terminated, truncated, perturbed) of one
    step message; raises ValueError for anything the step schema does not allow."""
    try:
        m = json.loads(payload)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    if type(m) is not dict:
        raise ValueError(f"payload is a JSON {type(m).__name__}, not an object")
    try:
        eid, step, obs, act, pert = m["episode_id"], m["step"], m["observation"], m["action"], m["perturbed"]
    except KeyError as exc:
        raise ValueError(f"no {exc.args[0]!r}") from None
    get = m.get
    rew, term, trunc = get("reward"), get("terminated", False), get("truncated", False)
    if (
        type(eid) is int and type(step) is int and 0 <= eid < _INT64 and 0 <= step < _INT64
        and type(term) is bool and type(trunc) is bool and type(pert) is bool
        and (rew is None or _json_number(rew)) and _ok_value(obs) and _ok_value(act)
    ):
        return eid, step, obs, act, rew, term, trunc, pert
    # the slow path only says what is wrong
    if type(eid) is not int or not 0 <= eid < _INT64:
        raise ValueError(f"episode_id {_short(eid)} is not a non-negative integer")
    if type(step) is not int or not 0 <= step < _INT64:
        raise ValueError(f"step {_short(step)} is not a non-negative integer")
    if rew is not None and not _json_number(rew):
        raise ValueError(f"reward {_short(rew)} is not a number")
    for key, v in (("terminated", term), ("truncated", trunc), ("perturbed", pert)):
        if type(v) is not bool:
            raise ValueError(f"{key} {_short(v)} is not true or false")
    _json_value(obs, "observation")
    _json_value(act, "action")
    raise ValueError("not a valid step")  # unreachable: one check above failed


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 30 else text[:27] + "..."


def _warn_copies(report: ReadReport, eid: int, dups: list[int], conflicts: list[int]) -> None:
    """Count and name the extra copies of an episode's steps that were dropped."""
    if dups:
        report.duplicate_steps += len(dups)
        n = len(dups)
        report.warn(
            f"episode {eid}: step(s) {_ranges(np.unique(dups))} read more than once; "
            f"{n} extra cop{'y' if n == 1 else 'ies'} dropped, the first kept"
        )
    if conflicts:
        report.conflicting_steps += len(conflicts)
        report.warn(
            f"episode {eid}: the copies of step(s) {_ranges(np.unique(conflicts))} disagree "
            "(other content or log time); the first read was kept"
        )


def _warn_strays(report: ReadReport, eid: int, steps: np.ndarray, n: int, final: int) -> None:
    """Steps after an episode's final observation: a second, disagreeing copy of the episode."""
    report.duplicate_steps += n
    report.conflicting_steps += n
    report.warn(
        f"episode {eid}: step(s) {_ranges(steps)} come after its final observation (step {final}); "
        "dropped as a conflicting copy"
    )


def _intervals(pairs: list[tuple[int, int]]) -> str:
    """'steps 0-4, 9' for the inclusive step ranges [(0, 4), (9, 9)], 'step 9' for one (at most 5 ranges shown)."""
    out = [f"{a}" if a == b else f"{a}-{b}" for a, b in pairs]
    word = "step" if len(pairs) == 1 and pairs[0][0] == pairs[0][1] else "steps"
    return f"{word} " + ", ".join(out[:5]) + (f" (+{len(out) - 5} more)" if len(out) > 5 else "")


def _ranges(steps: np.ndarray) -> str:
    """'3, 7-9' for steps [3, 7, 8, 9] (at most 5 ranges shown)."""
    out: list[str] = []
    if steps.size == 0:
        return ""
    a = b = int(steps[0])
    for s in map(int, steps[1:]):
        if s == b + 1:
            b = s
            continue
        out.append(f"{a}" if a == b else f"{a}-{b}")
        a = b = s
    out.append(f"{a}" if a == b else f"{a}-{b}")
    return ", ".join(out[:5]) + (f" (+{len(out) - 5} more)" if len(out) > 5 else "")
