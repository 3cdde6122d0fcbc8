"""Resumable downloads: HTTP Range on the API's artifact route (real uvicorn), the client resuming `.part` files
from it and from presigned URLs of moto's S3 server, and the API key never leaving the API's origin."""

from __future__ import annotations

import json
import os

import httpx
import pytest

from lens_client import LensClient, RetryPolicy
from lens_client.client import _BearerAuth
from lens_client.download import PartialFile

pytestmark = pytest.mark.slow

MIB = 1024 * 1024


@pytest.fixture(scope="module")
def checkpoint(farm, pipeline_job) -> tuple[str, bytes]:
    """The pipeline's NeRF-W weights (several MiB: more than one 1 MiB chunk of the store), read from disk."""
    key = f"jobs/{pipeline_job.id}/checkpoint/model.safetensors"
    data = (farm.storage / key).read_bytes()
    assert len(data) > 2 * MIB
    return key, data


def get(farm, key: str, **headers) -> httpx.Response:
    return httpx.get(f"{farm.url}/v1/artifacts/{key}", headers={"Authorization": f"Bearer {farm.key}", **headers})


def test_range_requests_on_the_artifact_route(farm, checkpoint):
    key, data = checkpoint
    size = len(data)
    full = get(farm, key)
    assert full.status_code == 200 and full.content == data and full.headers["accept-ranges"] == "bytes"
    etag = full.headers["etag"]

    # Bytes 10..19 inclusive: 10 bytes.
    part = get(farm, key, Range="bytes=10-19")
    assert part.status_code == 206 and part.content == data[10:20]
    assert part.headers["content-range"] == f"bytes 10-19/{size}" and part.headers["content-length"] == "10"
    # Across the store's 1 MiB chunk boundary: bytes MIB-6 .. MIB+5 are 12 bytes.
    across = get(farm, key, Range=f"bytes={MIB - 6}-{MIB + 5}")
    assert across.status_code == 206 and across.content == data[MIB - 6:MIB + 6]
    # The last 7 bytes, and everything from 5 before the end (an end past the object is clipped).
    assert get(farm, key, Range="bytes=-7").content == data[-7:]
    tail = get(farm, key, Range=f"bytes={size - 5}-{size + 100}")
    assert tail.content == data[-5:] and tail.headers["content-range"] == f"bytes {size - 5}-{size - 1}/{size}"
    # A start at the end is unsatisfiable: 416 with the size, as a typed error naming the header.
    beyond = get(farm, key, Range=f"bytes={size}-")
    assert beyond.status_code == 416 and beyond.headers["content-range"] == f"bytes */{size}"
    assert beyond.json()["error"] == {"code": "range_not_satisfiable", "field": "range",
                                      "message": f"range 'bytes={size}-': the artifact has {size} bytes"}
    # Invalid (end before start), several ranges, or another unit: ignored, the whole object (RFC 9110).
    for ignored in ("bytes=5-2", "bytes=0-1,5-6", "items=0-3", "bytes=x-"):
        response = get(farm, key, Range=ignored)
        assert (response.status_code, len(response.content)) == (200, size), ignored
    # If-Range: the range while the ETag matches, the whole object once it does not.
    assert get(farm, key, Range="bytes=0-3", **{"If-Range": etag}).status_code == 206
    stale = get(farm, key, Range="bytes=0-3", **{"If-Range": '"0-0"'})
    assert stale.status_code == 200 and stale.content == data


def test_download_streams_to_a_part_file_and_renames_it(farm, checkpoint, tmp_path):
    key, data = checkpoint
    dest = tmp_path / "model.safetensors"
    seen = []
    with farm.client() as client:
        artifact = next(a for a in client.iter_artifacts(key.split("/")[1]) if a.key == key)
        assert client.download(artifact, dest, on_progress=lambda done, total: seen.append((done, total))) == dest
    assert dest.read_bytes() == data and not PartialFile(dest).path.exists()
    assert seen[-1] == (len(data), len(data)) and [done for done, _ in seen] == sorted(done for done, _ in seen)


def test_download_resumes_where_the_partial_ends(farm, checkpoint, tmp_path):
    key, data = checkpoint
    etag = get(farm, key, Range="bytes=0-0").headers["etag"]
    dest = tmp_path / "resumed.safetensors"
    partial = PartialFile(dest)
    partial.start(etag)
    # The client trusts its partial and asks only for the rest: a marker prefix survives, which shows that
    # bytes 0..999 were not fetched again.
    partial.path.write_bytes(b"X" * 1000)
    progress = []
    with farm.client() as client:
        client.download(key, dest, on_progress=lambda done, total: progress.append(done))
    assert dest.read_bytes() == b"X" * 1000 + data[1000:]
    assert min(progress) > 1000 and progress[-1] == len(data)

    # A partial from an object that has changed since (its ETag no longer matches): started again, all of it.
    partial.start('"0-0"')
    partial.path.write_bytes(b"Y" * 1000)
    with farm.client() as client:
        client.download(key, dest)
    assert dest.read_bytes() == data

    # A partial longer than the object: the server says 416, the client starts again.
    partial.start(etag)
    partial.path.write_bytes(data + b"extra")
    with farm.client() as client:
        client.download(key, dest)
    assert dest.read_bytes() == data and not partial.state_path.exists()

    # --no-resume: the partial is dropped first.
    partial.start(etag)
    partial.path.write_bytes(b"Z" * 10)
    with farm.client() as client:
        client.download(key, dest, resume=False)
    assert dest.read_bytes() == data


def test_the_api_key_goes_to_the_api_origin_only():
    auth = _BearerAuth("lens_secret", httpx.URL("http://127.0.0.1:8000/"))
    to_api = next(auth.auth_flow(httpx.Request("GET", "http://127.0.0.1:8000/v1/jobs")))
    to_store = next(auth.auth_flow(httpx.Request("GET", "http://127.0.0.1:9000/bucket/key?X-Amz-Signature=s")))
    elsewhere = next(auth.auth_flow(httpx.Request("GET", "https://127.0.0.1:8000/v1/jobs")))
    assert to_api.headers["authorization"] == "Bearer lens_secret"
    assert "authorization" not in to_store.headers and "authorization" not in elsewhere.headers


@pytest.fixture(scope="module")
def s3_farm(tmp_path_factory):
    """The API over moto's S3 server, with one succeeded job holding one 2.5 MiB artifact."""
    from farm_servers import ApiServer, MotoServer

    from services.db import Database, Job
    from services.storage import open_store

    work = tmp_path_factory.mktemp("s3-download")
    moto = MotoServer(work)
    try:
        moto.create_bucket("lens-farm")
        api = ApiServer(work, f"sqlite:///{work / 'lens.db'}",
                        {"LENS_STORAGE_URL": "s3://lens-farm/farm", "LENS_S3_ENDPOINT_URL": moto.endpoint_url})
    except BaseException:
        moto.stop()
        raise
    try:
        db = Database(api.database_url)
        with db.session() as session:
            job = Job(kind="render", state="succeeded", request={}, request_hash="", owner="s3")  # the key's owner
            session.add(job)
            session.flush()
            job_id = job.id
        db.dispose()
        os.environ.update({k: v for k, v in api.env.items() if k.startswith("AWS_")})
        data = os.urandom(2 * MIB + MIB // 2)
        open_store("s3://lens-farm/farm", moto.endpoint_url).put_bytes(f"jobs/{job_id}/views/000000.png", data)
        yield api, api.create_key("s3"), job_id, data
    finally:
        api.stop()
        api.clear_broker()
        moto.stop()


def test_download_resumes_from_a_presigned_s3_url(s3_farm, tmp_path):
    api, key, job_id, data = s3_farm
    with LensClient(api.base_url, key, retry=RetryPolicy(attempts=3, backoff_s=0.1)) as client:
        (artifact,) = client.list_artifacts(job_id).items
        assert artifact.presigned and artifact.url.startswith(api.env["LENS_S3_ENDPOINT_URL"])
        head = httpx.get(artifact.url, headers={"Range": "bytes=0-0"})  # straight from S3, no API key
        assert head.status_code == 206
        dest = tmp_path / "view.png"
        partial = PartialFile(dest)
        partial.start(head.headers["etag"])
        partial.path.write_bytes(b"M" * MIB)  # marker prefix: only the rest comes from S3
        client.download(artifact, dest)
        assert dest.read_bytes() == b"M" * MIB + data[MIB:]
        client.download(artifact, dest, resume=False)
    assert dest.read_bytes() == data
    listing = json.loads(httpx.get(f"{api.base_url}/v1/jobs/{job_id}/artifacts",
                                   headers={"Authorization": f"Bearer {key}"}).text)
    assert listing["items"][0]["url_expires_at"] is not None
    # The dashboard may show presigned images from the store's origin, and from nowhere else.
    policy = httpx.get(f"{api.base_url}/").headers["content-security-policy"]
    assert f"img-src 'self' blob: data: {api.env['LENS_S3_ENDPOINT_URL']};" in policy
