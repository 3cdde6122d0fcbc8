"""A real Prometheus scraping a real farm (tests/monitoring/monitored_farm.py): after the jobs, the series exist in
Prometheus with the values the scenario implies, and the ones that should move did.

The expected numbers, from the scenario: two render jobs of 8 views at 24 x 18 in chunks of 2, and one that fails
at its first chunk.
- views: 2 x 8 = 16; rays: 16 x 24 x 18 = 6912;
- render chunks rendered: 2 jobs x 8 / 2 = 8 (the failed job's chunk raises before it is timed);
- render stages finished: 2; tasks lens.render_chunk run: 8 + 1 failed + 3 skipped = 12 (the failed job's other
  three chunks start, see the job failed, and stop);
- the job store: 2 render jobs succeeded, 1 failed; failures: 1 chunk and 1 stage, both `invalid_input` (the
  missing weights raise lens_core's NerfCheckpointError, a ValueError, which is not retried);
- POST /v1/jobs answered 202 three times.
"""

from __future__ import annotations

import time

from monitored_farm import JOB_PRIORITY, RAYS_PER_VIEW, RENDER_CHUNK_TASKS, VIEWS, WORKER_NAME


def test_views_per_second_exist_and_moved(monitored):
    prom = monitored.prometheus
    assert prom.value("sum(lens_views_rendered_total)") == 2 * VIEWS
    assert prom.value("sum(lens_rays_rendered_total)") == 2 * VIEWS * RAYS_PER_VIEW
    # Prometheus saw the counter at 8 (after the first job) and then at 16: it moved by the second job's 8 views.
    assert prom.value("min_over_time(lens_views_rendered_total[10m])") <= VIEWS
    rate = prom.value("sum(rate(lens_views_rendered_total[10m]))")
    assert rate is not None and rate > 0
    assert prom.value("sum(lens_rays_rendered_total) / sum(lens_views_rendered_total)") == RAYS_PER_VIEW


def test_queue_depth_series_exist_and_moved(monitored):
    prom = monitored.prometheus
    series = f'lens_queue_depth{{queue="cpu", priority="{JOB_PRIORITY}"}}'
    # The plan task waited (depth 1) while no worker ran; the worker emptied the queue (depth 0).
    assert monitored.depth_seen_while_queued == 1
    assert prom.value(f"max_over_time({series}[10m])") == 1
    assert prom.value(series) == 0
    # A series per queue and priority step: 3 queues x 10 priorities, every one read from Redis at each scrape.
    assert len(prom.query("lens_queue_depth")) == 30
    assert prom.value("lens_broker_up") == 1


def test_durations_jobs_and_failures(monitored):
    prom = monitored.prometheus
    assert prom.value("sum(lens_render_chunk_duration_seconds_count)") == 2 * VIEWS / 2
    assert prom.value('lens_stage_duration_seconds_count{stage="render"}') == 2
    assert prom.value('lens_task_duration_seconds_count{task="lens.render_chunk"}') == RENDER_CHUNK_TASKS == 12
    assert prom.value('lens_jobs{kind="render", state="succeeded"}') == 2
    assert prom.value('lens_jobs{kind="render", state="failed"}') == 1
    assert prom.value('lens_render_chunk_failures_total{reason="invalid_input"}') == 1
    assert prom.value('lens_stage_failures_total{stage="render", reason="invalid_input"}') == 1
    assert prom.value('lens_http_requests_total{method="POST", route="/v1/jobs", status="202"}') == 3
    # The chunk median is a real duration: above 0, below the whole test's run.
    p50 = prom.value("histogram_quantile(0.5, sum by (le) (rate(lens_render_chunk_duration_seconds_bucket[10m])))")
    assert p50 is not None and 0 < p50 < 600


def test_worker_heartbeat_gauge_is_fresh(monitored):
    prom = monitored.prometheus
    (series,) = prom.query("lens_worker_heartbeat_timestamp_seconds")
    assert series["metric"]["worker"].startswith(f"{WORKER_NAME}@")
    assert series["metric"]["queues"] == "cpu,gpu,train"
    age = time.time() - float(series["value"][1])
    assert 0 <= age < 10  # beats every second (LENS_HEARTBEAT_INTERVAL_S=1), scraped every second
    assert prom.value('up{job="lens-workers"}') == 1 and prom.value('up{job="lens-api"}') == 1
