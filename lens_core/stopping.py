"""Cooperative stopping of long computations: a `should_stop()` callback, asked between units of work.

The caller decides what stopping means (the farm asks its job store whether the job was cancelled, at most once
a second); lens_core only asks between units small enough to stop within a few seconds: a NeRF-W training step,
a chunk of density queries, one candidate grid of the virtual cameras, a CoordiNet mini-batch.
"""

from __future__ import annotations

from collections.abc import Callable

StopFn = Callable[[], bool]
"""should_stop() -> True once the computation should end early."""


class Stopped(Exception):
    """A computation ended early because its `should_stop` callback answered True; the message says where."""


def stop_if_asked(should_stop: StopFn | None, where: str) -> None:
    """Raise Stopped (naming `where`) when `should_stop` is given and answers True."""
    if should_stop is not None and should_stop():
        raise Stopped(f"stopped during {where}")
