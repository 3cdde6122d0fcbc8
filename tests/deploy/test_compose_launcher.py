"""The native launcher (tests/compose_launcher.py) runs docker-compose.yml's own commands: the create-bucket job
and the API come up against a test Redis, a SQLite job store and moto, in depends_on order, healthy by their
compose health checks. (tests/workers/test_workers_farm.py runs the whole farm through it.)"""

from __future__ import annotations

import sys
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compose_launcher import ComposeLauncher, LocalEndpoints  # noqa: E402
from deploy_files import REPO_ROOT  # noqa: E402
from farm_harness import RedisProcess  # noqa: E402
from farm_servers import MotoServer  # noqa: E402

from services.db import head_revision  # noqa: E402


def load_create_bucket():
    import importlib.util

    spec = importlib.util.spec_from_file_location("create_bucket", REPO_ROOT / "deploy" / "create_bucket.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bucket_job_names_a_storage_url_that_is_not_s3():
    create_bucket = load_create_bucket()
    assert create_bucket.bucket_of("s3://lens-farm/farm") == "lens-farm"
    with pytest.raises(ValueError, match="LENS_STORAGE_URL: expected s3://bucket/prefix, got 'file:///data'"):
        create_bucket.bucket_of("file:///data")


def test_launcher_refuses_an_endpoint_that_is_not_the_compose_service(tmp_path):
    compose_file = tmp_path / "docker-compose.yml"
    compose_file.write_text(f"""
services:
  api:
    image: lens-farm/api:0.1.0
    build: {{context: {REPO_ROOT}, dockerfile: deploy/api.Dockerfile}}
    command: ["lens", "serve"]
    environment:
      LENS_BROKER_URL: redis://cache:6379/0
""")
    launcher = ComposeLauncher(tmp_path, LocalEndpoints("redis://127.0.0.1:1/0", "sqlite://", "http://127.0.0.1:2"),
                               compose_file=compose_file)
    with pytest.raises(AssertionError, match="LENS_BROKER_URL='redis://cache:6379/0' should name the compose "
                                             "service 'redis'"):
        launcher.prepare("api")


def test_the_compose_api_and_bucket_job_come_up_natively(tmp_path):
    redis = RedisProcess(tmp_path)
    moto = MotoServer(tmp_path)
    launcher = ComposeLauncher(tmp_path, LocalEndpoints(redis.url, f"sqlite:///{tmp_path / 'lens.db'}",
                                                        moto.endpoint_url))
    try:
        launcher.up(["api"])  # depends on create-bucket and migrate (service_completed_successfully)
        bucket_job, api = launcher.service("create-bucket"), launcher.service("api")
        assert bucket_job.exit_code() == 0
        assert "bucket 'lens-farm' created at" in bucket_job.log.read_text()
        # The one-shot migration brought the schema to the newest revision; the API only checked it.
        migrate_job = launcher.service("migrate")
        assert migrate_job.exit_code() == 0
        assert f"job store schema at revision {head_revision()}" in migrate_job.log.read_text()
        assert api.env["LENS_MIGRATE_ON_START"] == "false"
        assert api.healthy and api.exit_code() is None  # its compose health check (GET /readyz) passed
        ready = httpx.get(f"{api.base_url}/readyz", timeout=10).json()
        assert ready["status"] == "ready" and all(check["ok"] for check in ready["checks"].values())
        # The API runs as compose configures it: production settings, on the mapped port only.
        assert api.env["LENS_ENV"] == "production" and api.argv[api.argv.index("--host") + 1] == "127.0.0.1"
        # The one-shot job again: the bucket is there, so it says so and exits 0.
        again = launcher.prepare("create-bucket")
        again.log = tmp_path / "create-bucket-again.log"
        again.start()
        assert again.process.wait(timeout=60) == 0
        assert "bucket 'lens-farm' already exists" in again.log.read_text()
    finally:
        launcher.stop()
        moto.stop()
        redis.stop()
    assert api.exit_code() is not None
