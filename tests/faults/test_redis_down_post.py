"""Redis down during POST /v1/jobs, on the fault farm's real processes: the API answers 202 at once with the job
queued and not yet dispatched (its dispatch record committed with it), the scene it uses answers 409 to a DELETE
while the job is active, and once Redis is back the reconciler sends the record, the job runs and finishes, and
the scene can be deleted. No job is left never dispatched."""

from __future__ import annotations

import re
import time

import pytest
from sqlalchemy import select
from test_cancel_stages import toy_scene_archive, wait_for

from services.db import DispatchRecord

pytestmark = pytest.mark.slow


def test_a_post_while_redis_is_down_is_dispatched_once_it_is_back(farm, tmp_path):
    response = farm.http.post("/v1/scenes", files={"archive": ("toy.zip", toy_scene_archive(tmp_path / "toy"),
                                                                 "application/zip")})
    assert response.status_code == 201, response.text
    scene_id = response.json()["id"]
    wait_for(lambda: farm.http.get(f"/v1/scenes/{scene_id}").json()["validation"]["status"] == "valid", 60,
             "scene validation", farm)

    farm.redis.kill()
    started = time.monotonic()
    # 2 NeRF-W steps of the fast preset on the 16 x 12 toy world: a few seconds on the gpu worker.
    body = {"kind": "nerf_train", "scene_id": scene_id, "preset": "fast", "steps": 2}
    posted = farm.http.post("/v1/jobs", json=body, headers={"Idempotency-Key": "redis-down"})
    answered_s = time.monotonic() - started
    assert posted.status_code == 202, posted.text
    job = posted.json()
    # LENS_BROKER_TIMEOUT_S is 1 s in the fault farm, with one retry of the publish: well under 10 s.
    assert answered_s < 10, answered_s
    assert (job["state"], job["timings"]["dispatched_at"], job["error"]) == ("queued", None, None)
    replay = farm.http.post("/v1/jobs", json=body, headers={"Idempotency-Key": "redis-down"})
    assert (replay.status_code, replay.json()["id"]) == (202, job["id"])
    assert farm.http.delete(f"/v1/scenes/{scene_id}").status_code == 409  # in use by the queued job
    database = farm.database()
    try:
        with database.session() as session:
            record = session.scalars(select(DispatchRecord).where(DispatchRecord.job_id == job["id"])).one()
            assert record.sent_at is None and record.attempts >= 2  # the POST's send and the replay's

        farm.redis.start()
        done = farm.wait_job(job["id"], 120)
        assert done["state"] == "succeeded", done
        assert done["timings"]["dispatched_at"] is not None
        with database.session() as session:
            unsent = session.scalars(select(DispatchRecord.job_id).where(DispatchRecord.sent_at.is_(None))).all()
        assert unsent == []  # nothing left never dispatched, this job's record included
    finally:
        database.dispose()
    log = farm.cpu.log.read_text(errors="replace")
    assert re.search(rf"outbox {job['id']} \(job {job['id']}\) sent after \d+ failed sends", log), log[-3000:]
    assert farm.http.delete(f"/v1/scenes/{scene_id}").status_code == 204
