"""``McapRecorder``: a gymnasium wrapper that writes every step of an env to an episode log.

The wrapper is transparent: ``reset`` and ``step`` return exactly what the wrapped env returned.
What it writes follows :mod:`oodd_logs.io.logformat`: per step, the observation the agent saw *before*
the action, the action, the reward and end flags it produced, and the ground truth ``perturbed``
(``info["oodd_perturbed"]`` from a :class:`~oodd_logs.recorders.PerturbationWrapper` underneath,
else its ``perturbed`` attribute, else False). When an episode ends its final observation is
written and the file flushed, so a crash loses at most the episode in progress.

Crash safety, decided here: a recorder given a *path* writes non-atomically (``atomic=False``), to
the final name, because it runs inside an agent's process that may die at any time, and a log
whose writer never finished still reads back (the reader salvages every flushed episode). A
caller who wants all-or-nothing output (``oodd-logs record``) passes its own atomic
:class:`~oodd_logs.io.logformat.EpisodeWriter`, which writes to a temporary name and renames on
``finish()``. Either way the file is finished by ``close()``, or, if the user forgets, when the
recorder is garbage-collected or the interpreter exits (``weakref.finalize``).
"""

from __future__ import annotations

import os
import weakref
from typing import Any

import gymnasium as gym
import numpy as np

import oodd_logs
from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.logformat import DEFAULT_START_NS, EpisodeWriter, LogHeader
from oodd_logs.io.names import default_names, given_names, known_names, names_metadata
from oodd_logs.io.spaces import SpaceSpec

from .wrappers import EPISODE_INFO_KEY, PERTURBED_INFO_KEY

__all__ = ["McapRecorder", "make_header", "env_names", "env_dt_ns", "env_id_of", "DEFAULT_DT_NS"]

#: Step time when the env states none: 1/50 s.
DEFAULT_DT_NS = 20_000_000


def env_dt_ns(env: gym.Env) -> int:
    """Time between steps, ns: ``unwrapped.tau`` or ``.dt`` (s), else ``1/metadata["render_fps"]``, else 1/50 s."""
    base = env.unwrapped
    for name in ("tau", "dt"):
        v = getattr(base, name, None)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
            return int(round(float(v) * 1e9))
    fps = (getattr(base, "metadata", None) or {}).get("render_fps")
    if isinstance(fps, (int, float)) and fps > 0:
        return int(round(1e9 / float(fps)))
    return DEFAULT_DT_NS


def env_id_of(env: gym.Env) -> str:
    """The env's registered id, or its class name for an unregistered env."""
    spec = env.spec or env.unwrapped.spec
    return spec.id if spec is not None else type(env.unwrapped).__name__


def make_header(env: gym.Env, metadata: dict[str, Any] | None = None, dt_ns: int | None = None) -> LogHeader:
    """The :class:`~oodd_logs.io.logformat.LogHeader` of a log of ``env``.

    ``metadata`` values are turned into strings; ``software_version`` and ``created_by`` are
    filled in unless given.
    """
    md = {str(k): str(v) for k, v in (metadata or {}).items()}
    md.setdefault("software_version", oodd_logs.__version__)
    md.setdefault("created_by", "oodd_logs.recorders.McapRecorder")
    env_id = md.get("env_id") or env_id_of(env)
    md["env_id"] = env_id
    obs_space, act_space = SpaceSpec.from_gym(env.observation_space), SpaceSpec.from_gym(env.action_space)
    for key, value in names_metadata(*env_names(env, env_id, obs_space, act_space)).items():
        md.setdefault(key, value)
    return LogHeader(
        env_id=env_id,
        observation_space=obs_space,
        action_space=act_space,
        dt_ns=int(dt_ns) if dt_ns is not None else env_dt_ns(env),
        metadata=md,
    )


def env_names(env: gym.Env, env_id: str, obs_space: SpaceSpec, act_space: SpaceSpec) -> tuple[list[str], list[str]]:
    """Component names of an env's observation and action: the env's own ``observation_names`` /
    ``action_names`` attributes where it has them, else :data:`oodd_logs.io.names.KNOWN_NAMES`,
    else ``obs[i]`` / ``action[i]``."""
    base = env.unwrapped
    out = []
    for attr, space, role, prefix in (("observation_names", obs_space, "observation", "obs"),
                                      ("action_names", act_space, "action", "action")):
        own = getattr(base, attr, None)
        names = given_names(list(own), space) if isinstance(own, (list, tuple)) else None
        out.append(names or known_names(env_id, space, role) or default_names(space, prefix))
    return out[0], out[1]


class _State:
    """What the finalizer needs, held apart from the wrapper so the finalizer keeps no reference to it."""

    __slots__ = ("writer", "last_obs", "last_perturbed", "open", "closed")

    def __init__(self, writer: EpisodeWriter) -> None:
        self.writer = writer
        self.last_obs: Any = None
        self.last_perturbed = False
        self.open = False
        self.closed = False


def _finish(state: _State) -> None:
    """End the open episode with its last observation and finish the file (idempotent)."""
    if state.closed or state.writer.finished:  # the caller may have finished or aborted its own writer
        state.closed = True
        return
    state.closed = True
    if state.open:
        state.writer.end_episode(state.last_obs, state.last_perturbed)
        state.open = False
    state.writer.finish()


class McapRecorder(gym.Wrapper):
    """Records every step of ``env`` to an MCAP episode log, returning every result unchanged.

    Args:
        env: env with Box, Discrete or MultiDiscrete observation and action spaces.
        path_or_writer: output path (written non-atomically, see the module docstring) or an open
            :class:`~oodd_logs.io.logformat.EpisodeWriter` (the recorder finishes it on close).
        scenario_metadata: file metadata (scenario, noise_std, seed, policy, ...); values become
            strings. Ignored when a writer is given (its header is already written).
        dt_ns: time between steps, ns (default: :func:`env_dt_ns`).
        start_ns: log time of the first step, ns.
        atomic: for a path, write to a temporary name and rename on close instead.
        chunk_size: MCAP chunk size, bytes.

    Episode metadata: ``seed`` (the reset seed, ``"none"`` if not given) plus whatever a wrapper
    underneath puts in ``info["oodd_episode"]`` at reset (the perturbation wrapper puts its
    parameter, value and scheduled onset there).

    A ``reset`` while an episode is open ends that episode at its last observation first; so does
    ``close``. Those episodes end without ``terminated``/``truncated`` set, which says truthfully
    that the env did not end them.
    """

    def __init__(
        self,
        env: gym.Env,
        path_or_writer: str | os.PathLike[str] | EpisodeWriter,
        *,
        scenario_metadata: dict[str, Any] | None = None,
        dt_ns: int | None = None,
        start_ns: int = DEFAULT_START_NS,
        atomic: bool = False,
        chunk_size: int = 1 << 20,
    ) -> None:
        super().__init__(env)
        if isinstance(path_or_writer, EpisodeWriter):
            writer = path_or_writer
        else:
            try:
                header = make_header(env, scenario_metadata, dt_ns)
            except LogFormatError as exc:  # an unsupported space: say which file was to be written
                raise ConfigError(f"{os.fspath(path_or_writer)}: cannot record {env_id_of(env)}: {exc}") from None
            writer = EpisodeWriter(path_or_writer, header, start_ns=start_ns, chunk_size=chunk_size, atomic=atomic)
        self.writer = writer
        self._state = _State(writer)
        self._finalizer = weakref.finalize(self, _finish, self._state)
        self.episode_id: int | None = None

    @property
    def path(self) -> str:
        return self.writer.path

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        st = self._state
        if st.closed:
            raise RuntimeError(f"{self.writer.path}: recorder is closed")
        if st.open:
            self.writer.end_episode(st.last_obs, st.last_perturbed)
            st.open = False
        obs, info = self.env.reset(seed=seed, options=options)
        md = {"seed": "none" if seed is None else str(int(seed))}
        md.update({str(k): str(v) for k, v in info.get(EPISODE_INFO_KEY, {}).items()})
        self.episode_id = self.writer.begin_episode(md)
        st.open = True
        st.last_obs = _snapshot(obs)
        st.last_perturbed = False
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        st = self._state
        if not st.open:
            raise RuntimeError(f"{self.writer.path}: step() outside an episode; call reset() first")
        obs, reward, terminated, truncated, info = self.env.step(action)
        perturbed = info.get(PERTURBED_INFO_KEY)
        if perturbed is None:
            perturbed = _wrapper_attr(self.env, "perturbed", False)
        perturbed = bool(perturbed)
        self.writer.add_step(st.last_obs, action, reward, terminated, truncated, perturbed)
        st.last_obs = _snapshot(obs)
        st.last_perturbed = perturbed
        if terminated or truncated:
            self.writer.end_episode(st.last_obs, perturbed)  # flushes: the episode is safe on disk
            st.open = False
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Finish the log file (ending an open episode at its last observation), then close the env."""
        try:
            self._finalizer()
        finally:
            super().close()

    def abort(self) -> None:
        """Stop recording without finishing: an atomic writer removes its temporary file."""
        self._finalizer.detach()
        self._state.closed = True
        self.writer.abort()


def _snapshot(obs: Any) -> Any:
    """``obs`` as it is now: the env may reuse its array for the next step; scalars cannot change."""
    t = type(obs)
    if t is np.ndarray:
        return obs.copy()
    if t is int or t is float or isinstance(obs, np.generic):
        return obs
    return np.array(obs, copy=True)


def _wrapper_attr(env: gym.Env, name: str, default: Any) -> Any:
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return default
