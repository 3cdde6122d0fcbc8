"""The S3 endpoint goes away for a while (its proxy killed, moto keeping every object) in the middle of a render:
every store call retries with backoff, so no chunk attempt is lost, and the job ends with each view exactly once.
The store's retry limits are checked in-process against the same proxy."""

from __future__ import annotations

import logging
import time

import pytest
from faultfarm import AWS_TEST_ENV, BUCKET, check_dataset

from services.storage import StorageError
from services.storage.s3 import S3Retry, S3Store

pytestmark = pytest.mark.slow

VIEWS, CHUNK = 24, 4
OUTAGE_S = 3.0


def test_a_render_survives_an_s3_outage(farm):
    job_id = farm.submit(farm.render_body(VIEWS, CHUNK))
    farm.wait_progress(job_id, 2)
    farm.s3.kill()
    down_at = time.monotonic()
    time.sleep(OUTAGE_S)
    during = farm.job(job_id)  # status comes from the job store, not from S3
    stored_during = len(farm.keys(f"jobs/{job_id}/views/"))
    farm.s3.start()
    outage_s = time.monotonic() - down_at
    job = farm.wait_job(job_id, 90)
    assert during["state"] == "running" and during["progress"]["done"] < VIEWS
    assert stored_during < VIEWS  # the outage really fell in the middle of the render
    chunks = check_dataset(farm, job, VIEWS, CHUNK)
    # The workers kept their leases through the outage (renewed from the job store), and their store calls
    # retried until S3 was back: no chunk was handed on or retried.
    assert [chunk.attempts for chunk in chunks] == [1] * len(chunks)
    logs = "".join(worker.log.read_text(errors="replace") for worker in farm.gpu)
    assert "EndpointConnectionError; retry" in logs
    print(f"outage of {outage_s:.1f} s; {stored_during} views stored during it")


def test_store_retries_with_backoff_then_gives_up(farm, monkeypatch, caplog):
    for name, value in AWS_TEST_ENV.items():
        monkeypatch.setenv(name, value)
    store = S3Store(BUCKET, "retry-test", endpoint_url=farm.s3.endpoint_url,
                    retry=S3Retry(max_elapsed_s=1.0, first_delay_s=0.05, max_delay_s=0.4, jitter=0.0))
    farm.s3.kill()
    caplog.set_level(logging.WARNING, logger="lens.storage")
    started = time.monotonic()
    with pytest.raises(StorageError, match=r"jobs/x/a\.png: S3 unreachable: .* \(gave up after \d+ tries in"):
        store.put_bytes("jobs/x/a.png", b"view")
    elapsed = time.monotonic() - started
    # Waits 0.05, 0.1, 0.2, 0.4, 0.4 s (doubling, capped at 0.4): after 0.75 s of waiting the next 0.4 s would
    # pass the 1 s limit, so it gives up after four retries (three if the tries themselves took over 0.25 s).
    delays = [float(record.getMessage().rsplit(" in ", 1)[1].removesuffix(" s")) for record in caplog.records]
    assert delays in ([0.05, 0.1, 0.2, 0.4], [0.05, 0.1, 0.2]) and sum(delays) <= elapsed < 1.0 + 0.5
    farm.s3.start()
    assert store.put_bytes("jobs/x/a.png", b"view").size == 4 and store.get_bytes("jobs/x/a.png") == b"view"
