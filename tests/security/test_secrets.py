"""Secrets come only from the environment, never show in answers or logs, and a real API or worker process
refuses to start outside development mode with a default, empty or weak secret (or with test-only faults)."""

from __future__ import annotations

import os
import subprocess
import time

import httpx
import pytest
from farm_servers import BIN, REPO_ROOT, ApiServer, free_port

from services.settings import DEFAULT_SECRET, MIN_PRODUCTION_SECRET_LENGTH

pytestmark = pytest.mark.slow

GOOD_SECRET = "0123456789abcdef-production-secret-xyz"  # 38 characters
SHORT_SECRET = "hunter2-not-long-enough"  # 23 characters, under the minimum of 32


def production_env(tmp_path, **values: str | None) -> dict[str, str]:
    env = {name: value for name, value in os.environ.items() if not name.startswith("LENS_")}
    env.update({"LENS_ENV": "production", "LENS_DATA_DIR": str(tmp_path), "LENS_BROKER_URL": "redis://127.0.0.1:6379/13"})
    for name, value in values.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    return env


def uvicorn(port: int) -> list[str]:
    return [str(BIN / "uvicorn"), "--factory", "services.api.main:create_app", "--host", "127.0.0.1", "--port",
            str(port), "--log-level", "warning"]


SECRETS = {
    "unset": None,
    "empty": "",
    "default": DEFAULT_SECRET,
    "short": SHORT_SECRET,
    "blank": " " * (MIN_PRODUCTION_SECRET_LENGTH + 8),
}


def test_the_api_refuses_to_start_in_production_without_a_real_secret(tmp_path):
    # Every weak secret at once, each in its own real uvicorn process; and a .env file with a good secret in the
    # working directory changes nothing: secrets come from the environment only.
    (tmp_path / ".env").write_text(f"LENS_SECRET_KEY={GOOD_SECRET}\n")
    processes = {name: subprocess.Popen(uvicorn(free_port()), cwd=tmp_path, env={
        **production_env(tmp_path / name, LENS_SECRET_KEY=secret), "PYTHONPATH": str(REPO_ROOT)},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for name, secret in SECRETS.items()}
    for name, process in processes.items():
        output, _ = process.communicate(timeout=120)
        assert process.returncode != 0, (name, output)
        assert "LENS_SECRET_KEY: production needs a secret of at least 32 characters that is not the development " \
               "default" in output, (name, output)
        assert SHORT_SECRET not in output and DEFAULT_SECRET not in output  # the refused value is never echoed
        assert not (tmp_path / name / "lens.db").exists()  # refused before touching the job store


def test_the_api_starts_in_production_with_a_real_secret(tmp_path):
    port = free_port()
    process = subprocess.Popen(uvicorn(port), cwd=REPO_ROOT, env=production_env(tmp_path, LENS_SECRET_KEY=GOOD_SECRET),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, process.stdout.read()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        process.terminate()
        process.wait(timeout=20)


@pytest.mark.parametrize("command", [["serve", "--port", "1"], ["worker", "--queues", "cpu"]], ids=["serve", "worker"])
def test_lens_commands_refuse_production_without_a_real_secret(tmp_path, command):
    result = subprocess.run([str(BIN / "lens"), *command], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
                            env=production_env(tmp_path, LENS_SECRET_KEY=SHORT_SECRET))
    assert result.returncode != 0
    assert "bad LENS_* settings" in result.stderr and "LENS_SECRET_KEY: production needs a secret" in result.stderr
    assert SHORT_SECRET not in result.stdout + result.stderr and "Traceback" not in result.stderr


def test_a_worker_refuses_fault_injection_in_production(tmp_path):
    result = subprocess.run([str(BIN / "lens"), "worker", "--queues", "gpu"], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=120, env=production_env(
                                tmp_path, LENS_SECRET_KEY=GOOD_SECRET, LENS_FAULT_INJECTION="kill:some-job:0"))
    assert result.returncode != 0
    assert "LENS_FAULT_INJECTION: fault injection is for tests; it is refused unless LENS_ENV=development" in \
        result.stderr


def test_secrets_never_show_in_answers_or_logs(tmp_path):
    broker_password = "broker-password-0123456789"
    dead_broker = f"redis://:{broker_password}@127.0.0.1:{free_port()}/0"  # nothing listens there
    server = ApiServer(tmp_path, f"sqlite:///{tmp_path / 'lens.db'}",
                       {"LENS_BROKER_URL": dead_broker, "LENS_BROKER_TIMEOUT_S": "0.3"})
    try:
        client = httpx.Client(base_url=server.base_url, timeout=30,
                              headers={"Authorization": f"Bearer {server.create_key('leaks')}"})
        answers = [
            client.get("/readyz"),  # names the broker that failed
            client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": "nope"}),
            client.get("/metrics"),
            client.get("/openapi.json"),
            client.post("/v1/scenes", files={"archive": ("x.zip", b"not a zip", "application/zip")}),
        ]
        assert answers[0].status_code == 503 and "broker" in answers[0].text
        for response in answers:
            for secret in (broker_password, server.env["LENS_SECRET_KEY"], server.env["AWS_SECRET_ACCESS_KEY"]):
                assert secret not in response.text, (response.request.url, secret)
        client.close()
    finally:
        server.stop()
    assert broker_password not in server.log.read_text(errors="replace")
