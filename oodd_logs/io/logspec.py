"""The log spec: where a foreign log's state and actions are, how it splits into episodes, the step rate.

:class:`LogSpec` is checked whole when built (from a dict, a TOML file or command-line options),
so a bad spec fails before any file is read; :func:`resolve_spec` merges the options given with a
model's stored spec.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError
from oodd_logs.io.fields import FieldRef

__all__ = [
    "LogSpec",
    "MAX_RATE_HZ",
    "MAX_GAP_S",
    "GRID_STEPS_PER_MESSAGE",
    "MIN_GRID_STEPS",
    "parse_duration",
    "spec_from_options",
    "resolve_spec",
    "median_rate",
]

# ---------------------------------------------------------------------------------------- units
_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zµ]*)\s*$")
_DURATION_UNITS = {
    "": 1.0, "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
    "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9,
    "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0, "h": 3600.0, "hour": 3600.0,
}


def parse_duration(text: str | float | int) -> float:
    """A duration in seconds from ``"2s"``, ``"500ms"``, ``"1.5min"``, ``"250us"`` or a bare number (s).

    Raises:
        ConfigError: not a positive duration.
    """
    if isinstance(text, bool):
        raise ConfigError(f"not a duration: {text!r}")
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        m = _DURATION.match(str(text).lower())
        if m is None or m.group(2) not in _DURATION_UNITS:
            raise ConfigError(f"not a duration: {text!r} (write e.g. 2s, 500ms, 1.5min)")
        value = float(m.group(1)) * _DURATION_UNITS[m.group(2)]
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"a duration must be positive, got {text!r}")
    return value


def _parse_rate(value: Any, where: str) -> float:
    """Hz from a number or a string like ``"50"`` / ``"50Hz"``."""
    if isinstance(value, bool):
        raise ConfigError(f"{where}: rate must be a number of Hz, got {value!r}")
    text = str(value).strip().lower()
    if text.endswith("hz"):
        text = text[:-2].strip()
    try:
        hz = float(text)
    except ValueError:
        raise ConfigError(f"{where}: rate must be a number of Hz, got {value!r}") from None
    if not math.isfinite(hz) or hz <= 0:
        raise ConfigError(f"{where}: rate must be positive, got {value!r}")
    if hz > MAX_RATE_HZ:
        raise ConfigError(f"{where}: rate {hz:g} Hz is above {MAX_RATE_HZ:g} Hz, finer than the logs' nanosecond clock")
    return hz


#: The fastest step rate (1 GHz: one step per nanosecond of log time).
MAX_RATE_HZ = 1e9
#: The longest episode gap, s (about 30 years; leave the gap out to not split at gaps).
MAX_GAP_S = 1e9
#: A step grid may hold at most this many steps per message of the state topics (or
#: :data:`MIN_GRID_STEPS`, whichever is more): a rate far above the topics' own cuts a small
#: log into more steps than memory holds.
GRID_STEPS_PER_MESSAGE = 100
MIN_GRID_STEPS = 100_000


# ---------------------------------------------------------------------------------------- the spec
_SPEC_KEYS = ("state", "action", "rate", "episode_gap", "episode_topic", "ground_truth", "dtype", "env_id")


@dataclass(frozen=True)
class LogSpec:
    """Where the state and actions are in a foreign log, how it splits into episodes, and the step rate.

    The dict / TOML form uses the keys ``state``, ``action``, ``rate``, ``episode_gap``,
    ``episode_topic``, ``ground_truth``, ``dtype``, ``env_id`` (see ``docs/foreign-logs.md``).

    Attributes:
        state: ``TOPIC:PATH`` of each state field, in feature order; at least one. The first
            field's topic defines the step grid (its median rate, unless ``rate_hz`` is set).
        action: ``TOPIC:PATH`` of each action field; empty for a log read without actions.
        rate_hz: step rate, Hz; None = the first state topic's median message rate.
        episode_gap_s: split episodes where the state topics fall silent for longer than this, s;
            None = no split at gaps.
        episode_topic: split episodes at every message on this topic (its content is not read);
            None = no marker topic.
        ground_truth: ``TOPIC:PATH`` of a boolean (or 0/1) field that is true while the dynamics
            are perturbed; None = no ground truth (``perturbed`` all False).
        dtype: observation and action dtype, ``float64`` or ``float32``.
        env_id: the name the logs get as an "environment"; None = derived from the state topics.
    """

    state: tuple[str, ...]
    action: tuple[str, ...] = ()
    rate_hz: float | None = None
    episode_gap_s: float | None = None
    episode_topic: str | None = None
    ground_truth: str | None = None
    dtype: str = "float64"
    env_id: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", tuple(str(s) for s in _as_list(self.state)))
        object.__setattr__(self, "action", tuple(str(s) for s in _as_list(self.action)))
        if not self.state:
            raise ConfigError(
                "a log spec needs at least one state field (--state TOPIC:FIELD, or `state = [...]` in the spec file)"
            )
        for s in self.state:
            FieldRef.parse(s, "state field")
        for a in self.action:
            FieldRef.parse(a, "action field")
        if self.ground_truth is not None:
            FieldRef.parse(self.ground_truth, "ground-truth field")
        if self.rate_hz is not None:
            object.__setattr__(self, "rate_hz", _parse_rate(self.rate_hz, "log spec"))
        if self.episode_gap_s is not None:
            object.__setattr__(self, "episode_gap_s", parse_duration(self.episode_gap_s))
            if self.episode_gap_s > MAX_GAP_S:
                raise ConfigError(
                    f"episode gap {self.episode_gap_s:g} s is longer than {MAX_GAP_S:g} s; leave --episode-gap out "
                    "to not split at gaps"
                )
        if self.dtype not in ("float64", "float32"):
            raise ConfigError(f"log spec dtype must be float64 or float32, got {self.dtype!r}")
        names = list(self.state) + list(self.action) + ([self.ground_truth] if self.ground_truth else [])
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"log spec names field(s) more than once: {', '.join(dup)}")

    # ----------------------------------------------------------------- parsed views
    @property
    def state_fields(self) -> tuple[FieldRef, ...]:
        return tuple(FieldRef.parse(s) for s in self.state)

    @property
    def action_fields(self) -> tuple[FieldRef, ...]:
        return tuple(FieldRef.parse(a) for a in self.action)

    @property
    def ground_truth_field(self) -> FieldRef | None:
        return FieldRef.parse(self.ground_truth) if self.ground_truth else None

    @property
    def grid_topic(self) -> str:
        """The topic whose messages anchor (and by default pace) the step grid: the first state field's."""
        return self.state_fields[0].topic

    @property
    def state_topics(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.topic for f in self.state_fields))

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic whose messages are decoded (state, action, ground truth), in first-use order."""
        refs = list(self.state_fields) + list(self.action_fields)
        if self.ground_truth_field is not None:
            refs.append(self.ground_truth_field)
        return tuple(dict.fromkeys(r.topic for r in refs))

    @property
    def default_env_id(self) -> str:
        return self.env_id or "mcap:" + ",".join(self.state_topics)

    def with_rate(self, rate_hz: float) -> LogSpec:
        return replace(self, rate_hz=float(rate_hz))

    # ----------------------------------------------------------------- dict / TOML
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON / TOML types only (the artifact stores this)."""
        return {
            "state": list(self.state),
            "action": list(self.action),
            "rate": self.rate_hz,
            "episode_gap": self.episode_gap_s,
            "episode_topic": self.episode_topic,
            "ground_truth": self.ground_truth,
            "dtype": self.dtype,
            "env_id": self.env_id,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "log spec") -> LogSpec:
        """Read the dict form; unknown keys are an error naming ``source`` (e.g. the TOML file)."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"{source}: a log spec must be a table of keys, got {type(d).__name__}")
        unknown = sorted(set(d) - set(_SPEC_KEYS))
        if unknown:
            raise ConfigError(f"{source}: unknown log spec key(s) {', '.join(unknown)}; known: {', '.join(_SPEC_KEYS)}")
        try:
            return cls(
                state=tuple(_as_list(d.get("state", ()))),
                action=tuple(_as_list(d.get("action", ()))),
                rate_hz=d.get("rate"),
                episode_gap_s=d.get("episode_gap"),
                episode_topic=_opt_str(d.get("episode_topic")),
                ground_truth=_opt_str(d.get("ground_truth")),
                dtype=str(d.get("dtype") or "float64"),
                env_id=_opt_str(d.get("env_id")),
            )
        except ConfigError as exc:
            text = str(exc)
            raise ConfigError(text if text.startswith(source) else f"{source}: {text}") from None

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> LogSpec:
        """Read a spec file (TOML; the keys of :meth:`to_dict`, at top level or under ``[spec]``)."""
        return cls.from_dict(_load_toml(path), source=os.fspath(path))

    def describe(self) -> str:
        """One line: fields, rate, episode rule."""
        parts = [f"state {', '.join(self.state)}"]
        if self.action:
            parts.append(f"action {', '.join(self.action)}")
        parts.append(f"rate {self.rate_hz:g} Hz" if self.rate_hz else f"rate of {self.grid_topic}")
        if self.episode_gap_s:
            parts.append(f"episodes split at gaps > {self.episode_gap_s:g} s")
        if self.episode_topic:
            parts.append(f"episodes split at {self.episode_topic}")
        return "; ".join(parts)


def _as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    return list(value)


def _opt_str(value: Any) -> str | None:
    return None if value is None or value == "" else str(value)


def _load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = os.fspath(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise ConfigError(f"{path}: reading TOML spec files needs Python 3.11 or the tomli package") from None
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: " + ("is a directory, not a spec file" if os.path.isdir(path) else
                                         "no such spec file" if not os.path.exists(path) else
                                         "is not a regular file, not a spec file"))
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a valid TOML spec file ({exc})") from None
    if set(doc) == {"spec"} and isinstance(doc["spec"], dict):
        doc = doc["spec"]
    return doc


def spec_from_options(
    *,
    spec_file: str | os.PathLike[str] | None = None,
    state: Sequence[str] = (),
    action: Sequence[str] = (),
    rate: float | None = None,
    episode_gap: str | float | None = None,
    episode_topic: str | None = None,
    ground_truth: str | None = None,
) -> dict[str, Any] | None:
    """The spec fields a command line gives: the spec file's keys, overridden by each option given.

    Returns a *partial* spec dict (only what was given; :func:`resolve_spec` fills the rest from
    a model's stored spec), or None when nothing was given. Every value is checked here, so a bad
    option fails before any file is read.
    """
    out: dict[str, Any] = {}
    if spec_file is not None:
        doc = _load_toml(spec_file)
        LogSpec.from_dict(doc, source=os.fspath(spec_file))  # check it whole, with the file's name
        out.update({k: v for k, v in doc.items() if v is not None})
    if state:
        out["state"] = [str(s) for s in state]
    if action:
        out["action"] = [str(a) for a in action]
    if rate is not None:
        out["rate"] = _parse_rate(rate, "--rate")
    if episode_gap is not None:
        out["episode_gap"] = parse_duration(episode_gap)
    if episode_topic:
        out["episode_topic"] = str(episode_topic)
    if ground_truth:
        out["ground_truth"] = str(ground_truth)
    for s in out.get("state", []):
        FieldRef.parse(s, "--state")
    for a in out.get("action", []):
        FieldRef.parse(a, "--action")
    if out.get("ground_truth"):
        FieldRef.parse(out["ground_truth"], "--ground-truth")
    return out or None


def resolve_spec(given: LogSpec | Mapping[str, Any] | None, stored: Mapping[str, Any] | None = None) -> LogSpec | None:
    """The spec a run uses: ``stored`` (a model's, from training) with the fields ``given`` overridden.

    ``given`` may be partial (e.g. only a rate). None and None -> None: the log is read in oodd-logs'
    own format.
    """
    if isinstance(given, LogSpec):
        given = given.to_dict()
    if not given and not stored:
        return None
    merged: dict[str, Any] = dict(stored or {})
    merged.update({k: v for k, v in (given or {}).items() if v is not None})
    if not merged.get("state"):
        raise ConfigError(
            "the log spec names no state fields: give --state TOPIC:FIELD (or --spec FILE); "
            "list a log's fields with `oodd-logs topics FILE`"
        )
    return LogSpec.from_dict(merged, source="log spec")


def median_rate(times_ns: np.ndarray) -> float | None:
    """Messages per second from the median spacing of distinct message times, ns (robust to gaps
    and to a few late messages); None with fewer than two distinct times."""
    t = np.unique(np.asarray(times_ns, dtype=np.int64))
    if len(t) < 2:
        return None
    return 1e9 / float(np.median(np.diff(t)))


def _median_rate(times_ns: np.ndarray, topic: str, path: str) -> float:
    rate = median_rate(times_ns)
    if rate is None:
        raise ConfigError(
            f"{path}: cannot infer the step rate from {topic!r} ({len(times_ns)} message(s)); give --rate HZ"
        )
    return rate
