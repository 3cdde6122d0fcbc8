"""The Grafana dashboard against the live farm of tests/monitoring/monitored_farm.py: every metric a panel's
PromQL names is one the exporters really expose (parsed from a live scrape of the API and the worker), every query
is accepted by the real Prometheus and returns series after the scenario's jobs, and each legend names only labels
its query keeps. The dashboard's structure and provisioning are checked in tests/deploy/test_monitoring_files.py."""

from __future__ import annotations

import sys
from pathlib import Path

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))

from monitoring_files import (  # noqa: E402
    dashboard,
    dashboard_targets,
    grafana_to_promql,
    kept_labels,
    legend_labels,
    metric_names,
)

SUFFIXES = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum"), "gauge": ("",),
            "summary": ("", "_count", "_sum"), "info": ("_info",), "unknown": ("",)}
PROMETHEUS_SYNTHETIC = {"up", "scrape_duration_seconds", "scrape_samples_scraped"}
"""Series Prometheus writes itself for every target."""


def exposed_names(text: str) -> set[str]:
    """Every series name a text exposition declares (declared families count even before their first sample)."""
    names = set()
    for family in text_string_to_metric_families(text):
        names.update(family.name + suffix for suffix in SUFFIXES[family.type])
        names.update(sample.name for sample in family.samples)
    return names


@pytest.fixture(scope="module")
def live_names(monitored) -> set[str]:
    api = httpx.get(f"{monitored.api.base_url}/metrics", headers={"Authorization": f"Bearer {monitored.key}"})
    worker = httpx.get(monitored.worker_metrics_url)
    assert api.status_code == 200 and worker.status_code == 200
    return exposed_names(api.text) | exposed_names(worker.text)


def test_every_panel_query_names_only_metrics_the_exporters_expose(live_names):
    referenced = set()
    for panel, target in dashboard_targets(dashboard()):
        names = metric_names(target["expr"])
        assert names, f"{panel['title']}: {target['expr']} names no metric"
        unknown = names - live_names - PROMETHEUS_SYNTHETIC
        assert not unknown, f"panel {panel['title']!r}: {sorted(unknown)} not exposed by the API or the worker"
        referenced |= names
    # The headline families each have a panel.
    assert {"lens_views_rendered_total", "lens_rays_rendered_total", "lens_queue_depth", "lens_jobs",
            "lens_render_chunk_duration_seconds_bucket", "lens_stage_duration_seconds_bucket",
            "lens_stage_failures_total", "lens_render_chunk_failures_total", "lens_http_requests_total",
            "lens_http_request_duration_seconds_bucket", "lens_worker_heartbeat_timestamp_seconds"} <= referenced


def test_every_panel_query_runs_on_prometheus_and_shows_series(monitored):
    for panel, target in dashboard_targets(dashboard()):
        promql = grafana_to_promql(target["expr"])
        result = monitored.prometheus.query(promql)  # AssertionError with Prometheus' parse error, if any
        assert result, f"panel {panel['title']!r}: {promql} returned no series after the jobs"
        legend = legend_labels(target.get("legendFormat", ""))
        for series in result:
            assert legend <= set(series["metric"]), f"{panel['title']!r}: legend {legend} vs {series['metric']}"
        kept = kept_labels(target["expr"])
        if kept is not None:
            assert legend <= kept, f"{panel['title']!r}: legend {legend} names labels the query drops"
