"""Health probes, Prometheus metrics, OpenAPI, settings and the no-torch import rule."""

from __future__ import annotations

import subprocess
import sys

import pytest
from farm_servers import REPO_ROOT
from prometheus_client import CONTENT_TYPE_LATEST
from prometheus_client.parser import text_string_to_metric_families
from pydantic import ValidationError

from services.settings import DEFAULT_SECRET, Settings


def test_healthz_and_readyz(api):
    assert api.anonymous.get("/healthz").json() == {"status": "ok"}
    ready = api.anonymous.get("/readyz")
    assert ready.status_code == 200
    body = ready.json()
    assert body["status"] == "ready"
    assert {name: check["ok"] for name, check in body["checks"].items()} == {
        "database": True,
        "broker": True,
        "storage": True,
    }


def test_readyz_is_503_when_the_broker_is_down(no_broker_api):
    ready = no_broker_api.anonymous.get("/readyz")
    assert ready.status_code == 503
    checks = ready.json()["checks"]
    assert (checks["database"]["ok"], checks["broker"]["ok"], checks["storage"]["ok"]) == (True, False, True)
    assert checks["broker"]["error"]
    assert no_broker_api.anonymous.get("/healthz").status_code == 200  # liveness ignores dependencies


def _sample(text: str, name: str, **labels: str) -> float:
    """The value of sample `name` with exactly `labels` in a text exposition (parsed by prometheus_client), 0 when
    there is none."""
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and sample.labels == labels:
                return sample.value
    return 0.0


def test_metrics_count_requests_and_jobs(api):
    labels = {"method": "GET", "route": "/v1/jobs/{job_id}", "status": "404"}
    before = api.client.get("/metrics")
    assert before.status_code == 200
    assert before.headers["content-type"] == CONTENT_TYPE_LATEST  # prometheus_client's text exposition
    for _ in range(3):
        api.client.get("/v1/jobs/nope")
    after = api.client.get("/metrics").text
    # Three 404s on the job route since the first scrape.
    assert (
        _sample(after, "lens_http_requests_total", **labels)
        - _sample(before.text, "lens_http_requests_total", **labels)
        == 3
    )
    count = _sample(after, "lens_http_request_duration_seconds_count", method="GET", route="/v1/jobs/{job_id}")
    inf = _sample(
        after, "lens_http_request_duration_seconds_bucket", method="GET", route="/v1/jobs/{job_id}", le="+Inf"
    )
    assert count == inf >= 3
    assert "# TYPE lens_jobs gauge" in after
    queued = api.client.get("/v1/jobs", params={"state": "queued", "kind": "validate_scene"}).json()["total"]
    assert _sample(after, "lens_jobs", kind="validate_scene", state="queued") == queued


def test_metrics_count_queued_tasks_per_queue_and_job_priority(api, broker):
    from services.contracts import JobPayload, TaskName
    from services.dispatch import Dispatcher

    # Kombu's Redis transport keeps one list per priority step: the queue's name for step 0, `name:N` above; the
    # farm sends a job of priority p at step 9 - p. Sent: a NeRF training (gpu) at job priority 9, two at 4, a
    # CoordiNet training (train) at 0. By hand: list gpu holds 1, gpu:5 holds 2, train:9 holds 1.
    prefix = api.server.broker_key_prefix
    dispatcher = Dispatcher(api.server.env["LENS_BROKER_URL"], 2.0, prefix)
    try:
        for index, (task, priority) in enumerate([(TaskName.nerf_train, 9), (TaskName.nerf_train, 4),
                                                  (TaskName.nerf_train, 4), (TaskName.train_regressor, 0)]):
            dispatcher.send(task, JobPayload(job_id=f"queued-{index}"), f"queued-{index}", priority)
    finally:
        dispatcher.close()
    assert (broker.llen(prefix + "gpu"), broker.llen(prefix + "gpu:5"), broker.llen(prefix + "train:9")) == (1, 2, 1)
    text = api.client.get("/metrics").text
    depth = {(queue, priority): _sample(text, "lens_queue_depth", queue=queue, priority=str(priority))
             for queue in ("gpu", "cpu", "train") for priority in range(10)}
    assert {key: value for key, value in depth.items() if value} == {("gpu", 9): 1, ("gpu", 4): 2, ("train", 0): 1}
    assert len(depth) == 30 and _sample(text, "lens_broker_up") == 1


def test_metrics_still_answer_with_the_broker_down(no_broker_api):
    response = no_broker_api.client.get("/metrics")
    assert response.status_code == 200
    assert _sample(response.text, "lens_broker_up") == 0 and _sample(response.text, "lens_job_store_up") == 1
    assert "lens_queue_depth{" not in response.text  # no made-up zeros while the broker cannot be read


def test_openapi_documents_the_routes(api):
    spec = api.anonymous.get("/openapi.json").json()
    paths = spec["paths"]
    for path in (
        "/v1/scenes",
        "/v1/scenes/{scene_id}",
        "/v1/jobs",
        "/v1/jobs/{job_id}",
        "/v1/jobs/{job_id}/cancel",
        "/v1/jobs/{job_id}/artifacts",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert path in paths, path
    assert set(paths["/v1/scenes"]["post"]["requestBody"]["content"]) == {"multipart/form-data", "application/json"}
    job_body = paths["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert job_body["discriminator"]["propertyName"] == "kind"
    assert set(job_body["discriminator"]["mapping"]) == {"nerf_train", "poses", "render", "train_regressor", "pipeline"}
    assert "SceneFromUri" in spec["components"]["schemas"]


def test_importing_the_api_does_not_import_torch():
    code = (
        "import sys\n"
        "import services.api.main, services.cli, services.contracts, services.dispatch, services.storage\n"
        "import services.storage.s3, services.archives\n"
        "import services.api.routes.regressors, services.api.localizer, services.api.images, onnxruntime\n"
        "services.api.main.create_app\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'workers'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_building_the_app_does_not_import_torch(tmp_path):
    code = (
        "import sys\n"
        "from services.api.main import create_app\n"
        "create_app()\n"
        "sys.exit(1 if 'torch' in sys.modules else 0)\n"
    )
    env = {"LENS_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_the_app_sets_the_switch_interval_at_start_up(tmp_path):
    # LENS_API_SWITCH_INTERVAL_MS=0.5 -> sys.getswitchinterval() = 0.0005 s once the lifespan ran (Python's own
    # is 0.005 s); a process-wide setting, so checked in a fresh interpreter.
    code = (
        "import asyncio, sys\n"
        "from services.api.main import create_app\n"
        "app = create_app()\n"
        "before = sys.getswitchinterval()\n"
        "async def start():\n"
        "    async with app.router.lifespan_context(app):\n"
        "        print(before, sys.getswitchinterval())\n"
        "asyncio.run(start())\n"
    )
    env = {"LENS_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin", "LENS_API_SWITCH_INTERVAL_MS": "0.5"}
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    before, after = (float(value) for value in result.stdout.split())
    assert before == pytest.approx(0.005) and after == pytest.approx(0.0005)
    with pytest.raises(ValidationError, match="api_switch_interval_ms"):
        Settings(api_switch_interval_ms=0)


@pytest.mark.parametrize("secret", ["", DEFAULT_SECRET, "short"])
def test_production_refuses_a_default_or_weak_secret(secret):
    with pytest.raises(ValidationError, match="LENS_SECRET_KEY"):
        Settings(env="production", secret_key=secret)


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("LENS_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("LENS_MAX_POSES", "12")
    settings = Settings()
    assert settings.max_poses == 12
    assert settings.resolved_database_url == f"sqlite:///{tmp_path / 'lens.db'}"
    assert settings.resolved_storage_url == (tmp_path / "storage").as_uri()
    monkeypatch.setenv("LENS_MAX_POSES", "many")
    with pytest.raises(ValidationError, match="max_poses"):
        Settings()
    monkeypatch.setenv("LENS_MAX_POSES", "12")
    monkeypatch.setenv("LENS_STORAGE_URL", "ftp://x")
    with pytest.raises(ValidationError, match="LENS_STORAGE_URL"):
        Settings()


def test_server_fails_fast_on_bad_settings(tmp_path):
    env = {"LENS_DATA_DIR": str(tmp_path), "LENS_ENV": "production", "PATH": "/usr/bin:/bin"}
    command = [sys.executable, "-m", "uvicorn", "--factory", "services.api.main:create_app", "--port", "1"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert "LENS_SECRET_KEY" in result.stderr
