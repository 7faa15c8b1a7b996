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

__all__ = ["SpaceSpec", "BOX", "DISCRETE", "MULTI_DISCRETE", "MAX_FEATURES"]

BOX = "box"
DISCRETE = "discrete"
MULTI_DISCRETE = "multi_discrete"
_KINDS = (BOX, DISCRETE, MULTI_DISCRETE)


def _bound_to_json(x: float) -> float | str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return float(x)


def _bound_from_json(x: float | str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise ValueError(f"bound {_short(x)} is not a number")
    return float(x)  # float("inf") / float("-inf") parse the strings


#: Most values (Box) or one-hot features (Discrete, MultiDiscrete) one space may have: far above
#: any real observation, far below what would exhaust memory when a model is built for it.
MAX_FEATURES = 1 << 20
_DTYPES = ("float32", "float64", "float16", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "bool")


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _list(v: Any, what: str) -> list[Any]:
    if not isinstance(v, list):
        raise ValueError(f"{what} is {_short(v)}, not a list")
    return v


def _integer(v: Any, what: str) -> int:
    """An integer-valued JSON number (``3`` or ``3.0``); not a bool, string, inf or NaN."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{what} {_short(v)} is not a number")
    if isinstance(v, float) and not (math.isfinite(v) and v.is_integer()):
        raise ValueError(f"{what} {_short(v)} is not an integer")
    return int(v)


def _size(v: Any, what: str) -> int:
    n = _integer(v, what)
    if not 0 <= n <= MAX_FEATURES:
        raise ValueError(f"{what} {n} is not a size from 0 to {MAX_FEATURES}")
    return n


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
        try:
            with np.errstate(over="ignore"):  # a float beyond float32 becomes inf: a non-finite value, as NaN is
                arr = np.asarray(values, dtype=np.dtype(self.dtype))
        except OverflowError:
            raise ValueError(f"a value is out of range for {self.dtype}") from None
        arr = arr.reshape((len(values), *self.shape))
        if self.kind == DISCRETE and arr.size and (arr.min() < self.start or arr.max() >= self.start + self.n):
            raise ValueError(f"a value is outside {self.start}..{self.start + self.n - 1}")
        if self.kind == MULTI_DISCRETE and arr.size and (arr.min() < 0 or (arr >= np.asarray(self.nvec)).any()):
            raise ValueError(f"a value is outside 0..nvec-1 (nvec {list(self.nvec)})")
        return arr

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
    def from_dict(cls, d: dict[str, Any], source: str = "") -> SpaceSpec:
        """Rebuild a space from :meth:`to_dict`'s form; malformed or absurd values (a size beyond
        :data:`MAX_FEATURES`, bounds that do not match the shape) raise LogFormatError naming ``source``."""
        where = f"{source}: " if source else ""
        if not isinstance(d, dict):
            raise LogFormatError(f"{where}space description is a JSON {type(d).__name__}, not an object")
        try:
            kind = d["type"]
            if kind == BOX:
                shape = tuple(_size(s, "shape entry") for s in _list(d["shape"], "shape"))
                dtype = str(d.get("dtype", "float32"))
                if dtype not in _DTYPES:
                    raise ValueError(f"dtype {dtype!r} is not one of {', '.join(_DTYPES)}")
                low = tuple(_bound_from_json(x) for x in _list(d["low"], "low"))
                high = tuple(_bound_from_json(x) for x in _list(d["high"], "high"))
                size = math.prod(shape)
                if size > MAX_FEATURES:
                    raise ValueError(f"shape {shape} has {size} values; at most {MAX_FEATURES} are supported")
                if len(low) != size or len(high) != size:
                    raise ValueError(f"{len(low)} low and {len(high)} high bounds for shape {shape}")
                return cls(BOX, shape, dtype, low, high)
            if kind == DISCRETE:
                n = _size(d["n"], "n")
                if not 1 <= n <= MAX_FEATURES:
                    raise ValueError(f"n = {n}; it must be 1 to {MAX_FEATURES}")
                return cls.discrete(n, _integer(d.get("start", 0), "start"))
            if kind == MULTI_DISCRETE:
                nvec = [_size(v, "nvec entry") for v in _list(d["nvec"], "nvec")]
                if not nvec or min(nvec) < 1 or sum(nvec) > MAX_FEATURES:
                    raise ValueError(f"nvec {nvec[:8]} must be sizes >= 1 adding up to at most {MAX_FEATURES}")
                return cls.multi_discrete(nvec)
        except KeyError as exc:
            raise LogFormatError(f"{where}malformed space description: no {exc.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError) as exc:
            raise LogFormatError(f"{where}malformed space description: {exc}") from None
        raise LogFormatError(f"{where}unknown space type {_short(d.get('type'))}; expected one of {', '.join(_KINDS)}")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_json(cls, s: str, source: str = "") -> SpaceSpec:
        """:meth:`from_dict` of a JSON text; errors name ``source`` (the file it came from)."""
        try:
            d = json.loads(s)
        except RecursionError:
            raise LogFormatError(f"{source + ': ' if source else ''}space description is nested too deeply") from None
        except ValueError as exc:
            raise LogFormatError(f"{source + ': ' if source else ''}space description is not JSON: {exc}") from None
        return cls.from_dict(d, source)

    def describe(self) -> str:
        """Short human form, e.g. ``Box(4,) float32`` or ``Discrete(100)``."""
        if self.kind == BOX:
            return f"Box{self.shape} {self.dtype}"
        if self.kind == DISCRETE:
            return f"Discrete({self.n})"
        return f"MultiDiscrete({list(self.nvec)})"
