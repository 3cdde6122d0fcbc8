"""Retries on 503, with real parts: the API (uvicorn) on a Redis of its own, which the test stops (every scene
upload answers 503 broker_unavailable; a job is accepted, its dispatch left to the outbox) and starts again on the
same port while the client backs off."""

from __future__ import annotations

import subprocess
import threading
import time

import httpx
import pytest
from farm_harness import RedisProcess
from farm_servers import ApiServer

from lens_client import LensClient, RetryPolicy, ServiceUnavailable
from lens_client.retry import parse_retry_after

pytestmark = pytest.mark.slow


class CountingTransport(httpx.HTTPTransport):
    """httpx's own transport, noting the status of every response."""

    def __init__(self) -> None:
        super().__init__()
        self.statuses: list[int] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = super().handle_request(request)
        self.statuses.append(response.status_code)
        return response


@pytest.fixture
def own_broker(tmp_path):
    """(Redis, the API using it, an API key, a scene id) for one test."""
    from lens_core.datasets.toyworld import make_scene, write_scene

    redis = RedisProcess(tmp_path)
    api = None
    try:
        api = ApiServer(tmp_path, f"sqlite:///{tmp_path / 'lens.db'}",
                        {"LENS_BROKER_URL": redis.url, "LENS_BROKER_TIMEOUT_S": "0.3"})
        key = api.create_key("retry")
        folder = tmp_path / "world"
        write_scene(make_scene("indoor", n_train=2, n_test=1, width=8, height=6), folder, progress=False)
        with LensClient(api.base_url, key) as client:
            scene_id = client.upload_scene(folder).id
        yield redis, api, key, scene_id
    finally:
        if api is not None:
            api.stop()
        redis.stop()


def restart_redis(redis: RedisProcess, after_s: float) -> threading.Thread:
    def start() -> None:
        time.sleep(after_s)
        redis.process = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(redis.port), "--save",
                                          "", "--appendonly", "no"], stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL)

    thread = threading.Thread(target=start)
    thread.start()
    return thread


def test_503_is_retried_with_backoff_until_the_broker_is_back(own_broker, tmp_path):
    from lens_core.datasets.toyworld import make_scene, write_scene

    redis, api, key, scene_id = own_broker
    folder = tmp_path / "second-world"
    write_scene(make_scene("indoor", n_train=2, n_test=1, width=8, height=6), folder, progress=False)
    redis.stop()

    # A scene upload needs the broker (its validation is queued at once): two tries, both 503; the typed error
    # carries the API's body and its Retry-After.
    counting = CountingTransport()
    with LensClient(api.base_url, key, retry=RetryPolicy(attempts=2, backoff_s=0.05, max_delay_s=0.05, jitter=0),
                    transport=counting) as client, pytest.raises(ServiceUnavailable) as error:
        client.upload_scene(folder)
    assert counting.statuses == [503, 503]
    assert error.value.code == "broker_unavailable" and error.value.headers["retry-after"] == "5"

    # A job does not: it and its dispatch record commit together and the reconciler sends it later, so the answer
    # is 202 at once, the job queued and not yet dispatched.
    with LensClient(api.base_url, key, retry=RetryPolicy(attempts=1)) as client:
        job = client.create_job({"kind": "nerf_train", "scene_id": scene_id, "preset": "small"})
    assert job.state == "queued" and job.timings.dispatched_at is None

    # Now the broker comes back after 1.5 s. The client waits Retry-After (5 s) capped at max_delay_s = 1 s
    # between tries: 503 at 0 s, 503 at 1 s, 201 at 2 s.
    restarter = restart_redis(redis, after_s=1.5)
    counting = CountingTransport()
    policy = RetryPolicy(attempts=10, backoff_s=0.2, max_delay_s=1.0, jitter=0)
    started = time.monotonic()
    try:
        with LensClient(api.base_url, key, retry=policy, transport=counting) as client:
            scene = client.upload_scene(folder)
            listed = client.list_scenes()
    finally:
        restarter.join()
    # (A slow redis-server start may cost one more 503 on a loaded machine.)
    assert counting.statuses[-2:] == [201, 200] and counting.statuses[:2] == [503, 503]
    assert set(counting.statuses[:-2]) == {503} and time.monotonic() - started >= 1.5
    assert scene.validation.status == "pending"
    assert listed.total == 2 and scene.id in {item.id for item in listed.items}


def test_retry_policy_delays():
    policy = RetryPolicy(attempts=5, backoff_s=0.5, multiplier=2.0, max_delay_s=3.0, jitter=0)
    # 0.5 * 2 ** (k - 1): 0.5, 1, 2, then capped at 3.
    assert [policy.delay(k) for k in (1, 2, 3, 4)] == [0.5, 1.0, 2.0, 3.0]
    assert policy.delay(1, "2") == 2.0 and policy.delay(1, "60") == 3.0  # Retry-After, capped
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0 and parse_retry_after("soon") is None
    jittered = RetryPolicy(backoff_s=1.0, jitter=0.5).delay(1)
    assert 1.0 <= jittered <= 1.5
    with pytest.raises(ValueError, match="attempts"):
        RetryPolicy(attempts=0)
