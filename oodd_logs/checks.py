"""Checks of plain-typed stored fields against a dataclass's annotations, for model files."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

__all__ = ["type_ok", "check_fields"]


def type_ok(value: Any, annotation: str) -> bool:
    """Whether a stored ``value`` fits a field annotation such as ``"int | None"``."""
    for alt in (a.strip() for a in annotation.split("|")):
        if alt == "None" and value is None:
            return True
        if alt == "int" and type(value) is int:
            return True
        if alt == "float" and type(value) in (int, float) and math.isfinite(value):
            return True
        if alt in ("bool", "str") and type(value).__name__ == alt:
            return True
        if alt.startswith("tuple[str") and isinstance(value, (list, tuple)) and all(type(x) is str for x in value):
            return True
        if alt.startswith("tuple") and not alt.startswith("tuple[str") and isinstance(value, (list, tuple)) and all(
            type(x) in (int, float) and math.isfinite(x) for x in value
        ):
            return True
        if alt not in ("None", "int", "float", "bool", "str") and not alt.startswith("tuple"):
            return True  # a type this check does not know: the class's own validation judges it
    return False


def check_fields(cls: type, d: Any, where: str) -> None:
    """Raise ValueError unless ``d`` is a dict whose keys that are fields of the dataclass ``cls``
    hold values of the field's type (ints as ints, floats finite, bools as bools). Unknown keys
    pass: a newer build may store more."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} is a {type(d).__name__}, not a dict")
    for f in dataclasses.fields(cls):
        if f.name in d and not type_ok(d[f.name], str(f.type)):
            raise ValueError(f"{where} {f.name} is {d[f.name]!r:.60}, not of type {f.type}")
