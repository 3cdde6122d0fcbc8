"""Poison chunks in real worker processes (`LENS_FAULT_INJECTION`, development only): a chunk that kills every
worker it meets and a chunk that always raises each fail their job after the attempt cap, naming the chunk and
why, while a healthy job submitted with them finishes."""

from __future__ import annotations

import re
import time

import pytest
from faultfarm import CHUNK_LEASE_S, CHUNK_MAX_ATTEMPTS, check_dataset

pytestmark = pytest.mark.slow

CHUNK = 4


def test_poison_chunks_fail_their_jobs_after_the_cap_and_other_jobs_finish(farm):
    for worker in farm.gpu:
        worker.stop()  # the jobs queue up until the workers come back with the faults armed
    killer = farm.submit(farm.render_body(12, CHUNK))  # chunk 1 (poses 4..7) kills its worker
    raiser = farm.submit(farm.render_body(8, CHUNK))  # chunk 0 (poses 0..3) raises
    healthy = farm.submit(farm.render_body(8, CHUNK))
    faults = f"kill:{killer}:1,raise:{raiser}:0"
    for worker in farm.gpu:
        worker.start({"LENS_FAULT_INJECTION": faults})

    # The test is the supervisor (Kubernetes in a deployment): a dead worker is started again.
    restarts = 0
    deadline = time.monotonic() + 120
    while any(farm.job(job_id)["state"] in ("queued", "running") for job_id in (killer, raiser, healthy)):
        assert time.monotonic() < deadline, f"{[farm.job(j) for j in (killer, raiser, healthy)]}\n{farm.logs()}"
        for worker in farm.gpu:
            if not worker.alive():
                restarts += 1
                worker.start()
        time.sleep(0.1)

    # The killer chunk was claimed 3 times (the cap), killing a worker each time; the reconciler found the third
    # lease expired at the cap and failed the job, naming the chunk and the last lost worker.
    job = farm.job(killer)
    assert (job["state"], job["error"]["reason"]) == ("failed", "chunk_failed"), job
    assert re.fullmatch(rf"render chunk 1 \(poses 4\.\.7\) was started {CHUNK_MAX_ATTEMPTS} times without finishing; "
                        r"last attempt: worker gpu[12]@\S+/\d+ lost: no heartbeat for [0-9.]+ s "
                        rf"\(lease {CHUNK_LEASE_S:g} s\)",
                        job["error"]["message"]), job["error"]
    assert job["stages"][0]["state"] == "failed" and job["stages"][0]["error"] == job["error"]["message"]
    poisoned = farm.chunks(killer)[1]
    assert (poisoned.state, poisoned.attempts) == ("failed", CHUNK_MAX_ATTEMPTS)
    assert restarts == CHUNK_MAX_ATTEMPTS  # one dead worker per attempt, and no other death
    assert not set(farm.keys(f"jobs/{killer}/views/")) & {f"jobs/{killer}/views/{i:06d}.png" for i in range(4, 8)}

    # The raising chunk was retried in the same worker up to the cap; the job names the chunk and the error.
    job = farm.job(raiser)
    assert (job["state"], job["error"]["reason"]) == ("failed", "chunk_failed"), job
    assert job["error"]["message"] == (f"render chunk 0 (poses 0..3) attempt {CHUNK_MAX_ATTEMPTS}: InjectedFault: "
                                       f"injected fault in render chunk 0 of job {raiser}")
    assert (farm.chunks(raiser)[0].state, farm.chunks(raiser)[0].attempts) == ("failed", CHUNK_MAX_ATTEMPTS)

    # The healthy job, rendered by the same workers in between, is complete.
    check_dataset(farm, farm.job(healthy), 8, CHUNK)
