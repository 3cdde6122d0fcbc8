"""A small least-recently-used cache, one per worker process, for loaded NeRF-W renderers and render queries.

Entries are built on first use by a loader (`RenderCache.get`), in the process that uses them: with the
prefork pool that is the child, so the parent never imports torch or touches CUDA.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

Value = TypeVar("Value")


@dataclass
class CacheStats:
    """How a cache was used."""

    hits: int = 0
    """Look-ups served from the cache."""
    loads: int = 0
    """Look-ups that ran the loader."""
    evictions: int = 0
    """Entries dropped to stay within capacity."""


class RenderCache(Generic[Value]):
    """At most `capacity` values keyed by string, the least recently used dropped first."""

    def __init__(self, capacity: int, loader: Callable[[str], Value]) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be at least 1, got {capacity}")
        self.capacity = capacity
        self.loader = loader
        self.entries: OrderedDict[str, Value] = OrderedDict()
        self.stats = CacheStats()

    def get(self, key: str) -> Value:
        """The value for `key`, loaded on a miss."""
        if key in self.entries:
            self.entries.move_to_end(key)
            self.stats.hits += 1
            return self.entries[key]
        value = self.loader(key)
        self.stats.loads += 1
        self.entries[key] = value
        while len(self.entries) > self.capacity:
            self.entries.popitem(last=False)
            self.stats.evictions += 1
        return value

    def __contains__(self, key: str) -> bool:
        return key in self.entries

    def __len__(self) -> int:
        return len(self.entries)
