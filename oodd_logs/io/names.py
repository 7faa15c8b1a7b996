"""Names of the observation and action components of a log, one per flat value.

A log names its components in its ``oodd.log`` record (``observation_names``, ``action_names``:
JSON lists, one name per Box value, one for a Discrete space, one per MultiDiscrete component);
the recorders write them, and a foreign log's are its field paths as the log spec writes them.
A log without them (written before names were recorded, or by another writer) gets the names of
its environment where oodd-logs knows them (:data:`KNOWN_NAMES`), else ``obs[i]`` / ``action[i]``
(``obs`` / ``action`` for a single Discrete value).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from oodd_logs.io.spaces import DISCRETE, SpaceSpec

__all__ = ["KNOWN_NAMES", "KNOWN_INVARIANT", "OBSERVATION_NAMES_KEY", "ACTION_NAMES_KEY", "INVARIANT_KEY",
           "num_components", "default_names", "known_names", "given_names", "component_names",
           "invariant_components", "names_metadata"]

#: ``oodd.log`` metadata keys of the names (JSON lists of strings).
OBSERVATION_NAMES_KEY = "observation_names"
ACTION_NAMES_KEY = "action_names"

#: Component names of environments whose layout is documented, by gymnasium id without its
#: version suffix: ``(observation names, action names)``.
KNOWN_NAMES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "CartPole": (("cart position", "cart velocity", "pole angle", "pole angular velocity"), ("push",)),
    "MountainCar": (("position", "velocity"), ("acceleration",)),
    "MountainCarContinuous": (("position", "velocity"), ("force",)),
    "Pendulum": (("cos angle", "sin angle", "angular velocity"), ("torque",)),
    "Acrobot": (("cos theta1", "sin theta1", "cos theta2", "sin theta2", "theta1 angular velocity",
                 "theta2 angular velocity"), ("torque",)),
    "oodd/GridWorld": (("cell",), ("move",)),
}


#: ``oodd.log`` metadata key of the observation components whose absolute value the dynamics do
#: not depend on (a JSON list of names).
INVARIANT_KEY = "shift_invariant_observations"

#: Observation components whose absolute value does not enter an environment's dynamics: a
#: cart's position on CartPole's flat track (the episode ends at its edges, but no force depends
#: on where the cart is). MountainCar's position does enter them, through the hill.
KNOWN_INVARIANT: dict[str, tuple[str, ...]] = {
    "CartPole": ("cart position",),
}


def num_components(space: SpaceSpec | None) -> int:
    """Named components of a space: its flat values (one for Discrete)."""
    if space is None:
        return 0
    return 1 if space.kind == DISCRETE else space.flat_size


def default_names(space: SpaceSpec | None, prefix: str) -> list[str]:
    """``prefix[i]`` per component, or ``prefix`` alone for a single Discrete value."""
    if space is None:
        return []
    if space.kind == DISCRETE:
        return [prefix]
    return [f"{prefix}[{i}]" for i in range(space.flat_size)]


def _base_id(env_id: str) -> str:
    head, sep, tail = env_id.rpartition("-v")
    return head if sep and tail.isdigit() else env_id


def known_names(env_id: str, space: SpaceSpec | None, role: str) -> list[str] | None:
    """The :data:`KNOWN_NAMES` of ``env_id`` for ``role`` (``"observation"`` or ``"action"``),
    or None when the environment is unknown or its space has another number of components."""
    known = KNOWN_NAMES.get(_base_id(env_id or ""))
    if known is None or space is None:
        return None
    names = list(known[0] if role == "observation" else known[1])
    return names if len(names) == num_components(space) else None


def _name_list(value: Any) -> list[str] | None:
    """A metadata value as a list of non-empty names (a JSON list of strings, or the list
    itself), else None."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            return None
    if not isinstance(value, list) or not all(isinstance(n, str) and n for n in value):
        return None
    return list(value)


def given_names(value: Any, space: SpaceSpec | None) -> list[str] | None:
    """Names from a metadata value (a JSON list of strings, or the list itself) when they fit
    ``space``, else None."""
    if space is None:
        return None
    names = _name_list(value)
    return names if names is not None and len(names) == num_components(space) else None


def component_names(
    metadata: Mapping[str, str], env_id: str, observation_space: SpaceSpec | None, action_space: SpaceSpec | None,
) -> tuple[list[str], list[str]]:
    """``(observation names, action names)`` of a log: its own, else its environment's known
    ones, else ``obs[i]`` / ``action[i]``."""
    out = []
    for key, space, role, prefix in ((OBSERVATION_NAMES_KEY, observation_space, "observation", "obs"),
                                     (ACTION_NAMES_KEY, action_space, "action", "action")):
        names = given_names(metadata.get(key), space) or known_names(env_id, space, role)
        out.append(names or default_names(space, prefix))
    return out[0], out[1]


def invariant_components(
    metadata: Mapping[str, str], env_id: str, observation_space: SpaceSpec | None, observation_names: Sequence[str],
) -> list[str]:
    """Names of the observation components a log declares shift-invariant (:data:`INVARIANT_KEY`),
    else those :data:`KNOWN_INVARIANT` knows for its environment, kept where the log has them;
    none for non-Box observations."""
    if observation_space is None or observation_space.kind == DISCRETE:
        return []
    declared = _name_list(metadata.get(INVARIANT_KEY))
    if declared is None:
        declared = list(KNOWN_INVARIANT.get(_base_id(env_id or ""), ()))
    return [n for n in declared if n in observation_names]


def names_metadata(observation_names: Sequence[str], action_names: Sequence[str]) -> dict[str, str]:
    """The ``oodd.log`` entries that record the names."""
    return {OBSERVATION_NAMES_KEY: json.dumps(list(observation_names)), ACTION_NAMES_KEY: json.dumps(list(action_names))}
