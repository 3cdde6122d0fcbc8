"""Field checks shared by the config dataclasses: errors name the class, the field and the value."""

from __future__ import annotations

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
