"""What the test farms share (so far tests/faults/faultfarm.py's `FaultFarm` and tests/client/minifarm.py's
`MiniFarm`): processes stopped in the reverse order they were started, and the job API as the tests drive it over an
authorised httpx client."""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx

FINISHED = ("succeeded", "failed", "cancelled")


class Harness:
    """Owns what a test farm started: each `cleanups` entry stops one thing; `stop()` runs them last first."""

    def __init__(self) -> None:
        self.cleanups: list[Callable[[], object]] = []

    def stop(self) -> None:
        for cleanup in reversed(self.cleanups):
            cleanup()
        self.cleanups = []

    def logs(self) -> str:
        """The tail of the farm's process logs, for failure messages."""
        return ""


class JobsOverHttp(Harness):
    """A farm whose API the tests call through `self.client` (an httpx.Client with the farm's API key)."""

    client: httpx.Client
    poll_s = 0.2
    """How often `wait_job` reads the job again, seconds."""

    def open_client(self, base_url: str, key: str) -> None:
        """The authorised client, closed by `stop()`."""
        self.client = httpx.Client(base_url=base_url, timeout=30, headers={"Authorization": f"Bearer {key}"})
        self.cleanups.append(self.client.close)

    def submit(self, body: dict) -> str:
        """POST /v1/jobs; the new job's id (the answer must be 202)."""
        response = self.client.post("/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        return response.json()["id"]

    def job(self, job_id: str) -> dict:
        """GET /v1/jobs/{id} (the answer must be 200)."""
        response = self.client.get(f"/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return response.json()

    def wait_job(self, job_id: str, timeout_s: float) -> dict:
        """The job once it has finished; AssertionError with the farm's logs after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["state"] in FINISHED:
                return job
            time.sleep(self.poll_s)
        raise AssertionError(f"job {job_id} not finished after {timeout_s} s: {self.job(job_id)}\n"
                             f"{self.details(job_id)}{self.logs()}")

    def details(self, job_id: str) -> str:
        """More about an unfinished job for the failure message (e.g. its render chunks); empty by default."""
        return ""
