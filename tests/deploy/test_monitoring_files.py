"""The compose `monitoring` profile's files: the Grafana dashboard JSON against the dashboard JSON model, its
provisioning against the compose mounts, and Prometheus' scrape config against the services it scrapes.

What is checked of the dashboard model (the fields Grafana's JSON model documents, checkable without Grafana):
top level: `uid` (1-40 of [A-Za-z0-9_-]), `title`, integer `schemaVersion` (36 or newer: Grafana 9+) and
`version`, `time.from`/`time.to`, `refresh`, `templating.list`, `annotations.list`, `panels`; each panel: a unique
integer `id`, a core panel `type`, a `title`, a `gridPos` of integers inside Grafana's 24-column grid with no two
panels overlapping, the provisioned Prometheus `datasource` by uid, and `targets` with unique `refId`s, a
non-empty `expr` and the same datasource; `fieldConfig.defaults` and `fieldConfig.overrides`.
The live test (tests/monitoring/test_grafana_dashboard.py) runs every query on a real Prometheus.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compose_launcher import TEST_ENV_FILE, compose_config  # noqa: E402
from monitoring_files import (  # noqa: E402
    DASHBOARD_FILE,
    DASHBOARD_PROVIDERS_FILE,
    DATASOURCES_FILE,
    GRAFANA_DIR,
    PROMETHEUS_CONFIG,
    REPO_ROOT,
    dashboard,
    dashboard_targets,
    yaml_file,
)

CORE_PANEL_TYPES = {"timeseries", "stat", "gauge", "bargauge", "table", "text", "heatmap", "barchart"}
GRID_COLUMNS = 24
WORKER_SERVICES = ("gpu-worker-0", "gpu-worker-1", "cpu-worker", "trainer")


@pytest.fixture(scope="module")
def config() -> dict:
    return compose_config(TEST_ENV_FILE, profiles=("multi-gpu", "monitoring"))


def datasource() -> dict:
    (source,) = yaml_file(DATASOURCES_FILE)["datasources"]
    return source


def test_dashboard_top_level_fields_follow_the_json_model():
    model = dashboard()
    assert re.fullmatch(r"[A-Za-z0-9_-]{1,40}", model["uid"])
    assert isinstance(model["title"], str) and model["title"]
    assert isinstance(model["schemaVersion"], int) and model["schemaVersion"] >= 36
    assert isinstance(model["version"], int)
    assert set(model["time"]) == {"from", "to"} and all(isinstance(v, str) for v in model["time"].values())
    assert isinstance(model["refresh"], str)
    assert isinstance(model["templating"]["list"], list) and isinstance(model["annotations"]["list"], list)
    assert isinstance(model["panels"], list) and model["panels"]


def test_every_panel_has_a_unique_id_a_core_type_and_a_place_on_the_grid():
    panels = dashboard()["panels"]
    ids = [panel["id"] for panel in panels]
    assert all(isinstance(i, int) for i in ids) and len(set(ids)) == len(ids)
    cells: dict[tuple[int, int], str] = {}
    for panel in panels:
        assert panel["type"] in CORE_PANEL_TYPES, panel["type"]
        assert panel["title"]
        grid = panel["gridPos"]
        assert set(grid) == {"h", "w", "x", "y"} and all(isinstance(v, int) for v in grid.values()), grid
        assert grid["w"] >= 1 and grid["h"] >= 1 and grid["x"] >= 0 and grid["y"] >= 0
        assert grid["x"] + grid["w"] <= GRID_COLUMNS, f"{panel['title']}: {grid} leaves the 24-column grid"
        for column in range(grid["x"], grid["x"] + grid["w"]):
            for row in range(grid["y"], grid["y"] + grid["h"]):
                assert (column, row) not in cells, f"{panel['title']} overlaps {cells[(column, row)]}"
                cells[(column, row)] = panel["title"]
        assert set(panel["fieldConfig"]) == {"defaults", "overrides"}


def test_every_panel_queries_the_provisioned_prometheus():
    provisioned = datasource()
    assert provisioned["type"] == "prometheus"
    wanted = {"type": "prometheus", "uid": provisioned["uid"]}
    for panel in dashboard()["panels"]:
        assert panel["datasource"] == wanted, panel["title"]
        ref_ids = [target["refId"] for target in panel["targets"]]
        assert ref_ids and len(set(ref_ids)) == len(ref_ids), panel["title"]
    for panel, target in dashboard_targets(dashboard()):
        assert target["datasource"] == wanted and target["expr"].strip(), panel["title"]


def _mount(service: dict, source: Path) -> str:
    """The container path where `service` mounts the host folder `source`."""
    targets = [volume["target"] for volume in service["volumes"]
               if volume["type"] == "bind" and Path(volume["source"]) == source]
    assert len(targets) == 1, f"{source} is mounted {len(targets)} times"
    return targets[0]


def test_grafana_provisioning_points_at_the_mounted_dashboard_and_the_compose_prometheus(config):
    grafana = config["services"]["grafana"]
    assert _mount(grafana, GRAFANA_DIR / "provisioning") == "/etc/grafana/provisioning"
    dashboards_in_container = _mount(grafana, GRAFANA_DIR / "dashboards")
    (provider,) = yaml_file(DASHBOARD_PROVIDERS_FILE)["providers"]
    assert provider["type"] == "file" and provider["options"]["path"] == dashboards_in_container
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{dashboards_in_container}/{DASHBOARD_FILE.name}" and DASHBOARD_FILE.is_file()
    # The datasource URL is the compose service and the port Prometheus listens on.
    url = datasource()["url"]
    prometheus = config["services"]["prometheus"]
    assert url == "http://prometheus:9090" and {p["target"] for p in prometheus["ports"]} == {9090}
    assert grafana["depends_on"]["prometheus"]["condition"] == "service_healthy"
    for name in ("grafana", "prometheus"):
        assert all(port["host_ip"] == "127.0.0.1" for port in config["services"][name]["ports"]), name


def test_prometheus_scrapes_the_api_with_a_key_and_every_worker_on_its_metrics_port(config):
    scrape = {job["job_name"]: job for job in yaml_file(PROMETHEUS_CONFIG)["scrape_configs"]}
    api = scrape["lens-api"]
    assert api["static_configs"] == [{"targets": ["api:8000"]}] and api["metrics_path"] == "/metrics"
    assert "8000" in config["services"]["api"]["command"]
    key_mount = {c["source"]: c["target"] for c in config["services"]["prometheus"]["configs"]}
    assert api["authorization"]["credentials_file"] == key_mount["prometheus-api-key"]
    assert key_mount["prometheus-config"] == "/etc/prometheus/prometheus.yml"
    (dns,) = scrape["lens-workers"]["dns_sd_configs"]
    assert tuple(dns["names"]) == WORKER_SERVICES
    for name in WORKER_SERVICES:
        assert int(config["services"][name]["environment"]["LENS_METRICS_PORT"]) == dns["port"], name


def test_promtool_accepts_the_prometheus_config(tmp_path):
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.fail("promtool is missing: run `bash scripts/ensure_prometheus.sh` (apt-get install prometheus)")
    document = yaml_file(PROMETHEUS_CONFIG)
    key = tmp_path / "lens-api-key"
    key.write_text("lens_example")
    for job in document["scrape_configs"]:
        if "authorization" in job:
            job["authorization"]["credentials_file"] = str(key)  # the container path does not exist here
    checked = tmp_path / "prometheus.yml"
    checked.write_text(yaml.safe_dump(document))
    result = subprocess.run([promtool, "check", "config", str(checked)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_docs_give_the_headline_panels_promql_as_the_dashboard_has_it():
    text = (REPO_ROOT / "docs" / "deploy.md").read_text()
    section = text.split("## Monitoring", 1)[1].split("\n## ", 1)[0]
    headline = [target["expr"] for panel, target in dashboard_targets(dashboard()) if panel["type"] == "stat"]
    assert headline
    for expr in headline:
        assert expr in section, f"docs/deploy.md, Monitoring, lacks {expr}"
