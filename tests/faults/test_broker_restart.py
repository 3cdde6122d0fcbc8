"""Redis (the farm's own, on its own port, keeping nothing on disk) restarts in the middle of a job: every queued
and unacknowledged message is gone, yet the running job and the jobs queued behind it complete, because their
state is in the job store and the reconciler sends the lost messages again."""

from __future__ import annotations

import re

import pytest
from faultfarm import check_dataset

from services.contracts import Queue
from workers.reconciler import broker_task_ids
from workers.tasks.render import chunk_task_id

pytestmark = pytest.mark.slow

VIEWS, CHUNK = 48, 4  # 12 chunks: about 5 s of rendering on the two gpu workers


def test_jobs_complete_across_a_redis_restart(farm):
    running = farm.submit(farm.render_body(VIEWS, CHUNK))
    farm.wait_progress(running, 2)
    farm.cpu.kill()  # nobody takes the next jobs' entry tasks: they wait in Redis, and so do the chunks
    queued = [farm.submit(farm.render_body(8, CHUNK)) for _ in range(2)]
    with farm.redis.client() as client:
        waiting = broker_task_ids(client, "", [queue.value for queue in Queue])
    assert set(queued) <= waiting and farm.job(queued[0])["state"] == "queued"
    assert chunk_task_id(running, VIEWS // CHUNK - 1) in waiting, farm.chunks(running)  # the last had not started

    farm.redis.kill()
    farm.redis.start()
    with farm.redis.client() as client:
        assert not broker_task_ids(client, "", [queue.value for queue in Queue]) & (waiting | set(queued))
    # While messages are lost, status still comes from the job store.
    assert farm.job(queued[1])["state"] == "queued" and farm.job(running)["state"] == "running"
    farm.cpu.start()
    farm.cpu.wait_ready()

    for job_id, views in ((running, VIEWS), *((job_id, 8) for job_id in queued)):
        check_dataset(farm, farm.wait_job(job_id, 90), views, CHUNK)
    log = farm.cpu.log.read_text(errors="replace")
    for job_id in queued:  # their entry tasks were sent again by the reconciler, from the job store
        assert re.search(rf"job {job_id} is queued but its lens.plan_render task is not in the broker", log)
    assert re.search(rf"{running}-chunk-\d+ is queued but not in the broker; sent again", log)
    # The reconciler runs in the worker that consumes `cpu`, not in the gpu workers.
    assert not any("reconciler:" in worker.log.read_text(errors="replace") for worker in farm.gpu)
