"""Helpers every config module shares: the positivity check and the JSON form of a dataclass tree.

``to_dict`` / ``from_dict`` give the JSON form saved beside every checkpoint and report;
``from_dict`` refuses unknown keys and coerces JSON values to the annotated types.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import fields, is_dataclass
from typing import Any, TypeVar, get_type_hints

T = TypeVar("T")


def check_positive(obj: Any, *names: str) -> None:
    """Raise ``ValueError`` naming ``Class.field`` for each of ``names`` that is not > 0."""
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0 (got {value})")


def to_dict(obj: Any) -> Any:
    """A dataclass tree as JSON primitives (enums by value, tuples as lists)."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: type[T], values: dict[str, Any], path: str = "") -> T:
    """Rebuild dataclass ``cls`` from ``to_dict`` output; unknown keys are an error."""
    if not isinstance(values, dict):
        raise ValueError(f"config{path or ''}: expected a mapping, got {type(values).__name__}")
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"config{path}: unknown keys {unknown}; known: {sorted(known)}")
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = coerce(hints[name], value, f"{path}.{name}")
    return cls(**kwargs)


def coerce(hint: Any, value: Any, path: str) -> Any:
    """``value`` (JSON) as type ``hint``: dataclasses, enums by value, tuples from lists, ints
    as floats; anything else of the wrong type is an error naming ``config{path}``."""
    if isinstance(hint, type) and is_dataclass(hint):
        return from_dict(hint, value, path)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            raise ValueError(f"config{path}: {value!r} is not one of "
                             f"{[m.value for m in hint]}") from None
    origin = getattr(hint, "__origin__", None)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config{path}: expected a list, got {value!r}")
        args = hint.__args__
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]
            return tuple(coerce(args[0], v, path) for v in value)
        if len(value) != len(args):  # tuple[X, Y]: one entry per position
            raise ValueError(f"config{path}: expected {len(args)} entries, got {value!r}")
        return tuple(coerce(arg, v, path) for arg, v in zip(args, value))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ValueError(f"config{path}: expected {hint.__name__}, got {value!r}")
    if hint is int and isinstance(value, bool):
        raise ValueError(f"config{path}: expected int, got {value!r}")
    return value


def replace(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` re-exported so callers need not import dataclasses."""
    return dataclasses.replace(cfg, **changes)  # type: ignore[type-var]
