"""`GET /v1/jobs/{id}/events` on the real farm (uvicorn, Redis, a Celery worker): a pipeline followed to success over
events only, resumption after dropped connections (on another API process too), and the client's fallback to
polling behind a proxy that strips the stream."""

from __future__ import annotations

import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from lens_client import LensClient, RetryPolicy, WaitTimeout
from lens_client.events import decode, parse_stream

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
from farm_servers import ApiServer  # noqa: E402

from lens_core.events import COMMON_FIELDS, EVENT_FIELDS  # noqa: E402
from services.contracts import PIPELINE_STAGES  # noqa: E402

pytestmark = pytest.mark.slow


def read_stream(url: str, key: str, job_id: str, last_event_id: str | None = None, limit: int | None = None,
                ) -> list[dict]:
    """The events of one connection (at most `limit`, then the connection is dropped)."""
    headers = {"Authorization": f"Bearer {key}", **({"Last-Event-ID": last_event_id} if last_event_id else {})}
    events = []
    with httpx.stream("GET", f"{url}/v1/jobs/{job_id}/events", headers=headers, timeout=30) as response:
        assert response.status_code == 200, response.read()
        assert response.headers["content-type"].startswith("text/event-stream")
        for message in parse_stream(response.iter_lines()):
            if message.data is not None:
                events.append(decode(message))
                if limit is not None and len(events) == limit:
                    break
    return events


def assert_farm_shape(events: list[dict], job_id: str) -> None:
    for event in events:
        assert set(event) == set(COMMON_FIELDS) | set(EVENT_FIELDS[event["type"]]), event
        assert event["job_id"] == job_id and event["time"].endswith("Z")


def transitions(events: list[dict]) -> list[tuple]:
    """Every event but progress samples, as (id, type, stage, state): what any client must see alike (an artifacts
    event lists the outputs when it is sent, so a late client's lists more)."""
    return [(e["id"], e["type"], e.get("stage"), e.get("state")) for e in events if e["type"] != "progress"]


def test_a_pipeline_is_followed_to_success_over_events_only(farm, pipeline_job):
    # minifarm.finished_pipeline waited with wait_for_job(on_event=...): these came over the stream, live.
    events = list(pipeline_job.events)
    assert_farm_shape(events, pipeline_job.id)
    assert len({e["id"] for e in events}) == len(events)  # no event twice
    assert [(e["type"], e["state"]) for e in events[:2]] == [("state", "queued"), ("state", "running")]
    assert (events[-1]["type"], events[-1]["state"]) == ("state", "succeeded")
    # Each stage, in the farm's order: running, its progress, succeeded, then its artifacts.
    expected = [(kind, stage, state) for stage in PIPELINE_STAGES
                for kind, state in (("stage", "running"), ("stage", "succeeded"), ("artifacts", None))]
    assert [(e["type"], e["stage"], e.get("state")) for e in events[2:-1] if e["type"] != "progress"] == expected
    for stage in PIPELINE_STAGES:
        done = [e["done"] for e in events if e["type"] == "progress" and e["stage"] == stage]
        assert done == sorted(done) and done, (stage, done)  # monotone
        last = [e for e in events if e["type"] == "progress" and e["stage"] == stage][-1]
        assert last["done"] == last["total"] and last["fraction"] == 1.0
    render_progress = [e for e in events if e["type"] == "progress" and e["stage"] == "render"][-1]
    assert render_progress["total"] == 8  # minifarm.VIRTUAL_VIEWS
    announced = {e["stage"]: e for e in events if e["type"] == "artifacts"}
    assert any(item["kind"] == "checkpoint" for item in announced["nerf_train"]["items"])
    assert announced["render"]["views"] == 8  # the 8 rendered views, counted, not listed
    assert "manifest.json" in [item["name"] for item in announced["train_regressor"]["items"]]
    # A late client gets the same history (progress jumps to the final values): the events are the job's.
    replay = read_stream(farm.url, farm.key, pipeline_job.id)
    assert transitions(replay) == transitions(events)


def test_a_dropped_stream_resumes_with_last_event_id_on_another_api_process(farm, pipeline_job, tmp_path):
    whole = read_stream(farm.url, farm.key, pipeline_job.id)
    # A second uvicorn on the same job store: any API process resumes any client.
    other = ApiServer(tmp_path, farm.database_url, env={"LENS_STORAGE_URL": farm.storage.as_uri()})
    try:
        for cut in (1, 5, len(whole) - 1):
            first = read_stream(farm.url, farm.key, pipeline_job.id, limit=cut)
            rest = read_stream(other.base_url, farm.key, pipeline_job.id, last_event_id=first[-1]["id"])
            assert first + rest == whole, cut  # nothing lost, nothing repeated
        assert read_stream(other.base_url, farm.key, pipeline_job.id, last_event_id=whole[-1]["id"]) == []
    finally:
        other.stop()


def test_events_need_the_key_a_known_job_and_an_id_the_stream_sent(farm, pipeline_job):
    url = f"{farm.url}/v1/jobs/{pipeline_job.id}/events"
    auth = {"Authorization": f"Bearer {farm.key}"}
    assert httpx.get(url).status_code == 401
    missing = httpx.get(f"{farm.url}/v1/jobs/no-such-job/events", headers=auth)
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    # Not a token; a token of a 1-stage job (this one has 4); stage 9 of 4; 150 characters of nothing.
    for bad in ("garbage", "ss.0.1.1", "sssss.9.1.1", "x" * 150):
        answer = httpx.get(url, headers={**auth, "Last-Event-ID": bad})
        assert answer.status_code == 422, (bad, answer.text)
        assert answer.json()["error"]["field"] == "Last-Event-ID"
    assert httpx.get(url, headers={**auth, "Last-Event-ID": "x" * 201}).status_code == 422  # over the header limit


class Proxy:
    """A real HTTP proxy in front of the API: forwards every request; on `/events` it answers 404 (`strip`, an
    older server) or drops the connection after `cut_after` events (a proxy that closes long streams)."""

    def __init__(self, upstream: str, strip: bool = False, cut_after: int | None = None) -> None:
        self.stream_connections = 0
        self.job_reads = 0
        """GET /v1/jobs/{id} through the proxy."""
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                headers = {k: v for k, v in self.headers.items() if k.lower() not in ("host", "connection")}
                proxy.job_reads += self.path.startswith("/v1/jobs/") and self.path.count("/") == 3
                if self.path.endswith("/events"):
                    proxy.stream_connections += 1
                    if strip:
                        self._answer(404, b'{"detail":"Not Found"}', "application/json")
                        return
                    self._cut_stream(headers)
                    return
                answer = httpx.get(upstream + self.path, headers=headers, timeout=30)
                self._answer(answer.status_code, answer.content, answer.headers.get("content-type", ""))

            def _answer(self, status: int, body: bytes, content_type: str) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _cut_stream(self, headers: dict) -> None:
                with httpx.stream("GET", upstream + self.path, headers=headers, timeout=30) as answer:
                    self.send_response(answer.status_code)
                    self.send_header("Content-Type", answer.headers.get("content-type", ""))
                    self.send_header("Connection", "close")
                    self.end_headers()
                    events = 0
                    for line in answer.iter_lines():
                        self.wfile.write(line.encode() + b"\n")
                        self.wfile.flush()
                        events += line.startswith("data:")
                        if cut_after is not None and events >= cut_after and line == "":
                            break  # the connection drops mid-job
                self.close_connection = True

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_wait_for_job_resumes_through_a_proxy_that_drops_the_stream(farm, pipeline_job):
    # A render job of the pipeline's 8 virtual views at 8x6 in chunks of 2, followed through a proxy that drops
    # the connection after every 2 events.
    body = {"kind": "render", "checkpoint": {"job_id": pipeline_job.id}, "poses_job_id": pipeline_job.id,
            "resolution": {"width": 8, "height": 6}, "chunk_size": 2}
    proxy = Proxy(farm.url, cut_after=2)
    try:
        events = []
        with farm.client() as client:
            job = client.create_job(body)
        with LensClient(proxy.url, farm.key, retry=RetryPolicy(attempts=4, backoff_s=0.05)) as client:
            job = client.wait_for_job(job.id, timeout=120, poll=300, on_event=events.append)
    finally:
        proxy.stop()
    assert job.state == "succeeded"
    # At most 2 events a connection: the 7 or more events of a one-stage job (state queued, running, stage running,
    # progress..., stage succeeded, artifacts, state succeeded) took at least 4 connections, and no poll
    # (poll=300 s would have outlasted the test).
    assert proxy.stream_connections >= 4
    assert len({e["id"] for e in events}) == len(events)
    whole = read_stream(farm.url, farm.key, job.id)
    assert transitions(events) == transitions(whole)
    done = [e["done"] for e in events if e["type"] == "progress"]
    assert done == sorted(done) and done[-1] == 8


def test_wait_for_job_falls_back_to_polling_where_the_route_404s(farm, pipeline_job, idle):
    # An older server (or a proxy that strips the stream): /events answers 404 {"detail": "Not Found"}.
    proxy = Proxy(farm.url, strip=True)
    try:
        with LensClient(proxy.url, farm.key) as client:
            events = []
            job = client.wait_for_job(pipeline_job.id, timeout=5, poll=0.1, on_event=events.append)
            assert job.state == "succeeded" and events == []  # finished: no stream needed
    finally:
        proxy.stop()
    proxy = Proxy(idle.url, strip=True)
    queued = idle.queued_job()
    try:
        seen = []
        with LensClient(proxy.url, idle.key) as client:
            with pytest.raises(WaitTimeout) as waited:
                client.wait_for_job(queued, timeout=1.0, poll=0.1, on_update=seen.append)
        assert waited.value.last.id == queued and waited.value.last.state == "queued"
        assert proxy.stream_connections == 1  # one try of the stream, then polls
        # The first read, then polls every 0.1 s until the 1 s ran out (at least one, however loaded the machine).
        assert proxy.job_reads == len(seen) >= 2
    finally:
        proxy.stop()
        with idle.client() as client:
            client.cancel_job(queued)
