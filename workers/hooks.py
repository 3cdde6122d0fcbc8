"""The worker's test seam: a hook called at two points of a render chunk: once a worker has claimed it, before it
renders (phase `claimed`), and once its views are stored, before it is finalised (phase `rendered`).

A test harness installs one by naming its factory in `LENS_CHUNK_HOOK` (`module:function`, importable by the worker
process): tests/faults arms its fault injection this way (tests/faults/faultinjection.py). Production names none,
and `WorkerSettings` refuses one unless `LENS_ENV=development`, so a deployed worker never imports test code.

    LENS_CHUNK_HOOK=faultinjection:chunk_hook PYTHONPATH=tests/faults lens worker --queues gpu
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from workers.settings import WorkerSettings

ChunkPhase = Literal["claimed", "rendered"]
"""Where in a chunk the hook runs: claimed (before rendering) or rendered (views stored, not yet finalised)."""
ChunkHook = Callable[[str, int, ChunkPhase], None]
"""Called with (job id, chunk index, phase); what it raises fails that attempt of the chunk."""


def no_chunk_hook(job_id: str, chunk_index: int, phase: ChunkPhase) -> None:
    """The hook of a worker that installs none: nothing happens."""


def load_chunk_hook(settings: WorkerSettings) -> ChunkHook:
    """The hook `settings.chunk_hook` names, built by calling its factory with the settings (at worker start, so a
    bad value fails there); `no_chunk_hook` when none is named."""
    if not settings.chunk_hook:
        return no_chunk_hook
    module_name, _, factory_name = settings.chunk_hook.partition(":")
    factory = getattr(importlib.import_module(module_name), factory_name)
    return factory(settings)
