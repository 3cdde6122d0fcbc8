"""API keys: every route but the health probes refuses requests without a valid key; `admin` CLI manages keys."""

from __future__ import annotations

import subprocess
import sys
import time

import httpx
import pytest
from click.testing import CliRunner
from farm_servers import REPO_ROOT

from services.api.auth import hash_key
from services.cli import main as cli
from services.db import ApiKey, Database
from services.settings import Settings

KEY_CACHE_S = Settings.model_fields["api_key_cache_s"].default
"""How long the test servers (default settings) trust a confirmed key: 2 s."""

ID = "00000000-0000-0000-0000-000000000000"
PROTECTED = [
    ("POST", "/v1/scenes"),
    ("GET", "/v1/scenes"),
    ("GET", f"/v1/scenes/{ID}"),
    ("DELETE", f"/v1/scenes/{ID}"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs"),
    ("GET", f"/v1/jobs/{ID}"),
    ("POST", f"/v1/jobs/{ID}/cancel"),
    ("GET", f"/v1/jobs/{ID}/artifacts"),
    ("GET", f"/v1/artifacts/jobs/{ID}/poses.json"),
    ("GET", "/metrics"),
]


@pytest.mark.parametrize("method, path", PROTECTED)
@pytest.mark.parametrize(
    "authorization",
    [None, "Bearer", "Bearer  x y", "Basic dXNlcjpwYXNz", "Bearer lens_not-a-real-key", "lens_no-scheme"],
    ids=["missing", "empty-bearer", "spaced-bearer", "basic", "unknown-key", "no-scheme"],
)
def test_protected_routes_are_401_without_a_valid_key(sqlite_api, method, path, authorization):
    headers = {"Authorization": authorization} if authorization is not None else {}
    response = sqlite_api.anonymous.request(method, path, headers=headers, json={"kind": "nerf_train"})
    assert response.status_code == 401, response.text
    assert response.json()["error"]["code"] == "unauthorized"
    assert response.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("path", ["/healthz", "/readyz"])
def test_health_probes_need_no_key(api, path):
    assert api.anonymous.get(path).status_code == 200


def test_revoked_key_is_401(api):
    token = api.server.create_key("soon revoked")
    client = httpx.Client(base_url=api.server.base_url, headers={"Authorization": f"Bearer {token}"})
    assert client.get("/v1/jobs").status_code == 200
    db = Database(api.server.database_url)
    with db.session() as session:
        from sqlalchemy import select

        row = session.scalar(select(ApiKey).where(ApiKey.name == "soon revoked"))
        assert row.key_hash == hash_key("lens-api-tests-secret-0123456789abcdef", token)  # stored hashed only
        assert token not in (row.key_hash, row.prefix)
    db.dispose()
    runner = CliRunner()
    result = runner.invoke(cli, ["admin", "revoke-key", row.id], env=_cli_env(api))
    assert result.exit_code == 0, result.output
    assert seconds_until_refused(client, "/v1/jobs") <= KEY_CACHE_S + REFUSAL_MARGIN_S
    client.close()


REFUSAL_MARGIN_S = 2.0
"""Slack on a loaded 2-core machine for the polling request that sees the refusal."""


def seconds_until_refused(client: httpx.Client, path: str) -> float:
    """Seconds from now until `path` answers 401, polling every 50 ms. The server trusted the key for at most
    KEY_CACHE_S since it last confirmed it (which was before the revocation), so the answer is at most KEY_CACHE_S
    plus one request; the loop gives up well after that."""
    start = time.monotonic()
    while (status := client.get(path).status_code) == 200 and time.monotonic() - start < 3 * KEY_CACHE_S + 10:
        time.sleep(0.05)
    assert status == 401
    return time.monotonic() - start


def _cli_env(api) -> dict[str, str]:
    return {name: value for name, value in api.server.env.items() if name.startswith("LENS_")}


def test_cli_create_list_revoke_in_process(sqlite_api):
    runner = CliRunner()
    env = _cli_env(sqlite_api)
    created = runner.invoke(cli, ["admin", "create-key", "--name", "ci robot"], env=env)
    assert created.exit_code == 0, created.output
    token = created.stdout.strip().splitlines()[-1]
    assert token.startswith("lens_")
    client = httpx.Client(base_url=sqlite_api.server.base_url, headers={"Authorization": f"Bearer {token}"})
    assert client.get("/v1/scenes").status_code == 200
    listed = runner.invoke(cli, ["admin", "list-keys"], env=env)
    line = next(line for line in listed.stdout.splitlines() if "ci robot" in line)
    key_id, prefix = line.split("\t")[:2]
    assert prefix == token[:12] + "..."
    assert line.split("\t")[-1] == "-"  # not revoked
    assert runner.invoke(cli, ["admin", "revoke-key", key_id], env=env).exit_code == 0
    assert seconds_until_refused(client, "/v1/scenes") <= KEY_CACHE_S + REFUSAL_MARGIN_S
    again = runner.invoke(cli, ["admin", "revoke-key", key_id], env=env)
    assert again.exit_code != 0 and "no active API key" in again.output
    client.close()


def test_cli_keys_of_one_owner_share_its_jobs_and_an_admin_key_sees_every_owner(sqlite_api):
    runner = CliRunner()
    env = _cli_env(sqlite_api)

    def key(*args: str) -> str:
        created = runner.invoke(cli, ["admin", "create-key", *args], env=env)
        assert created.exit_code == 0, created.output
        return created.stdout.strip().splitlines()[-1]

    desk, laptop = key("--name", "erin desk", "--owner", "erin"), key("--name", "erin laptop", "--owner", "erin")
    admin = key("--name", "operator", "--owner", "ops", "--role", "admin")
    listed = runner.invoke(cli, ["admin", "list-keys"], env=env).stdout.splitlines()
    # id, prefix, name, owner, role, created, revoked
    rows = {line.split("\t")[2]: line.split("\t")[3:5] for line in listed}
    assert rows["erin desk"] == rows["erin laptop"] == ["erin", "user"] and rows["operator"] == ["ops", "admin"]
    bad = runner.invoke(cli, ["admin", "create-key", "--name", "x", "--owner", " "], env=env)
    assert bad.exit_code == 2 and "--owner" in bad.output and "empty" in bad.output
    wrong_role = runner.invoke(cli, ["admin", "create-key", "--name", "x", "--role", "root"], env=env)
    assert wrong_role.exit_code == 2 and "--role" in wrong_role.output

    def scenes(token: str) -> dict:
        with httpx.Client(base_url=sqlite_api.server.base_url, headers={"Authorization": f"Bearer {token}"}) as api:
            return api.get("/v1/scenes", params={"limit": 200}).json()

    # A fresh owner has nothing: 0 scenes for erin's keys; the admin sees at least the pool's own scenes.
    assert scenes(desk) == scenes(laptop) and scenes(desk)["total"] == 0
    assert scenes(admin)["total"] >= scenes(sqlite_api.key)["total"]


def test_cli_as_a_real_process(api):
    command = [sys.executable, "-m", "services.cli", "admin", "create-key", "--name", "process"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=api.server.env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    token = result.stdout.strip()
    assert token.startswith("lens_") and "id: " in result.stderr
    response = httpx.get(f"{api.server.base_url}/v1/jobs", headers={"Authorization": f"Bearer {token}"})
    assert response.status_code == 200


def test_cli_refuses_production_with_default_secret(tmp_path):
    runner = CliRunner()
    env = {"LENS_ENV": "production", "LENS_DATA_DIR": str(tmp_path), "LENS_SECRET_KEY": ""}
    result = runner.invoke(cli, ["admin", "create-key", "--name", "x"], env=env)
    assert result.exit_code != 0
    assert "LENS_SECRET_KEY" in result.output
    assert not (tmp_path / "lens.db").exists()


LONG_ID = "x" * 65  # ids are at most 64 characters
ROUTES_WITH_IDS = [
    ("GET", "/v1/scenes/{id}"),
    ("DELETE", "/v1/scenes/{id}"),
    ("GET", "/v1/jobs/{id}"),
    ("POST", "/v1/jobs/{id}/cancel"),
    ("GET", "/v1/jobs/{id}/artifacts"),
]
ALL_ROUTES = [
    ("POST", "/v1/scenes"),
    ("GET", "/v1/scenes"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs"),
    ("GET", f"/v1/artifacts/jobs/{ID}/poses.json"),
    ("GET", "/metrics"),
    *[(method, path.format(id=ID)) for method, path in ROUTES_WITH_IDS],
]


@pytest.mark.parametrize("method, path", ROUTES_WITH_IDS)
def test_unknown_ids_are_404_and_overlong_ids_422(sqlite_api, method, path):
    missing = sqlite_api.client.request(method, path.format(id=ID))
    assert missing.status_code == 404, missing.text
    assert missing.json()["error"]["code"] == "not_found"
    overlong = sqlite_api.client.request(method, path.format(id=LONG_ID))
    assert overlong.status_code == 422, overlong.text
    assert overlong.json()["detail"][0]["loc"][0] == "path"


@pytest.mark.parametrize("method, path", ALL_ROUTES)
def test_every_route_refuses_an_oversized_body_with_413(sqlite_api, method, path):
    # 3 MiB: over the 2 MiB upload limit of POST /v1/scenes and the 64 KiB limit everywhere else.
    response = sqlite_api.client.request(
        method, path, content=b"{" + b" " * (3 * 1024**2) + b"}", headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 413, response.text
    assert response.json()["error"]["code"] == "content_too_large"


def test_scene_json_body_has_the_small_limit(sqlite_api):
    # 100 KB of JSON to POST /v1/scenes: under the upload limit, over the 64 KiB JSON limit. Chunked, so
    # the route (not the middleware) has to count it.
    def chunks():
        yield b'{"uri": "'
        for _ in range(100):
            yield b"a" * 1000
        yield b'"}'

    response = sqlite_api.client.post("/v1/scenes", content=chunks(), headers={"Content-Type": "application/json"})
    assert response.status_code == 413
    assert "JSON body" in response.json()["error"]["message"]


def test_serve_command_runs_the_api(tmp_path):
    from farm_servers import free_port

    port = free_port()
    env = {"LENS_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin", "LENS_BROKER_URL": "redis://127.0.0.1:6379/13"}
    command = [sys.executable, "-m", "services.cli", "serve", "--port", str(port), "--log-level", "warning"]
    process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                break
            except httpx.HTTPError:
                time.sleep(0.1)
        assert response.json() == {"status": "ok"}
        assert (tmp_path / "lens.db").is_file()  # the schema was created on start
    finally:
        process.terminate()
        process.wait(timeout=10)
