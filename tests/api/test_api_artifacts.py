"""GET /v1/jobs/{id}/artifacts and the streaming download, over LocalStore and over moto's S3 server."""

from __future__ import annotations

import uuid

import httpx
import pytest
from farm_servers import AWS_TEST_ENV
from scene_archives import seven_scenes_files, zip_bytes

from services.api.routes.artifacts import UNSATISFIABLE, parse_range
from services.storage import LocalStore
from services.storage.keys import (
    checkpoint_key,
    dataset_manifest_key,
    job_manifest_key,
    metrics_key,
    plot_key,
    poses_key,
    view_key,
)
from services.storage.manifest import write_manifest
from services.storage.s3 import S3Store


def _job(api, shared_data) -> str:
    scene = api.client.post("/v1/scenes", files={"archive": ("k.zip", zip_bytes(seven_scenes_files(shared_data)))})
    job = api.client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene.json()["id"]})
    assert job.status_code == 202, job.text
    return job.json()["id"]


def _write_outputs(store, job_id: str) -> dict[str, bytes]:
    """What a finished pipeline leaves under jobs/{id}/, manifest last."""
    outputs = {
        checkpoint_key(job_id): b"safetensors bytes",
        checkpoint_key(job_id, "model.json"): b'{"preset": "small"}',
        poses_key(job_id): b'{"poses": []}',
        view_key(job_id, 0): b"\x89PNG view 0",
        view_key(job_id, 1): b"\x89PNG view 1",
        view_key(job_id, 2): b"\x89PNG view 2",
        dataset_manifest_key(job_id): b'{"frames": []}',
        metrics_key(job_id): b'{"median_translation_m": 0.1}',
        plot_key(job_id, "errors.png"): b"\x89PNG plot",
    }
    infos = [store.put_bytes(key, data) for key, data in outputs.items()]
    write_manifest(store, job_manifest_key(job_id), infos)
    return outputs


EXPECTED_KINDS = {
    "checkpoint/model.safetensors": "checkpoint",
    "checkpoint/model.json": "checkpoint",
    "poses.json": "poses",
    "views/000000.png": "view",
    "views/000001.png": "view",
    "views/000002.png": "view",
    "dataset.json": "dataset_manifest",
    "metrics.json": "metrics",
    "plots/errors.png": "plot",
    "manifest.json": "manifest",
}


def test_local_artifacts_list_and_stream(api, shared_data):
    job_id = _job(api, shared_data)
    store = LocalStore(api.server.workdir / "storage")
    outputs = _write_outputs(store, job_id)
    response = api.client.get(f"/v1/jobs/{job_id}/artifacts")
    assert response.status_code == 200
    listing = response.json()
    assert listing["job_id"] == job_id and listing["next_after"] is None
    assert {item["name"]: item["kind"] for item in listing["items"]} == EXPECTED_KINDS
    items = {item["key"]: item for item in listing["items"]}
    for key, data in outputs.items():
        assert items[key]["size"] == len(data)
        assert items[key]["url"] == f"{api.server.base_url}/v1/artifacts/{key}"
        assert items[key]["url_expires_at"] is None
        download = api.client.get(items[key]["url"])
        assert download.status_code == 200
        assert download.content == data
        assert download.headers["content-length"] == str(len(data))
    view = api.client.get(items[view_key(job_id, 1)]["url"])
    assert view.headers["content-type"] == "image/png"
    # The streaming endpoint needs the API key too.
    assert api.anonymous.get(items[view_key(job_id, 1)]["url"]).status_code == 401


def test_artifact_pages(sqlite_api, shared_data):
    job_id = _job(sqlite_api, shared_data)
    _write_outputs(LocalStore(sqlite_api.server.workdir / "storage"), job_id)
    names, after = [], None
    while True:
        params = {"limit": 4, **({"after": after} if after else {})}
        page = sqlite_api.client.get(f"/v1/jobs/{job_id}/artifacts", params=params).json()
        names += [item["name"] for item in page["items"]]
        after = page["next_after"]
        if after is None:
            break
    # 10 objects in pages of 4: 4 + 4 + 2, in key order, none twice.
    assert names == sorted(EXPECTED_KINDS)


def test_job_without_outputs_lists_nothing(sqlite_api, shared_data):
    job_id = _job(sqlite_api, shared_data)
    assert sqlite_api.client.get(f"/v1/jobs/{job_id}/artifacts").json()["items"] == []


@pytest.mark.parametrize(
    "path, status",
    [
        ("/v1/artifacts/jobs/%2e%2e/scenes/x/archive.zip", 422),
        ("/v1/artifacts/jobs/abc/..%2F..%2Fetc%2Fpasswd", 422),
        ("/v1/artifacts/jobs//x", 422),
        ("/v1/artifacts/scenes/abc/archive.zip", 404),
        ("/v1/artifacts/lens.db", 404),
        (f"/v1/artifacts/jobs/{uuid.uuid4()}/poses.json", 404),
    ],
)
def test_artifact_download_refuses_traversal_and_unknown_keys(sqlite_api, path, status):
    response = sqlite_api.client.get(path)
    assert response.status_code == status, response.text
    assert "root:" not in response.text


@pytest.mark.parametrize("params", [{"limit": 0}, {"after": "jobs/other/x"}, {"limit": 10001}])
def test_artifact_list_bad_query_is_422(sqlite_api, shared_data, params):
    job_id = _job(sqlite_api, shared_data)
    response = sqlite_api.client.get(f"/v1/jobs/{job_id}/artifacts", params=params)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == next(iter(params))


def test_s3_artifacts_have_presigned_urls(s3_api, shared_data, monkeypatch):
    for name, value in AWS_TEST_ENV.items():
        monkeypatch.setenv(name, value)
    job_id = _job(s3_api, shared_data)
    store = S3Store.from_url("s3://lens-farm/farm", endpoint_url=s3_api.server.env["LENS_S3_ENDPOINT_URL"])
    # The scene upload went to the bucket, under the store's prefix.
    assert any(info.key.startswith("scenes/") for info in store.list("scenes/"))
    outputs = _write_outputs(store, job_id)
    listing = s3_api.client.get(f"/v1/jobs/{job_id}/artifacts").json()
    assert {item["name"]: item["kind"] for item in listing["items"]} == EXPECTED_KINDS
    for item in listing["items"]:
        assert item["url"].startswith(s3_api.server.env["LENS_S3_ENDPOINT_URL"] + "/lens-farm/farm/jobs/")
        assert "X-Amz-Signature=" in item["url"]
        assert item["url_expires_at"] is not None
        # A presigned URL needs no API key and no AWS credentials.
        fetched = httpx.get(item["url"])
        assert fetched.status_code == 200
        if item["kind"] != "manifest":
            assert fetched.content == outputs[item["key"]]
    streamed = s3_api.client.get(f"/v1/artifacts/{view_key(job_id, 2)}")
    assert streamed.content == b"\x89PNG view 2"


@pytest.mark.parametrize(
    "header, size, expected",
    [
        ("bytes=0-3", 10, (0, 3)),
        ("bytes=4-", 10, (4, 9)),
        ("bytes=-3", 10, (7, 9)),  # the last 3 of 10 bytes: positions 7, 8, 9
        ("bytes=5-100", 10, (5, 9)),  # an end past the object is clamped to its last byte
        ("bytes=10-", 10, UNSATISFIABLE),  # starts at the end
        ("bytes=" + "9" * 4301 + "-", 10, UNSATISFIABLE),  # a 4,301-digit start is past any object
        ("bytes=0-" + "9" * 4301, 10, (0, 9)),  # a 4,301-digit end is clamped
        ("bytes=-" + "9" * 4301, 10, (0, 9)),  # a 4,301-digit suffix is the whole object
        ("bytes=" + "9" * 19 + "-" + "9" * 18, 10, None),  # end (10^18 - 1) before start (read as 10^18): ignored
        ("bytes=3-1", 10, None),
        ("items=0-3", 10, None),
    ],
)
def test_parse_range(header, size, expected):
    assert parse_range(header, size) == expected


def test_huge_range_is_416_not_500(sqlite_api, shared_data):
    job_id = _job(sqlite_api, shared_data)
    outputs = _write_outputs(LocalStore(sqlite_api.server.workdir / "storage"), job_id)
    key = metrics_key(job_id)
    response = sqlite_api.client.get(f"/v1/artifacts/{key}", headers={"Range": "bytes=" + "1" * 4301 + "-"})
    assert response.status_code == 416, response.text
    assert response.headers["content-range"] == f"bytes */{len(outputs[key])}"
    error = response.json()["error"]
    assert error["code"] == "range_not_satisfiable" and error["field"] == "range"
    assert len(error["message"]) < 200  # the header is quoted cut short, not 4,301 digits long
