"""Observation and action space descriptions that survive a trip through MCAP metadata.

A :class:`SpaceSpec` is the part of a gymnasium space a reader needs to rebuild it and to encode
its values as model features: Box (continuous, any shape), Discrete and MultiDiscrete. It
serialises to plain JSON (infinite Box bounds as the strings ``"inf"`` / ``"-inf"``, since JSON
has no infinity) so it can live in a string-valued MCAP metadata record.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oodd_logs.errors import LogFormatError

__all__ = ["SpaceSpec", "BOX", "DISCRETE", "MULTI_DISCRETE"]

BOX = "box"
DISCRETE = "discrete"
MULTI_DISCRETE = "multi_discrete"
_KINDS = (BOX, DISCRETE, MULTI_DISCRETE)


def _bound_to_json(x: float) -> float | str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return float(x)


def _bound_from_json(x: float | str) -> float:
    return float(x)  # float("inf") / float("-inf") parse the strings


@dataclass(frozen=True)
class SpaceSpec:
    """One space: ``kind`` is ``"box"``, ``"discrete"`` or ``"multi_discrete"``.

    Attributes:
        kind: which of the three space types.
        shape: value shape; ``()`` for Discrete, ``(len(nvec),)`` for MultiDiscrete.
        dtype: numpy dtype name of the values (``"float32"``, ``"int64"``, ...).
        low, high: Box bounds, flattened (empty for the discrete kinds).
        n, start: Discrete size and first value.
        nvec: MultiDiscrete sizes.
    """

    kind: str
    shape: tuple[int, ...] = ()
    dtype: str = "float32"
    low: tuple[float, ...] = field(default=())
    high: tuple[float, ...] = field(default=())
    n: int = 0
    start: int = 0
    nvec: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise LogFormatError(f"unknown space kind {self.kind!r}; expected one of {', '.join(_KINDS)}")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def box(cls, low: Any, high: Any, dtype: str = "float32") -> SpaceSpec:
        lo = np.asarray(low, dtype=np.float64)
        hi = np.asarray(high, dtype=np.float64)
        return cls(BOX, tuple(lo.shape), dtype, tuple(lo.ravel().tolist()), tuple(hi.ravel().tolist()))

    @classmethod
    def discrete(cls, n: int, start: int = 0) -> SpaceSpec:
        return cls(DISCRETE, (), "int64", n=int(n), start=int(start))

    @classmethod
    def multi_discrete(cls, nvec: Any) -> SpaceSpec:
        nv = tuple(int(v) for v in np.asarray(nvec).ravel())
        return cls(MULTI_DISCRETE, (len(nv),), "int64", nvec=nv)

    @classmethod
    def from_gym(cls, space: Any) -> SpaceSpec:
        """Describe a ``gymnasium.spaces`` Box, Discrete or MultiDiscrete."""
        from gymnasium import spaces  # local: gymnasium is only needed at the recording edge

        if isinstance(space, spaces.Box):
            return cls.box(space.low, space.high, str(space.dtype))
        if isinstance(space, spaces.Discrete):
            return cls.discrete(int(space.n), int(space.start))
        if isinstance(space, spaces.MultiDiscrete):
            if np.asarray(space.nvec).ndim != 1:
                raise LogFormatError("only one-dimensional MultiDiscrete spaces are supported")
            return cls.multi_discrete(space.nvec)
        raise LogFormatError(
            f"unsupported space {type(space).__name__}: oodd-logs records Box, Discrete and MultiDiscrete"
        )

    def to_gym(self) -> Any:
        """Rebuild the gymnasium space."""
        from gymnasium import spaces

        if self.kind == BOX:
            lo = np.asarray(self.low, dtype=np.float64).reshape(self.shape)
            hi = np.asarray(self.high, dtype=np.float64).reshape(self.shape)
            return spaces.Box(lo.astype(self.dtype), hi.astype(self.dtype), dtype=np.dtype(self.dtype))
        if self.kind == DISCRETE:
            return spaces.Discrete(self.n, start=self.start)
        return spaces.MultiDiscrete(np.asarray(self.nvec, dtype=np.int64))

    # ----------------------------------------------------------------- properties
    @property
    def is_discrete(self) -> bool:
        return self.kind != BOX

    @property
    def flat_size(self) -> int:
        """Number of scalar values in one element (1 for Discrete)."""
        return int(np.prod(self.shape)) if self.shape else 1

    @property
    def group_sizes(self) -> tuple[int, ...]:
        """Sizes of the one-hot groups of a discrete space (empty for Box)."""
        if self.kind == DISCRETE:
            return (self.n,)
        if self.kind == MULTI_DISCRETE:
            return self.nvec
        return ()

    @property
    def encoded_size(self) -> int:
        """Width of the feature encoding: flat size for Box, sum of one-hot sizes otherwise."""
        return self.flat_size if self.kind == BOX else int(sum(self.group_sizes))

    def to_array(self, values: list[Any]) -> np.ndarray:
        """Stack decoded JSON values into ``(n, *shape)`` of this space's dtype."""
        arr = np.asarray(values, dtype=np.dtype(self.dtype))
        return arr.reshape((len(values), *self.shape))

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"type": self.kind, "shape": list(self.shape), "dtype": self.dtype}
        if self.kind == BOX:
            d["low"] = [_bound_to_json(x) for x in self.low]
            d["high"] = [_bound_to_json(x) for x in self.high]
        elif self.kind == DISCRETE:
            d["n"] = self.n
            d["start"] = self.start
        else:
            d["nvec"] = list(self.nvec)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpaceSpec:
        try:
            kind = d["type"]
            if kind == BOX:
                return cls(
                    BOX,
                    tuple(int(s) for s in d["shape"]),
                    str(d.get("dtype", "float32")),
                    tuple(_bound_from_json(x) for x in d["low"]),
                    tuple(_bound_from_json(x) for x in d["high"]),
                )
            if kind == DISCRETE:
                return cls.discrete(int(d["n"]), int(d.get("start", 0)))
            if kind == MULTI_DISCRETE:
                return cls.multi_discrete(d["nvec"])
        except (KeyError, TypeError, ValueError) as exc:
            raise LogFormatError(f"malformed space description {d!r}: {exc}") from None
        raise LogFormatError(f"unknown space type {d.get('type')!r}")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_json(cls, s: str) -> SpaceSpec:
        try:
            return cls.from_dict(json.loads(s))
        except json.JSONDecodeError as exc:
            raise LogFormatError(f"space description is not JSON: {exc}") from None

    def describe(self) -> str:
        """Short human form, e.g. ``Box(4,) float32`` or ``Discrete(100)``."""
        if self.kind == BOX:
            return f"Box{self.shape} {self.dtype}"
        if self.kind == DISCRETE:
            return f"Discrete({self.n})"
        return f"MultiDiscrete({list(self.nvec)})"
