"""The episode log format on MCAP: names, schema, and the writer.

Everything a compatible writer needs is stated in ``docs/log-format.md``; this module holds the
same facts as named constants, so the reader, the recorders and the tests agree on them.

One file holds many episodes on one channel (:data:`EPISODE_TOPIC`). Each message is one step of
one episode, JSON-encoded with a ``jsonschema`` schema (:data:`STEP_SCHEMA`): the observation at
that step, the action taken from it, the reward and end flags that action produced, and the ground
truth ``perturbed``: whether that transition ran under perturbed dynamics. The last message of an
episode carries the final observation with ``action: null``. Times are integer nanoseconds:
episodes follow each other on one clock, ``log_time = episode_start + step * dt_ns``,
``publish_time = log_time``, ``sequence = step``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from oodd_logs.errors import LogFormatError
from oodd_logs.io.spaces import SpaceSpec

__all__ = [
    "FORMAT_VERSION",
    "EPISODE_TOPIC",
    "STEP_SCHEMA_NAME",
    "STEP_SCHEMA",
    "LOG_METADATA",
    "EPISODE_METADATA",
    "DEFAULT_START_NS",
    "LogHeader",
    "EpisodeWriter",
    "encode_value",
    "encode_step",
    "value_text",
]

FORMAT_VERSION = "1"
EPISODE_TOPIC = "/episode"
STEP_SCHEMA_NAME = "oodd_logs.EpisodeStep"
#: Metadata record names: one ``oodd.log`` record per file, one ``oodd.episode`` per episode.
LOG_METADATA = "oodd.log"
EPISODE_METADATA = "oodd.episode"
#: Metadata record of a scan's sidecar (which log and model it annotates, the format version).
SIDECAR_METADATA = "oodd"
#: Synthetic logs start their clock here (2026-01-01T00:00:00Z) unless told otherwise, so
#: viewers show plausible wall-clock times instead of 1970.
DEFAULT_START_NS = 1_767_225_600_000_000_000

_VALUE = {
    "oneOf": [
        {"type": "number"},
        {"type": "array", "items": {"type": "number"}},
        {"type": "null"},
    ]
}
STEP_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": STEP_SCHEMA_NAME,
    "description": "One step of one episode. The final message of an episode has action null.",
    "type": "object",
    "properties": {
        "episode_id": {"type": "integer", "description": "episode index within the file"},
        "step": {"type": "integer", "description": "step index within the episode, from 0"},
        "observation": {**_VALUE, "description": "observation at this step (flattened for Box)"},
        "action": {**_VALUE, "description": "action taken from this observation; null at the final step"},
        "reward": {"type": ["number", "null"], "description": "reward the action produced"},
        "terminated": {"type": "boolean", "description": "the action ended the episode in a terminal state"},
        "truncated": {"type": "boolean", "description": "the action ended the episode by a time limit"},
        "perturbed": {"type": "boolean", "description": "ground truth: this transition ran under perturbed dynamics"},
    },
    "required": ["episode_id", "step", "observation", "action", "perturbed"],
}


def encode_value(space: SpaceSpec, value: Any) -> Any:
    """A space element as a JSON value: int for Discrete, flat list for Box/MultiDiscrete.

    float32 values go through Python floats, whose ``repr`` round-trips them exactly.
    """
    if space.kind == "discrete":
        return int(value)
    arr = np.asarray(value)
    if space.kind == "box":
        # tolist() of float32/float64 already gives exact Python floats; skip the copy then
        if arr.dtype != np.float32 and arr.dtype != np.float64:
            arr = arr.astype(np.float64)
        return arr.ravel().tolist()
    return arr.astype(np.int64).ravel().tolist()


_STEP_JSON = (
    '{"episode_id":%d,"step":%d,"observation":%s,"action":%s,"reward":%s,'
    '"terminated":%s,"truncated":%s,"perturbed":%s}'
)
_BOOL_JSON = ("false", "true")


def _json_value(v: Any) -> str:
    """``json.dumps(v)`` for the values :func:`encode_value` makes (None, int, float, flat lists).

    The JSON encoder writes numbers with ``repr``; doing the same here, without its generic
    machinery, is the hot spot of recording. Non-finite floats (``repr`` gives ``nan``/``inf``,
    JSON wants ``NaN``/``Infinity``) and any other type go through ``json.dumps``.
    """
    t = type(v)
    if v is None:
        return "null"
    if t is int:
        return repr(v)
    if t is float:
        r = repr(v)
        return r if "n" not in r else json.dumps(v)
    if t is list:
        # Lists come from encode_value (tolist() of float64/int64 arrays): plain floats and ints,
        # whose repr is their JSON; 'n' appears only in nan/inf.
        r = ",".join(map(repr, v))
        if "n" not in r:
            return f"[{r}]"
    return json.dumps(v, separators=(",", ":"))


def encode_step(
    episode_id: int, step: int, observation: Any, action: Any, reward: Any, terminated: bool, truncated: bool, perturbed: bool
) -> bytes:
    """One step message's bytes: exactly ``json.dumps(msg, separators=(",", ":")).encode()``.

    ``observation`` and ``action`` are already encoded (:func:`encode_value`, or None).
    """
    return (
        _STEP_JSON
        % (
            int(episode_id),
            int(step),
            _json_value(observation),
            _json_value(action),
            _json_value(reward),
            _BOOL_JSON[bool(terminated)],
            _BOOL_JSON[bool(truncated)],
            _BOOL_JSON[bool(perturbed)],
        )
    ).encode()


def _null_text(value: Any) -> str:
    return "null"


def _box_text(value: Any) -> str:
    arr = np.asarray(value)
    if arr.dtype != np.float32 and arr.dtype != np.float64:
        arr = arr.astype(np.float64)
    items = arr.ravel().tolist()
    r = ",".join(map(repr, items))
    return f"[{r}]" if "n" not in r else json.dumps(items, separators=(",", ":"))  # nan/inf: NaN/Infinity


def _int_array_text(value: Any) -> str:
    return "[" + ",".join(map(repr, np.asarray(value).astype(np.int64).ravel().tolist())) + "]"


def value_text(space: SpaceSpec | None) -> Callable[[Any], str]:
    """The JSON text of an element of ``space``: ``json.dumps(encode_value(space, v))`` (None: ``null``).

    Picked once per file, so that a recorded step pays neither :func:`encode_value`'s dispatch nor
    the JSON encoder's; a test checks the text equals ``json.dumps`` on random and non-finite values.
    """
    if space is None:
        return _null_text
    if space.kind == "discrete":
        return "%d".__mod__  # int(v) as text, by a C method: no Python frame per step
    if space.kind == "box":
        return _box_text
    return _int_array_text


@dataclass(frozen=True)
class LogHeader:
    """What a file says about itself in its ``oodd.log`` metadata record.

    Attributes:
        env_id: the environment's id (e.g. ``CartPole-v1``).
        observation_space, action_space: the spaces; ``action_space`` is None when no actions.
        dt_ns: time between steps, ns.
        metadata: the whole record, string values (recorder settings, seeds, version, ...).
    """

    env_id: str
    observation_space: SpaceSpec
    action_space: SpaceSpec | None
    dt_ns: int
    metadata: dict[str, str]

    @property
    def component_names(self) -> tuple[list[str], list[str]]:
        """``(observation names, action names)``, one per component: the log's own where it
        records them, else its environment's known ones, else ``obs[i]`` / ``action[i]``
        (:func:`oodd_logs.io.names.component_names`)."""
        from oodd_logs.io.names import component_names

        return component_names(self.metadata, self.env_id, self.observation_space, self.action_space)

    def to_metadata(self) -> dict[str, str]:
        md = dict(self.metadata)
        md.update(
            format_version=FORMAT_VERSION,
            env_id=self.env_id,
            observation_space=self.observation_space.to_json(),
            action_space=self.action_space.to_json() if self.action_space is not None else "",
            dt_ns=str(int(self.dt_ns)),
        )
        return md

    @classmethod
    def from_metadata(cls, md: dict[str, str], source: str = "log") -> LogHeader:
        """The header a file's ``oodd.log`` record describes; LogFormatError naming ``source`` if malformed."""
        where = f"{source}: metadata record {LOG_METADATA!r}"
        try:
            obs = SpaceSpec.from_json(md["observation_space"], source=f"{where}: observation_space")
            act = SpaceSpec.from_json(md["action_space"], source=f"{where}: action_space") if md.get("action_space") else None
            dt = int(md["dt_ns"])
        except KeyError as exc:
            raise LogFormatError(f"{where} lacks {exc.args[0]!r}") from None
        except ValueError as exc:
            raise LogFormatError(f"{where} is malformed: {exc}") from None
        if not 0 < dt < 1 << 62:
            raise LogFormatError(f"{where} is malformed: dt_ns = {md['dt_ns'][:30]!r} is not a positive time step")
        return cls(md.get("env_id", "unknown"), obs, act, dt, dict(md))


# MCAP records the writer builds itself (https://mcap.dev/spec); little-endian throughout.
class EpisodeWriter:
    """Writes episodes into one MCAP file in the documented format.

    Lifecycle: the constructor opens the file and writes the header; then per episode
    ``begin_episode``, ``add_step`` per step and ``end_episode`` with the final observation,
    then ``finish()``. Each ``end_episode`` flushes, so a crash loses at most the current episode.
    The file is written under a temporary name and renamed into place by ``finish()``, unless
    ``atomic=False`` (a recorder that must leave a salvageable file if the process dies).

    The file is exactly what ``mcap.writer.Writer`` (zstd chunks, all indexes, statistics, summary
    offsets, CRCs on) writes for the same calls, byte for byte (a test checks it); the records
    are built by :class:`oodd_logs.io.mcapwrite.ChunkedWriter`, since ``Writer.add_message`` costs
    more per step than encoding the step does.

    Args:
        path: output file.
        header: file-level description; its metadata is written first.
        start_ns: log time of the first step, ns.
        chunk_size: MCAP chunk size in bytes (smaller chunks lose less on a crash).
        atomic: write to ``path + ".tmp"`` and rename on finish.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        header: LogHeader,
        *,
        start_ns: int = DEFAULT_START_NS,
        chunk_size: int = 1 << 20,
        atomic: bool = True,
    ) -> None:
        from oodd_logs.io.mcapwrite import ChunkedWriter

        self.path = os.fspath(path)
        self.header = header
        self._atomic = atomic
        self._tmp = self.path + ".tmp" if atomic else self.path
        self._obs_text = value_text(header.observation_space)
        self._act_text = value_text(header.action_space)
        self._stream: IO[bytes] = open(self._tmp, "wb")
        library = f"oodd-logs {header.metadata.get('software_version', '')}".strip()
        w = self._w = ChunkedWriter(self._stream, chunk_size=chunk_size, library=library)
        sid = w.register_schema(STEP_SCHEMA_NAME, "jsonschema", json.dumps(STEP_SCHEMA).encode())
        self._channel = w.register_channel(EPISODE_TOPIC, "json", sid)
        w.add_metadata(LOG_METADATA, header.to_metadata())
        self._clock_ns = int(start_ns)
        self._episode: int | None = None
        self._step = 0
        self._next_episode_id = 0
        self.episodes_written = 0
        self.steps_written = 0
        self._finished = False

    @property
    def dt_ns(self) -> int:
        return self.header.dt_ns

    @property
    def finished(self) -> bool:
        """``finish()`` or ``abort()`` has run; the file is closed."""
        return self._finished

    def begin_episode(self, metadata: dict[str, str] | None = None, episode_id: int | None = None) -> int:
        """Open an episode and write its ``oodd.episode`` metadata record; returns its id."""
        if self._episode is not None:
            raise RuntimeError("begin_episode() while an episode is open; call end_episode() first")
        eid = self._next_episode_id if episode_id is None else int(episode_id)
        self._next_episode_id = eid + 1
        md = {str(k): str(v) for k, v in (metadata or {}).items()}
        md["episode_id"] = str(eid)
        md["start_time_ns"] = str(self._clock_ns)
        self._w.add_metadata(EPISODE_METADATA, md)
        self._episode = eid
        self._step = 0
        return eid

    def _write(self, obs: str, action: str, reward: str, terminated: bool, truncated: bool, perturbed: bool) -> None:
        """Append one step's Message (fields already JSON text) to the open chunk."""
        data = (
            _STEP_JSON
            % (
                self._episode,
                self._step,
                obs,
                action,
                reward,
                _BOOL_JSON[bool(terminated)],
                _BOOL_JSON[bool(truncated)],
                _BOOL_JSON[bool(perturbed)],
            )
        ).encode()
        t = self._clock_ns
        self._w.add_message(self._channel, t, data, t, self._step)
        self._clock_ns = t + self.header.dt_ns
        self._step += 1
        self.steps_written += 1

    def add_step(
        self, observation: Any, action: Any, reward: float, terminated: bool, truncated: bool, perturbed: bool
    ) -> None:
        """Record one transition: ``observation`` at this step and the ``action`` taken from it."""
        if self._episode is None:
            raise RuntimeError("add_step() outside an episode; call begin_episode() first")
        r = repr(float(reward))
        if "n" in r:  # nan/inf: JSON's NaN/Infinity
            r = json.dumps(float(reward))
        self._write(self._obs_text(observation), self._act_text(action), r, terminated, truncated, perturbed)

    def end_episode(self, final_observation: Any, perturbed: bool = False) -> None:
        """Write the final observation (``action: null``), close the episode and flush to disk."""
        if self._episode is None:
            raise RuntimeError("end_episode() outside an episode")
        self._write(self._obs_text(final_observation), "null", "null", False, False, perturbed)
        self._episode = None
        self.episodes_written += 1
        self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to the OS, so a crash cannot lose it."""
        self._w.flush()

    def finish(self) -> None:
        """Write the summary and footer, close the file and rename it into place."""
        if self._finished:
            return
        self._finished = True
        self._w.finish()
        self._stream.close()
        if self._atomic:
            os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Close without finishing; an atomic writer removes its temporary file."""
        if self._finished:
            return
        self._finished = True
        self._stream.close()
        if self._atomic and os.path.exists(self._tmp):
            os.remove(self._tmp)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.finish()
        else:
            self.abort()
