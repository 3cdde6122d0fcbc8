"""docker-compose.yml, checked by the real Compose v2 binary (PyPI `compose-go`): it normalises, it names every
service, it refuses to run without its secrets, and its services are wired the way docs/deploy.md says."""

from __future__ import annotations

import os
import re
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compose_launcher import (  # noqa: E402
    COMPOSE_FILE,
    TEST_ENV_FILE,
    application_services,
    compose_config,
    run_compose,
)
from deploy_files import HEARTBEAT_PATH, REPO_ROOT, by_kind, healthcheck_argv  # noqa: E402

DEFAULT_SERVICES = {"postgres", "redis", "seaweedfs", "create-bucket", "migrate", "api", "gpu-worker-0", "cpu-worker",
                    "trainer"}
PROFILED_SERVICES = {"gpu-worker-1": "multi-gpu", "flower": "monitoring", "prometheus": "monitoring",
                     "grafana": "monitoring"}
WORKERS = ("gpu-worker-0", "gpu-worker-1", "cpu-worker", "trainer")
REQUIRED_SECRETS = ("LENS_SECRET_KEY", "POSTGRES_PASSWORD", "REDIS_PASSWORD", "S3_ACCESS_KEY", "S3_SECRET_KEY",
                    "GRAFANA_ADMIN_PASSWORD")


@pytest.fixture(scope="module")
def config() -> dict:
    return compose_config(profiles=("multi-gpu", "monitoring"))


def seconds(duration: str) -> float:
    """A Compose duration such as '15m0s' or '1m30s' in seconds."""
    units = {"h": 3600, "m": 60, "s": 1}
    parts = re.findall(r"(\d+(?:\.\d+)?)([hms])", duration)
    assert parts and "".join(n + u for n, u in parts) == duration, duration
    return sum(float(number) * units[unit] for number, unit in parts)


def test_compose_config_passes_and_lists_the_services():
    result = run_compose(["config", "--services"], TEST_ENV_FILE)
    assert result.returncode == 0, result.stderr
    assert set(result.stdout.split()) == DEFAULT_SERVICES
    for profile in set(PROFILED_SERVICES.values()):
        result = run_compose(["config", "--services"], TEST_ENV_FILE, profiles=(profile,))
        assert result.returncode == 0, result.stderr
        expected = DEFAULT_SERVICES | {name for name, p in PROFILED_SERVICES.items() if p == profile}
        assert set(result.stdout.split()) == expected


def test_normalised_model_has_every_service_and_the_application_ones_are_built_here(config):
    assert set(config["services"]) == DEFAULT_SERVICES | set(PROFILED_SERVICES)
    assert application_services(config) == sorted(["api", "cpu-worker", "create-bucket", "migrate", *WORKERS[:2],
                                                    "trainer"])
    dockerfiles = {name: config["services"][name]["build"]["dockerfile"] for name in application_services(config)}
    assert dockerfiles == {"api": "deploy/api.Dockerfile", "create-bucket": "deploy/api.Dockerfile",
                           "migrate": "deploy/api.Dockerfile",
                           "gpu-worker-0": "deploy/worker.Dockerfile", "gpu-worker-1": "deploy/worker.Dockerfile",
                           "cpu-worker": "deploy/worker.Dockerfile", "trainer": "deploy/trainer.Dockerfile"}
    for dockerfile in set(dockerfiles.values()):
        assert (REPO_ROOT / dockerfile).is_file(), dockerfile


@pytest.mark.parametrize("missing", REQUIRED_SECRETS)
def test_compose_refuses_to_run_without_each_secret(missing):
    env_file = {key: value for key, value in TEST_ENV_FILE.items() if key != missing}
    result = run_compose(["config", "--quiet"], env_file)
    assert result.returncode != 0
    assert f"required variable {missing} is missing a value" in result.stderr


def test_env_example_documents_every_variable_and_sets_no_secret():
    used = set(re.findall(r"\$\{([A-Z][A-Z0-9_]*)", COMPOSE_FILE.read_text()))
    example = (REPO_ROOT / ".env.example").read_text()
    assigned = dict(line.split("=", 1) for line in example.splitlines() if line and not line.startswith("#"))
    assert used == set(assigned), f"only in compose: {used - set(assigned)}; only in .env.example: " \
                                  f"{set(assigned) - used}"
    assert all(assigned[name] == "" for name in REQUIRED_SECRETS)
    # So copying it unchanged cannot start a farm with a made-up secret: Compose names the first empty one.
    result = run_compose(["config", "--quiet"], assigned)
    assert result.returncode != 0 and "is missing a value" in result.stderr


def test_every_image_is_pinned_and_the_object_store_is_not_minio(config):
    for name, service in config["services"].items():
        image = service["image"]
        repository, _, tag = image.rpartition(":")
        assert repository and re.fullmatch(r"v?\d+(\.\d+)*(-[a-z0-9]+)?", tag), f"{name}: {image} is not pinned"
    assert config["services"]["seaweedfs"]["image"].startswith("chrislusf/seaweedfs:")
    assert not any("minio" in service["image"] for service in config["services"].values())


def test_redis_keeps_tasks_and_never_evicts(config):
    redis = config["services"]["redis"]
    command = redis["command"]
    assert command[command.index("--appendonly") + 1] == "yes"
    assert command[command.index("--maxmemory-policy") + 1] == "noeviction"
    assert command[command.index("--requirepass") + 1] == TEST_ENV_FILE["REDIS_PASSWORD"]
    assert any(volume["target"] == "/data" and volume["type"] == "volume" for volume in redis["volumes"])
    assert "redis-cli ping" in redis["healthcheck"]["test"][1]


def test_postgres_keeps_its_data_in_a_volume_and_the_farm_uses_it(config):
    postgres = config["services"]["postgres"]
    assert {(v["type"], v["source"], v["target"]) for v in postgres["volumes"]} == {
        ("volume", "postgres-data", "/var/lib/postgresql/data")}
    assert postgres["healthcheck"]["test"][:2] == ["CMD", "pg_isready"]
    url = config["services"]["api"]["environment"]["LENS_DATABASE_URL"]
    assert url == f"postgresql+psycopg://lens:{TEST_ENV_FILE['POSTGRES_PASSWORD']}@postgres:5432/lens"


def test_the_bucket_job_runs_once_the_store_is_healthy_and_everything_waits_for_it(config):
    services = config["services"]
    assert services["create-bucket"]["restart"] == "no"
    assert services["create-bucket"]["depends_on"]["seaweedfs"]["condition"] == "service_healthy"
    credentials = services["seaweedfs"]["configs"][0]
    assert credentials["target"] == "/etc/seaweedfs/s3.json"
    assert f"-s3.config={credentials['target']}" in services["seaweedfs"]["command"]
    s3_json = config["configs"][credentials["source"]]["content"]
    assert TEST_ENV_FILE["S3_ACCESS_KEY"] in s3_json and TEST_ENV_FILE["S3_SECRET_KEY"] in s3_json
    for name in ("api", *WORKERS):
        depends = services[name]["depends_on"]
        assert depends["create-bucket"]["condition"] == "service_completed_successfully", name
        assert depends["postgres"]["condition"] == depends["redis"]["condition"] == "service_healthy", name
    for name in WORKERS:  # the API is healthy only on the newest schema, which `migrate` brought it to
        assert services[name]["depends_on"]["api"]["condition"] == "service_healthy"


def test_a_one_shot_migration_runs_before_the_api_which_only_checks_the_schema(config):
    services = config["services"]
    migrate = services["migrate"]
    assert migrate["command"] == ["lens", "admin", "migrate"] and migrate["restart"] == "no"
    assert migrate["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert migrate["environment"]["LENS_DATABASE_URL"] == services["api"]["environment"]["LENS_DATABASE_URL"]
    assert services["api"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert services["api"]["environment"]["LENS_MIGRATE_ON_START"] == "false"


def test_every_service_healthy_dependency_has_a_healthcheck(config):
    for name, service in config["services"].items():
        for dependency, spec in (service.get("depends_on") or {}).items():
            if spec["condition"] == "service_healthy":
                assert config["services"][dependency].get("healthcheck", {}).get("test"), (name, dependency)


def test_each_gpu_worker_reserves_its_own_gpu(config):
    devices = {}
    commands = {}
    for name in ("gpu-worker-0", "gpu-worker-1"):
        service = config["services"][name]
        (device,) = service["deploy"]["resources"]["reservations"]["devices"]
        assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"]
        devices[name] = device["device_ids"]
        command = service["command"]
        commands[name] = command[:command.index("--name")] + command[command.index("--name") + 2:]
        assert command[command.index("--name") + 1] == f"{name}@%h"
        assert command[command.index("--queues") + 1] == "gpu"
        assert command[command.index("--concurrency") + 1] == "1"
    assert devices == {"gpu-worker-0": ["0"], "gpu-worker-1": ["1"]}
    assert commands["gpu-worker-0"] == commands["gpu-worker-1"]  # the same anchor; only the name differs
    assert "devices" in str(config["services"]["trainer"]["deploy"]) and "deploy" not in config["services"]["api"]


def test_worker_healthchecks_read_the_heartbeat_file_their_worker_writes(config):
    for name in WORKERS:
        service = config["services"][name]
        command = service["command"]
        heartbeat = command[command.index("--heartbeat-file") + 1]
        assert heartbeat == HEARTBEAT_PATH
        probe = healthcheck_argv(service["healthcheck"]["test"])
        assert probe[:4] == ["python", "-m", "workers.health", heartbeat], name
        assert "inspect" not in " ".join(probe)  # `celery inspect ping` fails on a worker busy with a long task
        # The probe's limit is the limit the workers are configured with.
        assert probe[probe.index("--max-age") + 1] == service["environment"]["LENS_HEARTBEAT_MAX_AGE_S"]


def test_the_worker_healthcheck_command_passes_on_a_fresh_heartbeat_and_fails_on_a_stale_one(config, tmp_path):
    import subprocess

    probe = healthcheck_argv(config["services"]["gpu-worker-0"]["healthcheck"]["test"])
    heartbeat = tmp_path / "lens-worker.alive"
    argv = [sys.executable, *probe[1:3], str(heartbeat), *probe[4:]]

    def exit_code() -> int:
        return subprocess.run(argv, cwd=REPO_ROOT, capture_output=True).returncode

    assert exit_code() == 1  # no file yet: the worker has not started consuming
    heartbeat.write_text("{}")
    assert exit_code() == 0
    # Written 61 s ago with --max-age 60: one second past the limit.
    old = time.time() - 61
    os.utime(heartbeat, (old, old))
    assert exit_code() == 1


def test_stop_grace_covers_a_chunk_and_matches_kubernetes(config):
    # SIGTERM is Celery's warm shutdown; docs/deploy.md sizes a render chunk at no more than 300 s, and the grace
    # period is 3 chunks: 900 s, the same in compose and in the Kubernetes Deployment.
    deployments = by_kind("Deployment")
    for service, deployment in (("gpu-worker-0", "lens-gpu-worker"), ("gpu-worker-1", "lens-gpu-worker"),
                                ("trainer", "lens-trainer"), ("cpu-worker", "lens-cpu-worker")):
        grace = seconds(config["services"][service]["stop_grace_period"])
        assert grace == deployments[deployment]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert seconds(config["services"]["gpu-worker-0"]["stop_grace_period"]) == 3 * 300
    for name in WORKERS:
        assert config["services"][name]["init"] is True  # signals forwarded, children reaped


def test_api_port_is_published_and_flower_only_on_loopback(config):
    (api_port,) = config["services"]["api"]["ports"]
    assert (api_port["target"], api_port["published"]) == (8000, "8000")
    command = config["services"]["api"]["command"]
    assert command[command.index("--port") + 1] == "8000"
    (flower_port,) = config["services"]["flower"]["ports"]
    assert flower_port["host_ip"] == "127.0.0.1"
