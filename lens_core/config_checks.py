"""Field checks shared by the config dataclasses: errors name the class, the field and the value; and the builder
of a config section from its JSON object, whose errors name the section and the unknown keys."""

from __future__ import annotations

import dataclasses
from typing import Any


def require_positive(obj: Any, *names: str) -> None:
    """ValueError unless every named field of `obj` is > 0."""
    for name in names:
        if not getattr(obj, name) > 0:
            raise ValueError(f"{type(obj).__name__}.{name}: must be positive, got {getattr(obj, name)}")


def require_non_negative(obj: Any, *names: str) -> None:
    """ValueError unless every named field of `obj` is >= 0."""
    for name in names:
        if getattr(obj, name) < 0:
            raise ValueError(f"{type(obj).__name__}.{name}: must be >= 0, got {getattr(obj, name)}")


def build_section(kind: type, values: Any, where: str) -> Any:
    """The dataclass `kind` from a JSON object (lists become tuples), or `values` itself when it is one already;
    ValueError naming `config.<where>` for anything but an object and for unknown keys."""
    if isinstance(values, kind):
        return values
    if not isinstance(values, dict):
        raise ValueError(f"config.{where}: expected an object, got {type(values).__name__}")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"config.{where}: unknown key(s) {unknown}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return kind(**values)
