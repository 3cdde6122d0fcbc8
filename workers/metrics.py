"""The workers' Prometheus metrics and their exporter: each `lens worker` serves its own on an HTTP port.

Why a port per worker and not the reconciler as exporter: durations, views and rays are measured where the work
runs, as histograms and counters of that process, with nothing stored to be re-read; every worker exports
(the reconciler runs only beside workers that consume `cpu`), a target that stops answering is a dead worker
(`up == 0`) while one that answers with a stale heartbeat is alive but no longer consuming; and Prometheus,
compose's DNS and Kubernetes' ServiceMonitor find the targets as they scale, with no store in between.

`LENS_METRICS_PORT` (or `lens worker --metrics-port`) turns it on; 0, the default, leaves it off. The exporter is
a thread of the worker's main process (`MetricsServerStep`). A prefork worker (`--concurrency` > 1) runs its
tasks in child processes: `lens worker` then sets `PROMETHEUS_MULTIPROC_DIR` (`services.prometheus`) and the
main process sums the children's files at each scrape.

Families (every label bounded: task names, stage names, stable failure reasons):
- `lens_task_duration_seconds{task}`: histogram of each task's run, any outcome;
- `lens_render_chunk_duration_seconds`: histogram of a render chunk's rendering, loading the NeRF-W included;
- `lens_stage_duration_seconds{stage}`: histogram of a job stage from its start to its end (recorded by the task
  that finishes it);
- `lens_views_rendered_total`, `lens_rays_rendered_total`: counters, so `rate()` is views/s and rays/s;
- `lens_render_chunk_failures_total{reason}`: failed render chunk attempts (a retry counts too);
- `lens_stage_failures_total{stage, reason}`: jobs that failed, by the stage that failed and the stable reason;
- `lens_worker_heartbeat_timestamp_seconds{worker, queues}`: when the heartbeat file was last written (read at
  scrape time from the same file `lens worker --healthcheck` checks).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

from celery import bootsteps
from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server
from prometheus_client.core import GaugeMetricFamily

from services.prometheus import ScrapeView
from workers.heartbeat import HEARTBEAT_FILE_SETTING

log = logging.getLogger("lens.workers")

TASK_BUCKETS_S = (0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0, 4 * 3600.0)
CHUNK_BUCKETS_S = (0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 900.0)
"""Up to the 900 s grace period; docs/deploy.md sizes a chunk to at most 300 s."""
STAGE_BUCKETS_S = (1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 1800.0, 3600.0, 2 * 3600.0, 6 * 3600.0, 24 * 3600.0)


class WorkerMetrics:
    """The metrics a worker process records, in `registry` (one per worker app; values in files under
    `PROMETHEUS_MULTIPROC_DIR` when it is set)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        reg = self.registry
        self.task_duration = Histogram("lens_task_duration_seconds", "Run time of farm tasks, by task name.",
                                       ["task"], buckets=TASK_BUCKETS_S, registry=reg)
        self.chunk_duration = Histogram("lens_render_chunk_duration_seconds",
                                        "Time to render one chunk of views (loading included).",
                                        buckets=CHUNK_BUCKETS_S, registry=reg)
        self.stage_duration = Histogram("lens_stage_duration_seconds", "Job stages from start to end, by stage.",
                                        ["stage"], buckets=STAGE_BUCKETS_S, registry=reg)
        self.views = Counter("lens_views_rendered", "Views rendered and stored (rate(): views/s).", registry=reg)
        self.rays = Counter("lens_rays_rendered", "Rays rendered, width x height per view (rate(): rays/s).",
                            registry=reg)
        self.chunk_failures = Counter("lens_render_chunk_failures",
                                      "Failed render chunk attempts (retried or failing the job), by reason.",
                                      ["reason"], registry=reg)
        self.stage_failures = Counter("lens_stage_failures", "Jobs failed, by the failing stage and stable reason.",
                                      ["stage", "reason"], registry=reg)

    def view_rendered(self, width: int, height: int) -> None:
        self.views.inc()
        self.rays.inc(width * height)


class HeartbeatCollector:
    """`lens_worker_heartbeat_timestamp_seconds{worker, queues}` from the heartbeat file, read at scrape time
    (no sample while the file is missing or unreadable: the worker has not started consuming)."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path else None

    @staticmethod
    def _family() -> GaugeMetricFamily:
        return GaugeMetricFamily("lens_worker_heartbeat_timestamp_seconds",
                                 "Unix time of the worker's last heartbeat (time() - this = seconds since).",
                                 labels=["worker", "queues"])

    def describe(self) -> list[GaugeMetricFamily]:
        return [self._family()]

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = self._family()
        if self.path is not None:
            try:
                record = json.loads(self.path.read_text())
                family.add_metric([str(record.get("node", "")), ",".join(record.get("queues") or [])],
                                  float(record["beat_at"]))
            except (OSError, ValueError, KeyError, TypeError):
                pass
        yield family


class MetricsServerStep(bootsteps.StartStopStep):
    """Worker bootstep: serves the worker's metrics on `LENS_METRICS_ADDR:LENS_METRICS_PORT` (off at port 0)."""

    def __init__(self, parent, **kwargs) -> None:
        super().__init__(parent, **kwargs)
        settings = parent.app.lens_services.settings
        self.port = settings.metrics_port
        self.addr = settings.metrics_addr
        self.view = ScrapeView(parent.app.lens_services.metrics.registry,
                               [HeartbeatCollector(parent.app.conf.get(HEARTBEAT_FILE_SETTING))])
        self.server = None
        self.thread = None

    def start(self, parent) -> None:
        if self.port and self.server is None:
            try:
                self.server, self.thread = start_http_server(self.port, self.addr, registry=self.view)
            except OSError as exc:
                raise RuntimeError(f"LENS_METRICS_PORT={self.port}: cannot serve metrics on {self.addr}:{self.port}: "
                                   f"{exc} (workers on one host each need their own port; 0 turns metrics off)"
                                   ) from None
            log.info("metrics on http://%s:%d/metrics", self.addr, self.port)

    def stop(self, parent) -> None:
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()
            self.thread.join(timeout=5)
            self.server = self.thread = None

    shutdown = stop
