"""uvicorn SIGKILLed in the middle of a job and started again on the same port: the workers carry on without it,
nothing accepted before the kill is lost, and status reads the same job store as before."""

from __future__ import annotations

import httpx
import pytest
from faultfarm import check_dataset

pytestmark = pytest.mark.slow

VIEWS, CHUNK = 24, 4


def test_api_killed_mid_job_loses_nothing(farm):
    rendering = farm.submit(farm.render_body(VIEWS, CHUNK))
    before = farm.wait_progress(rendering, 2)
    accepted = farm.submit(farm.render_body(4, CHUNK))  # answered 202 just before the kill
    listed = {item["id"] for item in farm.http.get("/v1/jobs", params={"kind": "render"}).json()["items"]}
    farm.api.kill()
    with pytest.raises(httpx.TransportError):
        farm.http.get("/healthz", timeout=2)
    # The render goes on while the API is down: the workers need only Redis, PostgreSQL and S3.
    farm.wait_until_views(rendering, before["progress"]["done"] + 2)
    farm.api.start()

    after = farm.job(rendering)
    assert after["state"] in ("running", "succeeded") and after["progress"]["done"] >= before["progress"]["done"] + 2
    assert after["timings"]["created_at"] == before["timings"]["created_at"] and after["request"] == before["request"]
    assert farm.job(accepted)["state"] in ("queued", "running", "succeeded")
    assert listed <= {item["id"] for item in farm.http.get("/v1/jobs", params={"kind": "render"}).json()["items"]}
    assert farm.http.get("/readyz").status_code == 200
    check_dataset(farm, farm.wait_job(rendering, 90), VIEWS, CHUNK)
    check_dataset(farm, farm.wait_job(accepted, 90), 4, CHUNK)
