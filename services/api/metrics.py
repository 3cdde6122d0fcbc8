"""The API's Prometheus metrics (`prometheus_client`): requests by route template and status with latency
histograms, and, read at scrape time, jobs by kind and state, scenes by validation status and the broker's queues.

Labels are bounded: the route is the template that matched (`/v1/jobs/{job_id}`, or `unmatched` for a 404 on no
route), the method one of the HTTP methods the API serves (anything else is `other`). Under several uvicorn
workers every process writes its values to `PROMETHEUS_MULTIPROC_DIR` and a scrape sums them
(`services.prometheus`); the scrape-time families are read once per scrape, by the process that answers it.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from sqlalchemy import func, select
from sqlalchemy.exc import SQLAlchemyError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.contracts import JobKind, JobState, ValidationStatus
from services.db import Database, Job, Scene
from services.prometheus import CONTENT_TYPE

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
UNMATCHED_ROUTE = "unmatched"

__all__ = ["CONTENT_TYPE", "HttpMetrics", "JobStoreCollector", "MetricsMiddleware"]


class HttpMetrics:
    """Request counters per (method, route, status) and latency histograms per (method, route), in `registry`."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        self.requests = Counter("lens_http_requests", "HTTP requests handled, by method, route template and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("lens_http_request_duration_seconds",
                                 "HTTP request latency, by method and route template.", ["method", "route"],
                                 buckets=LATENCY_BUCKETS_S, registry=self.registry)
        # livesum: the processes alive now, summed; a dead process's value is dropped at the next scrape.
        self.in_progress = Gauge("lens_http_requests_in_progress", "HTTP requests being served, by method.",
                                 ["method"], multiprocess_mode="livesum", registry=self.registry)

    def started(self, method: str) -> None:
        self.in_progress.labels(_method(method)).inc()

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        method = _method(method)
        self.in_progress.labels(method).dec()
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(seconds)


def _method(method: str) -> str:
    return method if method in KNOWN_METHODS else "other"


class JobStoreCollector:
    """`lens_jobs{kind, state}` and `lens_scenes{validation}`: two GROUP BY counts per scrape (the jobs one is
    served by the index `ix_jobs_state_kind`). Every kind x state and every validation status has a series, 0 when
    no row has it, so a series does not vanish when its last job moves on."""

    def __init__(self, db: Database) -> None:
        self.db = db

    @staticmethod
    def _families() -> tuple[GaugeMetricFamily, GaugeMetricFamily, GaugeMetricFamily]:
        return (GaugeMetricFamily("lens_jobs", "Jobs in the job store, by kind and state.", labels=["kind", "state"]),
                GaugeMetricFamily("lens_scenes", "Scenes, by validation status.", labels=["validation"]),
                GaugeMetricFamily("lens_job_store_up", "1 when the job store answered this scrape, 0 when not."))

    def describe(self) -> list[GaugeMetricFamily]:
        return list(self._families())

    def collect(self) -> Iterator[GaugeMetricFamily]:
        jobs_family, scenes_family, up = self._families()
        try:
            with self.db.sessions() as session:
                jobs = session.execute(select(Job.kind, Job.state, func.count()).group_by(Job.kind, Job.state)).all()
                scenes = session.execute(
                    select(Scene.validation_status, func.count()).group_by(Scene.validation_status)).all()
        except SQLAlchemyError:  # the database is down: the scrape still answers, and says so
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        job_counts = {(kind.value, state.value): 0 for kind in JobKind for state in JobState}
        job_counts.update({(kind, state): count for kind, state, count in jobs})
        scene_counts = {status.value: 0 for status in ValidationStatus}
        scene_counts.update(dict(scenes))
        for (kind, state), count in sorted(job_counts.items()):
            jobs_family.add_metric([kind, state], count)
        for validation, count in sorted(scene_counts.items()):
            scenes_family.add_metric([validation], count)
        yield from (jobs_family, scenes_family)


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
        self.metrics.started(scope["method"])

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or UNMATCHED_ROUTE
            self.metrics.observe(scope["method"], template, status, time.perf_counter() - start)
