"""Prometheus metrics in the text exposition format: request counts and latency histograms, jobs by state.

A small registry of our own (no client library): counters and histograms live on the app, not in module state.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@dataclass
class _Histogram:
    buckets: list[int] = field(default_factory=lambda: [0] * len(LATENCY_BUCKETS_S))
    count: int = 0
    total_s: float = 0.0

    def observe(self, seconds: float) -> None:
        index = bisect.bisect_left(LATENCY_BUCKETS_S, seconds)
        if index < len(self.buckets):
            self.buckets[index] += 1
        self.count += 1
        self.total_s += seconds


class HttpMetrics:
    """Request counters per (method, route, status) and latency histograms per (method, route)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, int], int] = {}
        self._latency: dict[tuple[str, str], _Histogram] = {}

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        with self._lock:
            key = (method, route, status)
            self._requests[key] = self._requests.get(key, 0) + 1
            self._latency.setdefault((method, route), _Histogram()).observe(seconds)

    def render(self) -> list[str]:
        with self._lock:
            lines = [
                "# HELP lens_http_requests_total HTTP requests handled, by method, route template and status.",
                "# TYPE lens_http_requests_total counter",
            ]
            for (method, route, status), count in sorted(self._requests.items()):
                lines.append(f"lens_http_requests_total{_labels(method=method, route=route, status=status)} {count}")
            lines += [
                "# HELP lens_http_request_duration_seconds HTTP request latency, by method and route template.",
                "# TYPE lens_http_request_duration_seconds histogram",
            ]
            for (method, route), histogram in sorted(self._latency.items()):
                cumulative = 0
                for bound, count in zip(LATENCY_BUCKETS_S, histogram.buckets, strict=True):
                    cumulative += count
                    labels = _labels(method=method, route=route, le=repr(bound))
                    lines.append(f"lens_http_request_duration_seconds_bucket{labels} {cumulative}")
                labels = _labels(method=method, route=route, le="+Inf")
                lines.append(f"lens_http_request_duration_seconds_bucket{labels} {histogram.count}")
                labels = _labels(method=method, route=route)
                lines.append(f"lens_http_request_duration_seconds_sum{labels} {histogram.total_s!r}")
                lines.append(f"lens_http_request_duration_seconds_count{labels} {histogram.count}")
        return lines


def gauge_lines(name: str, help_text: str, samples: Iterable[tuple[dict[str, str], int]]) -> list[str]:
    """Text exposition of one gauge family."""
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} gauge"]
    lines += [f"{name}{_labels(**labels)} {value}" for labels, value in samples]
    return lines


def _labels(**labels: object) -> str:
    def escape(value: object) -> str:
        return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')

    return "{" + ",".join(f'{name}="{escape(value)}"' for name, value in labels.items()) + "}"


class MetricsMiddleware:
    """Times every HTTP request and records it under its route template (`/v1/jobs/{job_id}`)."""

    def __init__(self, app: ASGIApp, metrics: HttpMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.observe(scope["method"], template, status, time.perf_counter() - start)
