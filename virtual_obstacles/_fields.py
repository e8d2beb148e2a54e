"""Field validators shared by the TOML scenario parser and the JSON injection parser.

They raise ``FieldError(key, reason)``; the callers turn that into a ``ScenarioError`` (with the
file name) or an ``InjectionError`` (with the obstacle id), so both edges word problems alike.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence


class FieldError(Exception):
    """One invalid field: ``key`` is the dotted path (``obstacles[3].size_m``)."""

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}")


def join(prefix: str, key: str) -> str:
    """Dotted key path: ``join("obstacles[3]", "size_m")`` -> ``obstacles[3].size_m``."""
    return f"{prefix}.{key}" if prefix else key


def type_name(value: object) -> str:
    """A short name for the type of a parsed TOML/JSON value, for messages."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, Mapping):
        return "table"
    if isinstance(value, list | tuple):
        return "array"
    if value is None:
        return "null"
    return type(value).__name__


def check_keys(table: Mapping[str, object], allowed: Sequence[str], prefix: str) -> None:
    """Reject keys not in ``allowed`` (typos must not be silently ignored)."""
    for key in table:
        if key not in allowed:
            raise FieldError(join(prefix, str(key)), f"unknown key (allowed: {', '.join(allowed)})")


def require(table: Mapping[str, object], key: str, prefix: str) -> object:
    """The value of a required key."""
    if key not in table:
        raise FieldError(join(prefix, key), "required key is missing")
    return table[key]


def as_table(value: object, key: str) -> Mapping[str, object]:
    if not isinstance(value, Mapping):
        raise FieldError(key, f"must be a table, got {type_name(value)}")
    return value


def as_str(value: object, key: str, *, non_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise FieldError(key, f"must be a string, got {type_name(value)}")
    if non_empty and not value.strip():
        raise FieldError(key, "must not be empty")
    return value


def as_bool(value: object, key: str) -> bool:
    if not isinstance(value, bool):
        raise FieldError(key, f"must be true or false, got {type_name(value)}")
    return value


def as_int(value: object, key: str, *, minimum: int | None = None) -> int:
    # bool is an int subclass in Python; `true` is never a valid count.
    if isinstance(value, bool) or not isinstance(value, int):
        raise FieldError(key, f"must be an integer, got {type_name(value)}")
    if minimum is not None and value < minimum:
        raise FieldError(key, f"must be >= {minimum}, got {value}")
    return value


def as_float(value: object, key: str) -> float:
    """A finite number (TOML/JSON integers are accepted where a float is expected)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FieldError(key, f"must be a number, got {type_name(value)}")
    result = float(value)
    if not math.isfinite(result):
        raise FieldError(key, f"must be finite, got {result}")
    return result


def as_positive(value: object, key: str) -> float:
    result = as_float(value, key)
    if result <= 0.0:
        raise FieldError(key, f"must be positive, got {result}")
    return result


def as_floats(value: object, key: str, length: int) -> tuple[float, ...]:
    """An array of exactly ``length`` finite numbers."""
    if not isinstance(value, list | tuple):
        raise FieldError(key, f"must be an array of {length} numbers, got {type_name(value)}")
    if len(value) != length:
        raise FieldError(key, f"must have {length} elements, got {len(value)}")
    return tuple(as_float(v, f"{key}[{i}]") for i, v in enumerate(value))


def as_positives(value: object, key: str, length: int) -> tuple[float, ...]:
    values = as_floats(value, key, length)
    for i, v in enumerate(values):
        if v <= 0.0:
            raise FieldError(key, f"must be positive, got {v} at index {i}")
    return values
