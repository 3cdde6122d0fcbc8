"""When and how long the client waits before trying a request again."""

from __future__ import annotations

import email.utils
import random
from dataclasses import dataclass, field
from datetime import datetime, timezone


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff on 503 answers and broken connections.

    Try k (1-based) waits min(max_delay_s, backoff_s * multiplier ** (k - 1)) before try k + 1, stretched by
    up to `jitter` of itself; a `Retry-After` header replaces the computed delay (still capped).
    """

    attempts: int = 5
    """Tries in all, the first included (1: never retry)."""
    backoff_s: float = 0.5
    """Wait after the first failed try, seconds."""
    multiplier: float = 2.0
    """Growth of the wait from one try to the next."""
    max_delay_s: float = 10.0
    """Longest single wait, seconds (also caps Retry-After)."""
    jitter: float = 0.1
    """Random extra wait, as a fraction of the wait (spreads out clients that failed together)."""
    retry_statuses: frozenset[int] = field(default_factory=lambda: frozenset({503}))
    """HTTP statuses that are tried again."""

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"attempts: at least 1, got {self.attempts}")
        if self.backoff_s < 0 or self.max_delay_s < 0 or self.jitter < 0 or self.multiplier < 1:
            raise ValueError("backoff_s, max_delay_s and jitter must be >= 0 and multiplier >= 1")

    def delay(self, attempt: int, retry_after: str | None = None) -> float:
        """Seconds to wait after failed try `attempt` (1-based)."""
        hinted = parse_retry_after(retry_after)
        base = hinted if hinted is not None else self.backoff_s * self.multiplier ** (attempt - 1)
        base = min(self.max_delay_s, base)
        return base * (1.0 + self.jitter * random.random()) if self.jitter else base


NO_RETRY = RetryPolicy(attempts=1)
"""Never try again."""


def parse_retry_after(value: str | None) -> float | None:
    """Seconds of a `Retry-After` header (delta-seconds or an HTTP date); None when absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - datetime.now(timezone.utc)).total_seconds())
