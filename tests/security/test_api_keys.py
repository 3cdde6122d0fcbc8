"""Every route but the health probes (and the API's own documentation) refuses a request without a valid key;
the routes are read from the app itself, so a new route is covered the day it is added. Keys are stored only as
an HMAC and compared in constant time."""

from __future__ import annotations

import ast
import hashlib
import hmac
import inspect
import re

import pytest
from farm_servers import TEST_SECRET
from route_table import HEALTH, STATIC, app_and_routes, concrete, documentation
from sqlalchemy import select, update

from services.api import auth
from services.db import ApiKey, Database, Job, JobStage, Scene, utcnow


@pytest.fixture(scope="module")
def records(secure_api) -> dict[str, str]:
    """Ids of a real scene and job, so a refused request is refused for something that exists."""
    db = Database(secure_api.server.database_url)
    try:
        with db.session() as session:
            scene = Scene(name="private", format="nerfstudio", archive_key="scenes/x/archive.zip", archive_kind="zip",
                          archive_bytes=1, archive_members=1, validation_status="valid")
            session.add(scene)
            session.flush()
            job = Job(kind="nerf_train", scene_id=scene.id, request={}, request_hash="", state="succeeded",
                      stages=[JobStage(position=0, name="nerf_train", state="succeeded")])
            session.add(job)
            session.flush()
            return {"scene_id": scene.id, "job_id": job.id, "key": f"jobs/{job.id}/manifest.json"}
    finally:
        db.dispose()


def test_the_route_list_is_read_from_the_app(tmp_path):
    app, routes = app_and_routes(tmp_path)
    paths = {path for _, path in routes}
    # The routes every farm has had since the API issue; anything added later is checked the same way.
    assert {("POST", "/v1/jobs"), ("GET", "/v1/jobs/{job_id}"), ("POST", "/v1/scenes"),
            ("GET", "/v1/artifacts/{key:path}"), ("GET", "/metrics")} <= set(routes)
    assert HEALTH <= paths and documentation(app) <= paths


def revoked_key(secure_api) -> str:
    token = secure_api.server.create_key("revoked")
    db = Database(secure_api.server.database_url)
    try:
        with db.session() as session:
            session.execute(update(ApiKey).where(ApiKey.key_hash == auth.hash_key(TEST_SECRET, token))
                            .values(revoked_at=utcnow()))
    finally:
        db.dispose()
    return token


def test_every_route_but_health_and_docs_needs_a_valid_key(secure_api, records, tmp_path):
    app, routes = app_and_routes(tmp_path)
    public = HEALTH | documentation(app) | STATIC
    valid = secure_api.key
    # Same 12-character display prefix as a real key, wrong secret part: found by prefix, refused by the HMAC.
    forged = valid[: auth.DISPLAY_PREFIX_LENGTH] + "A" * (len(valid) - auth.DISPLAY_PREFIX_LENGTH)
    refused = {"missing": None, "not bearer": f"Basic {valid}", "empty": "Bearer", "unknown": "Bearer lens_unknown",
               "forged": f"Bearer {forged}", "revoked": f"Bearer {revoked_key(secure_api)}",
               "other secret": "Bearer " + valid.swapcase()}
    protected = [(method, path) for method, path in routes if path not in public]
    assert len(protected) >= 10
    for method, path in protected:
        url = concrete(path, records)
        for name, header in refused.items():
            headers = {} if header is None else {"Authorization": header}
            response = secure_api.anonymous.request(method, url, headers=headers)
            assert response.status_code == 401, (name, method, url, response.status_code, response.text)
            assert response.json()["error"]["code"] == "unauthorized" and response.headers["www-authenticate"] == \
                "Bearer"
            assert records["scene_id"] not in response.text and records["job_id"] not in response.text
        # The same request with the valid key gets past authentication.
        response = secure_api.client.request(method, url)
        assert response.status_code != 401, (method, url, response.text)
    for method, path in routes:  # what answers without a key holds no data
        if path in public:
            name = "favicon.png" if path.startswith("/docs/assets/") else "dashboard.js"  # a file each route serves
            response = secure_api.anonymous.request(method, concrete(path, {"name": name}))
            assert response.status_code == 200, path
            assert not {records["scene_id"], records["job_id"], "private"} & set(re.findall(r"[\w-]+", response.text))


def test_keys_are_stored_only_as_an_hmac(secure_api):
    token = secure_api.server.create_key("at rest")
    db = Database(secure_api.server.database_url)
    try:
        with db.session() as session:
            row = session.scalar(select(ApiKey).where(ApiKey.name == "at rest"))
            assert row.key_hash == hmac.new(TEST_SECRET.encode(), token.encode(), hashlib.sha256).hexdigest()
            assert row.prefix == token[: auth.DISPLAY_PREFIX_LENGTH]
    finally:
        db.dispose()
    # Nothing of the secret part (after the 12-character display prefix) is anywhere in the database file.
    secret_part = token[auth.DISPLAY_PREFIX_LENGTH:]
    database_file = secure_api.server.database_url.removeprefix("sqlite:///")
    for path in (database_file, database_file + "-wal"):
        try:
            content = open(path, "rb").read()
        except FileNotFoundError:
            continue
        assert secret_part.encode() not in content and token.encode() not in content


def test_keys_are_compared_in_constant_time():
    """find_key compares HMACs with hmac.compare_digest, never with == or in an SQL equality on the hash."""
    tree = ast.parse(inspect.getsource(auth.find_key))
    calls = {ast.unparse(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
    assert "hmac.compare_digest" in calls
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq) for op in node.ops):
            assert "key_hash" not in ast.unparse(node) and "digest" not in ast.unparse(node), ast.unparse(node)
