"""The API's busiest paths, made cheap without giving anything up: the API key cache (revocation still takes
effect), POST /v1/jobs written with Core statements and GET /v1/jobs/{id} read as plain rows (same answers as the
ORM gave), and the SQLite job store's WAL mode."""

from __future__ import annotations

import pytest
from farm_servers import TEST_SECRET
from scene_archives import seven_scenes_files, zip_bytes
from sqlalchemy import select, update

from services.api.auth import create_key, hash_key
from services.api.keycache import ApiKeyCache
from services.api.tenancy import Principal
from services.contracts import PIPELINE_STAGES
from services.db import ApiKey, Database, Job, JobStage, utcnow
from services.domain.vocabulary import Role

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
RESOLUTION = {"width": 160, "height": 120}


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


ALICE = Principal(key_id="key-alice", key_name="alice", owner="alice", role=Role.user)
BOB = Principal(key_id="key-bob", key_name="bob", owner="bob", role=Role.user)


def test_key_cache_trusts_a_confirmation_for_ttl_seconds_only():
    clock = FakeClock()
    cache = ApiKeyCache(ttl_s=2.0, clock=clock)
    assert cache.get("digest-a") is None  # never confirmed
    cache.put("digest-a", ALICE)  # confirmed at t = 1000
    clock.now = 1001.999  # 1.999 s later: still inside the 2 s
    assert cache.get("digest-a") == ALICE
    clock.now = 1002.0  # exactly 2 s: expired, and dropped
    assert cache.get("digest-a") is None
    assert len(cache) == 0


def test_key_cache_reconfirmation_restarts_the_clock_and_zero_ttl_is_off():
    clock = FakeClock()
    cache = ApiKeyCache(ttl_s=2.0, clock=clock)
    cache.put("digest-a", ALICE)  # trusted until 1002
    clock.now = 1001.5
    cache.put("digest-a", ALICE)  # confirmed again: trusted until 1003.5
    clock.now = 1003.0
    assert cache.get("digest-a") == ALICE
    off = ApiKeyCache(ttl_s=0.0, clock=clock)
    off.put("digest-a", ALICE)
    assert off.get("digest-a") is None and len(off) == 0


def test_key_cache_holds_at_most_max_entries_oldest_confirmation_first_out():
    clock = FakeClock()
    cache = ApiKeyCache(ttl_s=60.0, max_entries=2, clock=clock)
    cache.put("digest-a", ALICE)
    cache.put("digest-b", BOB)
    cache.put("digest-a", ALICE)  # a is now the newest confirmation; b the oldest
    cache.put("digest-c", Principal(key_id="key-carol", key_name="carol", owner="carol", role=Role.user))
    assert len(cache) == 2
    assert cache.get("digest-b") is None  # evicted
    assert cache.get("digest-a") == ALICE and cache.get("digest-c").key_id == "key-carol"


def _revoke(database_url: str, token: str) -> None:
    db = Database(database_url)
    try:
        with db.session() as session:
            session.execute(
                update(ApiKey).where(ApiKey.key_hash == hash_key(TEST_SECRET, token)).values(revoked_at=utcnow())
            )
    finally:
        db.dispose()


def test_only_confirmed_keys_are_cached(long_key_cache_api):
    """With LENS_API_KEY_CACHE_S=300: a key used once keeps working after it is revoked behind the server's back
    (the cache answered, which is what saves the database round trip); a key revoked before its first use, an
    unknown key and a brand new key all go to the database."""
    api = long_key_cache_api
    server = api.server
    used = server.create_key("used, then revoked")
    assert api.anonymous.get("/v1/jobs", headers={"Authorization": f"Bearer {used}"}).status_code == 200
    _revoke(server.database_url, used)
    assert api.anonymous.get("/v1/jobs", headers={"Authorization": f"Bearer {used}"}).status_code == 200
    never_used = server.create_key("revoked before first use")
    _revoke(server.database_url, never_used)
    assert api.anonymous.get("/v1/jobs", headers={"Authorization": f"Bearer {never_used}"}).status_code == 401
    assert api.anonymous.get("/v1/jobs", headers={"Authorization": "Bearer lens_unknown"}).status_code == 401
    # A key created after the unknown one was refused works at once: refusals are not remembered.
    db = Database(server.database_url)
    with db.session() as session:
        fresh = create_key(session, TEST_SECRET, "fresh").token
    db.dispose()
    assert api.anonymous.get("/v1/jobs", headers={"Authorization": f"Bearer {fresh}"}).status_code == 200


@pytest.fixture(scope="module")
def scene_id(api, shared_data) -> str:
    response = api.client.post(
        "/v1/scenes", files={"archive": ("kitchen.zip", zip_bytes(seven_scenes_files(shared_data)))}
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def _without_clock(job: dict) -> dict:
    """A job record less the durations counted up to now (they grow between two reads)."""
    timings = {k: v for k, v in job["timings"].items() if k not in ("queued_s", "running_s")}
    return {**job, "timings": timings}


@pytest.mark.parametrize(
    "body",
    [
        {
            "kind": "pipeline",
            "poses": {"preset": "indoor", "n": 5},
            "render": {"resolution": RESOLUTION},
            "regressor": {"epochs": 1},
        },
        {"kind": "render", "poses": [IDENTITY] * 3, "resolution": RESOLUTION},
    ],
    ids=["pipeline", "render"],
)
def test_the_202_answer_is_what_get_reads_back_and_the_rows_are_complete(api, scene_id, body):
    if body["kind"] == "pipeline":
        body = {**body, "scene_id": scene_id}
    else:
        checkpoint = api.client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene_id}).json()
        body = {**body, "checkpoint": {"job_id": checkpoint["id"]}}
    accepted = api.client.post("/v1/jobs", json=body)
    assert accepted.status_code == 202, accepted.text
    assert accepted.headers["content-type"] == "application/json"
    job = accepted.json()
    read = api.client.get(f"/v1/jobs/{job['id']}")
    assert read.status_code == 200 and read.headers["content-type"] == "application/json"
    assert _without_clock(read.json()) == _without_clock(job)
    # The rows hold what the ORM's defaults used to fill in.
    db = Database(api.server.database_url)
    with db.sessions() as session:
        row = session.get(Job, job["id"])
        stages = session.scalars(select(JobStage).where(JobStage.job_id == job["id"]).order_by(JobStage.position))
        stages = [(s.position, s.name, s.state, s.progress_done, s.progress_total) for s in stages]
    db.dispose()
    assert (row.state, row.attempts, row.progress_done, row.stage, row.error_reason) == ("queued", 0, 0, None, None)
    assert row.created_at == row.updated_at == row.dispatched_at and row.started_at is None
    if body["kind"] == "pipeline":
        assert stages == [(i, name, "queued", 0, 0) for i, name in enumerate(PIPELINE_STAGES)]
        assert row.progress_total == 0
    else:
        assert stages == [(0, "render", "queued", 0, 0)]
        assert row.progress_total == 3  # three explicit poses
        assert job["progress"] == {"done": 0, "total": 3, "fraction": 0.0}


def test_sqlite_job_store_is_in_wal_mode_with_normal_sync(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'lens.db'}")
    db.migrate()
    with db.engine.connect() as connection:
        pragma = {
            name: connection.exec_driver_sql(f"PRAGMA {name}").scalar()
            for name in ("journal_mode", "synchronous", "foreign_keys", "busy_timeout")
        }
    # synchronous: 0 OFF, 1 NORMAL, 2 FULL, 3 EXTRA.
    assert pragma == {"journal_mode": "wal", "synchronous": 1, "foreign_keys": 1, "busy_timeout": 30000}
    assert (tmp_path / "lens.db-wal").exists()  # the write-ahead log of the migration's commit
    db.dispose()
