"""Field paths into decoded messages: ``TOPIC:PATH`` references, following them, listing numeric fields.

A path is dotted field names with optional ``[i]`` indices (``pose.pose.position.x``, ``data[2]``);
it works the same on JSON values, protobuf messages and ROS messages (from MCAP or bags).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError

__all__ = ["FieldRef", "FieldInfo", "numeric_fields", "field_values"]

_TOKEN = re.compile(r"\[(-?\d+)\]|\.?([^.\[\]]+)")


@dataclass(frozen=True)
class FieldRef:
    """One ``TOPIC:PATH`` reference into a log's messages.

    ``PATH`` is a dotted path of field names with optional ``[i]`` element indices
    (``pose.pose.position.x``, ``transforms[0].transform.translation.z``, ``data[2]``); it may end
    at a numeric array (``data``), which expands to one value per element, and it may be empty
    (``/speed:``) for a message that is itself a number or an array of numbers (JSON).

    Attributes:
        topic: the channel's topic.
        path: the field path inside each message.
        tokens: the path split into names (str) and indices (int).
    """

    topic: str
    path: str
    tokens: tuple[str | int, ...] = field(compare=False, repr=False, default=())

    @classmethod
    def parse(cls, text: str, where: str = "field") -> FieldRef:
        """``"/odom:pose.pose.position.x"`` -> FieldRef; the topic is everything before the last ``:``."""
        text = str(text).strip()
        if ":" not in text:
            raise ConfigError(
                f"{where} {text!r} must be TOPIC:FIELD, e.g. /odom:pose.pose.position.x "
                "(list a log's fields with `oodd-logs topics FILE`)"
            )
        topic, path = text.rsplit(":", 1)
        topic, path = topic.strip(), path.strip()
        if not topic:
            raise ConfigError(f"{where} {text!r} has no topic before the ':'")
        return cls(topic, path, _parse_path(path, f"{where} {text!r}"))

    def __str__(self) -> str:
        return f"{self.topic}:{self.path}"

    def element_name(self, i: int) -> str:
        """Name of element ``i`` of an array-valued field: ``/imu:data[2]``."""
        return f"{self.topic}:{self.path}[{i}]"


def _parse_path(path: str, where: str) -> tuple[str | int, ...]:
    tokens: list[str | int] = []
    pos = 0
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        if m is None or m.end() == pos:
            raise ConfigError(f"{where}: cannot parse the field path at {path[pos:]!r}")
        if m.group(1) is not None:
            tokens.append(int(m.group(1)))
        else:
            name = m.group(2).strip()
            if not name:
                raise ConfigError(f"{where}: empty field name in {path!r}")
            tokens.append(name)
        pos = m.end()
    return tuple(tokens)


def _join(prefix: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else str(name)


def _is_message(v: Any) -> bool:
    return hasattr(v, "DESCRIPTOR") and hasattr(v, "ListFields")


def _is_ros2(v: Any) -> bool:
    """A ROS message: mcap-ros2-support's objects (slots and ``_type``) or rosbags' dataclasses (``__msgtype__``)."""
    return (hasattr(type(v), "__slots__") and hasattr(v, "_type")) or hasattr(type(v), "__msgtype__")


def _message_fields(v: Any) -> list[tuple[str, Any]]:
    if _is_message(v):
        return [(f.name, getattr(v, f.name)) for f in v.DESCRIPTOR.fields]
    if hasattr(type(v), "__msgtype__"):  # rosbags: a dataclass whose fields include __msgtype__
        import dataclasses

        return [(f.name, getattr(v, f.name)) for f in dataclasses.fields(v) if not f.name.startswith("__")]
    return [(s, getattr(v, s, None)) for s in type(v).__slots__]


def _is_sequence(v: Any) -> bool:
    if isinstance(v, (str, bytes, bytearray, Mapping)):
        return False
    return isinstance(v, (Sequence, np.ndarray)) or (hasattr(v, "__len__") and hasattr(v, "__getitem__") and not _is_message(v))


def _is_number(v: Any) -> bool:
    return isinstance(v, (bool, int, float, np.number, np.bool_))


@dataclass(frozen=True)
class FieldInfo:
    """A numeric field found in a message.

    Attributes:
        path: the field path (what follows ``TOPIC:`` in a spec).
        kind: ``number``, ``bool``, or ``array`` (numbers; expands to one feature per element).
        length: number of values (1 unless an array).
    """

    path: str
    kind: str
    length: int = 1

    def describe(self) -> str:
        return f"{self.path} ({self.length} values)" if self.kind == "array" else self.path


def numeric_fields(value: Any, prefix: str = "", max_elements: int = 3) -> list[FieldInfo]:
    """The numeric field paths of one decoded message (JSON, protobuf or ROS 2), in field order.

    Arrays of numbers are listed once, as an array; arrays of messages list their first
    ``max_elements`` elements' fields (``transforms[0].transform.translation.x``). Strings are left out.
    """
    out: list[FieldInfo] = []

    def walk(v: Any, path: str) -> None:
        if isinstance(v, (bool, np.bool_)):
            out.append(FieldInfo(path, "bool"))
        elif _is_number(v):
            out.append(FieldInfo(path, "number"))
        elif v is None or isinstance(v, str):
            return
        elif isinstance(v, (bytes, bytearray)):
            if len(v):
                out.append(FieldInfo(path, "array", len(v)))
        elif isinstance(v, Mapping):
            for k, c in v.items():
                walk(c, _join(path, str(k)))
        elif _is_message(v) or _is_ros2(v):
            for k, c in _message_fields(v):
                walk(c, _join(path, k))
        elif _is_sequence(v):
            items = list(v)
            if not items:
                return
            if all(_is_number(x) for x in items):
                out.append(FieldInfo(path, "array", len(items)))
            else:
                for i, c in enumerate(items[:max_elements]):
                    walk(c, _join(path, i))

    walk(value, prefix)
    return out


class _NotNumeric(Exception):
    """A field resolved to something that is not a number or an array of numbers."""


def _get(value: Any, tokens: tuple[str | int, ...]) -> Any:
    """Follow a parsed path into a decoded message; raises KeyError/AttributeError/IndexError/TypeError."""
    for tok in tokens:
        if type(value) is dict:  # JSON, the common case, first
            value = value[tok]
        elif isinstance(tok, int):
            if not _is_sequence(value) and not isinstance(value, (bytes, bytearray)):
                raise TypeError(f"[{tok}] applied to a {type(value).__name__}")
            value = value[tok]
        elif isinstance(value, Mapping):
            value = value[tok]
        elif _is_message(value) or _is_ros2(value):
            value = getattr(value, tok)
        else:
            raise TypeError(f".{tok} applied to a {type(value).__name__}")
    return value


def _float(x: Any) -> float:
    """``float(x)``; an integer beyond the float range is infinite (a non-finite value, split around)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _numbers(value: Any) -> list[float]:
    """A resolved field as floats: one for a number, one per element for an array. JSON null -> NaN."""
    if value is None:
        return [math.nan]
    if _is_number(value):
        return [_float(value)]
    if isinstance(value, (bytes, bytearray)):
        return [float(b) for b in value]
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.astype(np.float64).ravel().tolist()
    if _is_sequence(value):
        out = []
        for x in value:
            if _is_number(x):
                out.append(_float(x))
            elif x is None:
                out.append(math.nan)
            else:
                raise _NotNumeric(f"an array of {type(x).__name__}")
        return out
    raise _NotNumeric(f"a {type(value).__name__}" if not (_is_message(value) or _is_ros2(value) or isinstance(value, Mapping)) else "a message")


def field_values(message: Any, tokens: tuple[str | int, ...]) -> list[float] | None:
    """The numbers at a parsed path (:attr:`FieldRef.tokens`) of one decoded message, one per
    element of an array; None where the message lacks the field or it is not numeric."""
    try:
        return _numbers(_get(message, tokens))
    except (KeyError, AttributeError, IndexError, TypeError, _NotNumeric):
        return None
