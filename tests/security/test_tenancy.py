"""Tenancy on a real uvicorn: every scene and job belongs to its key's owner. Owner B's key on owner A's ids gets
exactly what it gets for ids that do not exist (404, or the body reference's 422 `not_found`), on every route of
the app's own route table; lists are disjoint; an admin key sees both owners; per-owner quotas answer 429 with
`Retry-After` and name the quota."""

from __future__ import annotations

import io
import json
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
from farm_servers import ApiServer
from PIL import Image
from route_table import app_and_routes, concrete, path_parameters, public_paths
from scene_archives import seven_scenes_files, zip_bytes

from lens_client import LensClient, QuotaExceeded
from services.db import Database, utcnow
from services.domain import states
from services.storage import LocalStore
from services.storage.keys import checkpoint_key, scene_archive_key
from workers import jobstate

ID_PARAMETERS = {"job_id", "scene_id", "key"}
"""Path parameters that name a scene, a job or an object of one."""
NOT_BY_ID = {
    ("GET", "/v1/jobs"): "list",
    ("GET", "/v1/scenes"): "list",
    ("POST", "/v1/jobs"): "body references",
    ("POST", "/v1/scenes"): "body references",
    ("GET", "/metrics"): "farm-wide counts, no ids",
}
"""Every protected route without an id in its path, and how its tenancy is checked below. A new route must be
added here or carry an id in its path (then it is checked like the others): the route-table test fails
otherwise."""


def png() -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (8, 8), (10, 20, 30)).save(buffer, format="PNG")
    return buffer.getvalue()


REQUESTS = {
    ("POST", "/v1/regressors/{job_id}/localize"): {"content": png(), "headers": {"Content-Type": "image/png"}},
}
"""What a route needs besides its path to get as far as looking its ids up (localize reads the image first)."""


@dataclass
class Owners:
    """Keys of two owners and an admin on the security API, and owner A's records."""

    server: ApiServer
    a: httpx.Client
    a_second: httpx.Client
    """Another key of owner A: the same owner, so the same records."""
    b: httpx.Client
    admin: httpx.Client
    ids: dict[str, str]
    """Owner A's records by path parameter: job_id (a nerf_train job), regressor_job_id, scene_id, key."""
    b_scene_id: str
    b_job_id: str


def client(server: ApiServer, key: str) -> httpx.Client:
    return httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)


def upload(api: httpx.Client, archive: bytes, name: str) -> str:
    response = api.post("/v1/scenes", files={"archive": (f"{name}.zip", archive)})
    assert response.status_code == 201, response.text
    return response.json()["id"]


def submit(api: httpx.Client, body: dict) -> str:
    response = api.post("/v1/jobs", json=body)
    assert response.status_code == 202, response.text
    return response.json()["id"]


@pytest.fixture(scope="module")
def owners(secure_api, shared_data) -> Iterator[Owners]:
    server = secure_api.server
    a = client(server, server.create_key("alice-desktop", owner="alice"))
    a_second = client(server, server.create_key("alice-laptop", owner="alice"))
    b = client(server, server.create_key("bob", owner="bob"))
    admin = client(server, server.create_key("ops", owner="ops", role="admin"))
    archive = zip_bytes(seven_scenes_files(shared_data))
    scene_id = upload(a, archive, "alice")
    job_id = submit(a, {"kind": "nerf_train", "scene_id": scene_id})  # queued: this farm has no gpu worker
    regressor_job_id = submit(a, {"kind": "train_regressor", "scene_id": scene_id, "epochs": 1})
    key = checkpoint_key(job_id, "model.json")
    LocalStore(server.workdir / "storage").put_bytes(key, b'{"preset": "small"}')  # as a worker would store it
    b_scene_id = upload(b, archive, "bob")
    b_job_id = submit(b, {"kind": "nerf_train", "scene_id": b_scene_id})
    ids = {"job_id": job_id, "regressor_job_id": regressor_job_id, "scene_id": scene_id, "key": key}
    yield Owners(server, a, a_second, b, admin, ids, b_scene_id, b_job_id)
    for api in (a, a_second, b, admin):
        api.close()


def unknown_ids(ids: dict[str, str]) -> dict[str, str]:
    """Ids of the same shape as `ids` that exist nowhere."""
    job, regressor, scene = (str(uuid.uuid4()) for _ in range(3))
    return {"job_id": job, "regressor_job_id": regressor, "scene_id": scene, "key": checkpoint_key(job, "model.json")}


def path_values(path: str, ids: dict[str, str]) -> dict[str, str]:
    """The values of a route's path parameters: the regressor job for localize, else the nerf_train job."""
    values = dict(ids)
    if "/regressors/" in path:
        values["job_id"] = ids["regressor_job_id"]
    return values


def call(api: httpx.Client, method: str, path: str, ids: dict[str, str]) -> tuple[int, str]:
    """(status, body) of the route with its path filled from `ids`; a stream is closed after its head."""
    with api.stream(method, concrete(path, path_values(path, ids)), **REQUESTS.get((method, path), {})) as response:
        body = response.read().decode() if response.status_code != 200 else ""
        return response.status_code, body


def swap(text: str, ids: dict[str, str], unknown: dict[str, str]) -> str:
    """`text` with every id of `ids` replaced by its counterpart in `unknown` (the key before the job id in it)."""
    for name in ("key", "regressor_job_id", "job_id", "scene_id"):
        text = text.replace(ids[name], unknown[name])
    return text


def test_every_route_is_checked_for_tenancy(tmp_path):
    app, routes = app_and_routes(tmp_path)
    protected = {(method, path) for method, path in routes if path not in public_paths(app)}
    by_id = {route for route in protected if set(path_parameters(route[1])) & ID_PARAMETERS}
    # Every protected route either names an id in its path (checked by the next test) or is one of NOT_BY_ID.
    assert protected - by_id == set(NOT_BY_ID), protected - by_id
    assert len(by_id) >= 8, by_id
    assert not [route for route in by_id if set(path_parameters(route[1])) - ID_PARAMETERS]


def test_another_owners_ids_answer_like_ids_that_do_not_exist(owners, tmp_path):
    app, routes = app_and_routes(tmp_path)
    by_id = [(method, path) for method, path in routes
             if path not in public_paths(app) and set(path_parameters(path)) & ID_PARAMETERS]
    ids, unknown = owners.ids, unknown_ids(owners.ids)
    checked = []
    for method, path in by_id:
        status, body = call(owners.b, method, path, ids)
        missing_status, missing_body = call(owners.b, method, path, unknown)
        # Bob asking for Alice's id gets the very answer he gets for an id nobody has: 404, the same body once
        # the ids are swapped, so nothing tells him that the id exists.
        assert status == 404, (method, path, status, body)
        assert (status, swap(body, ids, unknown)) == (missing_status, missing_body), (method, path)
        assert "alice" not in body
        checked.append((method, path))
    assert len(checked) == len(by_id)
    # Nothing Bob sent changed Alice's records: her job is still queued (cancel), her scene still there (delete).
    assert owners.a.get(f"/v1/jobs/{ids['job_id']}").json()["state"] == "queued"
    assert owners.a.get(f"/v1/scenes/{ids['scene_id']}").status_code == 200
    # With Alice's keys (both) and the admin's, the same reads find the records; localize gets past the lookup to
    # "no exported regressor" (a different 404: the train_regressor job exists but never ran).
    for api in (owners.a, owners.a_second, owners.admin):
        for method, path in by_id:
            if method != "GET":
                continue
            status, body = call(api, method, path, ids)
            assert status == 200, (method, path, status, body)
        status, body = call(api, "POST", "/v1/regressors/{job_id}/localize", ids)
        assert status == 404 and "has no exported regressor" in body, body


def test_body_and_query_references_to_another_owners_ids_are_not_found(owners):
    ids, unknown = owners.ids, unknown_ids(owners.ids)
    storage = owners.server.workdir / "storage"
    checkpoint_uri = (storage / ids["key"]).as_uri()
    bodies = [
        {"kind": "nerf_train", "scene_id": ids["scene_id"]},
        {"kind": "poses", "checkpoint": {"job_id": ids["job_id"]}, "preset": "indoor", "n": 5},
        {"kind": "poses", "checkpoint": {"uri": checkpoint_uri}, "preset": "indoor", "n": 5},
    ]
    for body in bodies:
        theirs = owners.b.post("/v1/jobs", json=body)
        missing = owners.b.post("/v1/jobs", json=json.loads(swap(json.dumps(body), ids, unknown)))
        assert theirs.status_code == 422, theirs.text
        assert theirs.json()["detail"][0]["type"] == "not_found"
        assert swap(theirs.text, ids, unknown) == missing.text
        # The same body is Alice's to send: her scene is found, her checkpoint too (202).
        assert owners.a.post("/v1/jobs", json=body).status_code == 202
    # A scene registered from the store by URI: not from Alice's archive.
    archive_uri = (storage / scene_archive_key(ids["scene_id"], "zip")).as_uri()
    theirs = owners.b.post("/v1/scenes", json={"uri": archive_uri})
    assert theirs.status_code == 422 and theirs.json()["error"]["message"] == f"uri: no object at {archive_uri!r}"
    # Filtering Bob's job list by Alice's scene finds nothing (0 of Alice's 2 + 3 jobs on it).
    listed = owners.b.get("/v1/jobs", params={"scene_id": ids["scene_id"]}).json()
    assert listed["total"] == 0 and listed["items"] == []


def listed(api: httpx.Client, route: str) -> set[str]:
    response = api.get(route, params={"limit": 200})
    assert response.status_code == 200, response.text
    return {item["id"] for item in response.json()["items"]}


def test_lists_are_disjoint_and_the_admin_sees_both(owners):
    ids = owners.ids
    for route in ("/v1/jobs", "/v1/scenes"):
        alice, alice_laptop, bob, admin = (listed(api, route) for api in
                                           (owners.a, owners.a_second, owners.b, owners.admin))
        assert alice and bob and not alice & bob
        assert alice == alice_laptop  # two keys, one owner
        assert alice | bob <= admin
    # Alice's scene and jobs are hers; Bob's are his (the fixture made one scene and one job each).
    assert {ids["scene_id"]} == listed(owners.a, "/v1/scenes")
    assert {ids["job_id"], ids["regressor_job_id"]} <= listed(owners.a, "/v1/jobs")
    assert {owners.b_scene_id} == listed(owners.b, "/v1/scenes")
    # Bob's jobs: his nerf_train job and his scene's validation job, nothing else.
    bob_jobs = owners.b.get("/v1/jobs", params={"limit": 200}).json()
    assert {item["kind"] for item in bob_jobs["items"]} <= {"nerf_train", "validate_scene"}
    assert owners.b_job_id in {item["id"] for item in bob_jobs["items"]}
    # The admin reads and cancels either owner's job.
    assert owners.admin.get(f"/v1/jobs/{owners.b_job_id}").status_code == 200
    assert owners.admin.post(f"/v1/jobs/{owners.b_job_id}/cancel").json()["state"] == "cancelled"


@pytest.fixture(scope="module")
def quota_farm(tmp_path_factory, shared_data) -> Iterator[tuple[ApiServer, bytes]]:
    archive = zip_bytes(seven_scenes_files(shared_data))
    folder = tmp_path_factory.mktemp("quotas")
    server = ApiServer(folder, f"sqlite:///{folder / 'lens.db'}", {
        "LENS_QUOTA_RUNNING_JOBS": "1",
        "LENS_QUOTA_QUEUED_JOBS": "2",
        "LENS_QUOTA_STORED_BYTES": str(2 * len(archive) + 100),  # two archives and 100 bytes of artifacts
        "LENS_QUOTA_RETRY_AFTER_S": "7",
    })
    try:
        yield server, archive
    finally:
        server.stop()
        server.clear_broker()


def refused(response: httpx.Response, name: str, limit: int, used: int) -> bool:
    assert response.status_code == 429, response.text
    assert response.headers["retry-after"] == "7"
    body = response.json()
    assert body["error"]["code"] == "quota_exceeded" and name in body["error"]["message"]
    assert body["quota"] == {"name": name, "limit": limit, "used": used, "setting": f"LENS_QUOTA_{name.upper()}"}
    return True


def test_quotas_answer_429_with_retry_after(quota_farm):
    server, archive = quota_farm
    size = len(archive)
    carol_key = server.create_key("carol")
    carol = client(server, carol_key)
    dave = client(server, server.create_key("dave"))
    db = Database(server.database_url)
    try:
        scene = upload(carol, archive, "one")  # stored: 0 + size <= 2 size + 100
        first = submit(carol, {"kind": "nerf_train", "scene_id": scene})
        second = submit(carol, {"kind": "nerf_train", "scene_id": scene})
        # Queued: 2 of 2 (the scene's validation job is the farm's, not counted); a third is refused.
        assert refused(carol.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene}), "queued_jobs", 2, 2)
        # The typed client raises it as QuotaExceeded (not retried: the caller decides whether to wait).
        with LensClient(server.base_url, api_key=carol_key) as farm, pytest.raises(QuotaExceeded) as error:
            farm.create_job({"kind": "nerf_train", "scene_id": scene})
        assert error.value.quota.name == "queued_jobs" and error.value.headers["retry-after"] == "7"
        # Another owner's quota is its own: Dave's first job goes in.
        submit(dave, {"kind": "nerf_train", "scene_id": upload(dave, archive, "dave")})
        # One of Carol's jobs starts (the worker's own transition): running 1 of 1, queued 1 of 2.
        with db.session() as session:
            assert states.mark_running(session, first, "nerf_train", utcnow())
        assert refused(carol.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene}), "running_jobs", 1, 1)
        # Both cancelled: 0 running, 0 queued, so a job goes in again.
        for job in (first, second):
            assert carol.post(f"/v1/jobs/{job}/cancel").status_code == 200
        third = submit(carol, {"kind": "nerf_train", "scene_id": scene})
        # Stored bytes: a second archive fits (2 size <= 2 size + 100), a third does not (3 size > 2 size + 100).
        spare = upload(carol, archive, "two")
        assert refused(carol.post("/v1/scenes", files={"archive": ("three.zip", archive)}), "stored_bytes",
                       2 * size + 100, 2 * size)
        # The job's artifacts as a worker records them at a stage's end: 100 bytes, so 2 size + 100 are stored,
        # the whole quota; a new job is refused until a scene is deleted (then size + 100 are stored).
        with db.session() as session:
            jobstate.record_artifact_bytes(session, third, 100)
        assert refused(carol.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene}), "stored_bytes",
                       2 * size + 100, 2 * size + 100)
        assert carol.delete(f"/v1/scenes/{spare}").status_code == 204
        submit(carol, {"kind": "nerf_train", "scene_id": scene})
    finally:
        db.dispose()
        carol.close()
        dave.close()


def test_a_scene_in_use_names_only_the_owners_own_jobs(owners):
    # The admin may run a job on Alice's scene; Alice's delete is refused (409) for it too, but the answer names
    # only her own jobs (her queued nerf_train job among them) and counts the admin's without its id.
    admin_job = submit(owners.admin, {"kind": "nerf_train", "scene_id": owners.ids["scene_id"]})
    response = owners.a.delete(f"/v1/scenes/{owners.ids['scene_id']}")
    assert response.status_code == 409, response.text
    message = response.json()["error"]["message"]
    assert owners.ids["job_id"] in message and admin_job not in message and "active jobs" in message
    assert owners.admin.post(f"/v1/jobs/{admin_job}/cancel").status_code == 200
