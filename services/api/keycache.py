"""A short-lived memory of API keys that the job store has just confirmed, so a busy client's every request does
not cost a database session, a query and a thread hop.

Only confirmed (active) keys are remembered, under the HMAC of their token (never the token itself), for at most
`ttl_s` seconds; unknown, malformed and revoked tokens always go to the database. Revoking a key therefore takes
effect on every API process within `ttl_s` (`LENS_API_KEY_CACHE_S`; 0 turns the memory off). The cache lives on the
app's `AppServices`, one per process, and holds at most `max_entries` keys (the oldest confirmation goes first).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable

from services.api.tenancy import Principal

DEFAULT_MAX_ENTRIES = 10_000


class ApiKeyCache:
    """Confirmed keys (as the `Principal` they act for) by token HMAC, each trusted for `ttl_s` seconds after the
    database confirmed it."""

    def __init__(
        self, ttl_s: float, max_entries: int = DEFAULT_MAX_ENTRIES, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self.clock = clock
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, tuple[float, Principal]] = OrderedDict()  # digest -> (expiry, key)

    @property
    def enabled(self) -> bool:
        return self.ttl_s > 0 and self.max_entries > 0

    def get(self, digest: str) -> Principal | None:
        """The key confirmed under `digest` less than `ttl_s` ago, or None (and an expired entry is dropped)."""
        if not self.enabled:
            return None
        with self._lock:
            entry = self._entries.get(digest)
            if entry is None:
                return None
            expires_at, key = entry
            if self.clock() >= expires_at:
                del self._entries[digest]
                return None
            return key

    def put(self, digest: str, key: Principal) -> None:
        """Remember that the database confirmed `key` just now."""
        if not self.enabled:
            return
        with self._lock:
            self._entries.pop(digest, None)
            self._entries[digest] = (self.clock() + self.ttl_s, key)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)
