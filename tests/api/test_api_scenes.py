"""POST/GET/DELETE /v1/scenes through a real uvicorn process: uploads, URI registration, limits, hostile archives."""

from __future__ import annotations

import io
import json
import warnings
import zipfile

import httpx
import numpy as np
import pytest
from scene_archives import (
    png_bytes,
    seven_scenes_files,
    tar_bytes,
    tar_with_link,
    zip_bytes,
    zip_with_symlink,
)

from services.contracts import JobState
from services.db import Database, Job, Scene, utcnow
from services.storage import LocalStore


def upload(client: httpx.Client, data: bytes, filename: str = "scene.zip", **fields) -> httpx.Response:
    return client.post("/v1/scenes", files={"archive": (filename, data, "application/octet-stream")}, data=fields)


def test_upload_real_seven_scenes_zip(api, shared_data):
    data = zip_bytes(seven_scenes_files(shared_data))
    response = upload(api.client, data, "kitchen.zip")
    assert response.status_code == 201, response.text
    scene = response.json()
    assert response.headers["location"] == f"/v1/scenes/{scene['id']}"
    assert scene["format"] == "7scenes"
    assert scene["root"] == "kitchen"
    assert scene["name"] == "kitchen"
    # 9 files listed in SEVEN_SCENES_FILES; zip_bytes writes no folder entries.
    assert scene["archive"] == {
        "key": f"scenes/{scene['id']}/archive.zip",
        "kind": "zip",
        "bytes": len(data),
        "members": 9,
    }
    assert scene["validation"]["status"] == "pending"
    assert scene["frames"] is None

    fetched = api.client.get(f"/v1/scenes/{scene['id']}")
    assert fetched.status_code == 200
    assert fetched.json() == scene
    listed = api.client.get("/v1/scenes", params={"limit": 200}).json()
    assert scene["id"] in [item["id"] for item in listed["items"]]


def test_upload_stores_archive_then_manifest(sqlite_api, shared_data):
    data = tar_bytes(seven_scenes_files(shared_data, folder=""), compression="gz")
    scene = upload(sqlite_api.client, data, "kitchen.tar.gz", name="red kitchen").json()
    assert (scene["format"], scene["root"], scene["name"]) == ("7scenes", "", "red kitchen")
    store = LocalStore(sqlite_api.server.workdir / "storage")
    assert store.get_bytes(f"scenes/{scene['id']}/archive.tar") == data
    manifest = json.loads(store.get_bytes(f"scenes/{scene['id']}/manifest.json"))
    assert [entry["key"] for entry in manifest["objects"]] == [f"scenes/{scene['id']}/archive.tar"]
    assert manifest["objects"][0]["size"] == len(data)
    assert manifest["metadata"]["format"] == "7scenes"
    assert manifest["metadata"]["archive_kind"] == "tar"


def test_validation_result_shows_on_the_scene(api, shared_data):
    scene = upload(api.client, zip_bytes(seven_scenes_files(shared_data))).json()
    job = api.client.get(f"/v1/jobs/{scene['validation']['job_id']}").json()
    assert (job["kind"], job["state"], job["scene_id"]) == ("validate_scene", "queued", scene["id"])
    # What the validation worker records (next issue), written straight into the job store.
    db = Database(api.server.database_url)
    with db.session() as session:
        row = session.get(Scene, scene["id"])
        row.validation_status, row.frames, row.validated_at = "valid", 3, utcnow()
        row.split_sizes = {"train": 2, "val": 0, "test": 1}
        row.bounds = {"min": [-0.5, -1.0, 0.25], "max": [0.5, 1.0, 2.0]}
        row.metric_scale = 1.0
    db.dispose()
    shown = api.client.get(f"/v1/scenes/{scene['id']}").json()
    assert shown["frames"] == 3
    assert shown["split_sizes"] == {"train": 2, "val": 0, "test": 1}
    assert shown["bounds"] == {"min": [-0.5, -1.0, 0.25], "max": [0.5, 1.0, 2.0]}
    assert shown["validation"]["status"] == "valid"
    valid = api.client.get("/v1/scenes", params={"validation": "valid", "limit": 200}).json()
    assert scene["id"] in [item["id"] for item in valid["items"]]
    assert all(item["validation"]["status"] == "valid" for item in valid["items"])


def test_register_scene_from_store_uri(sqlite_api, shared_data):
    store = LocalStore(sqlite_api.server.workdir / "storage")
    data = zip_bytes(seven_scenes_files(shared_data))
    store.put_bytes("uploads/kitchen.zip", data)
    response = sqlite_api.client.post("/v1/scenes", json={"uri": store.uri("uploads/kitchen.zip")})
    assert response.status_code == 201, response.text
    scene = response.json()
    assert (scene["format"], scene["name"]) == ("7scenes", "kitchen")
    assert scene["source_uri"] == store.uri("uploads/kitchen.zip")
    assert store.get_bytes(scene["archive"]["key"]) == data


@pytest.mark.parametrize(
    "body, field",
    [
        ({"uri": "file:///etc/passwd"}, "uri"),
        ({"uri": "s3://elsewhere/scene.zip"}, "uri"),
        ({"uri": "UPLOADS"}, "uri"),
        ({}, "uri"),
        ({"uri": "x", "extra": 1}, "extra"),
    ],
)
def test_register_uri_outside_store_or_bad_body_is_422(sqlite_api, body, field):
    response = sqlite_api.client.post("/v1/scenes", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field


def test_register_missing_object_is_422(sqlite_api):
    store = LocalStore(sqlite_api.server.workdir / "storage")
    response = sqlite_api.client.post("/v1/scenes", json={"uri": store.uri("uploads/none.zip")})
    assert response.status_code == 422
    assert "no object" in response.json()["error"]["message"]


def test_register_uri_over_upload_limit_is_413(sqlite_api):
    store = LocalStore(sqlite_api.server.workdir / "storage")
    store.put_bytes("uploads/huge.zip", b"\0" * (2 * 1024**2 + 1))  # LENS_MAX_UPLOAD_BYTES is 2 MiB in tests
    response = sqlite_api.client.post("/v1/scenes", json={"uri": store.uri("uploads/huge.zip")})
    assert response.status_code == 413


SCENE_MARKER = {"scene/transforms.json": b"{}"}


def _zip_with_duplicate(name: str) -> bytes:
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate name it is asked to write
        with zipfile.ZipFile(buffer, "w") as archive:
            archive.writestr("scene/transforms.json", b"{}")
            archive.writestr(name, b"x")
            archive.writestr(name, b"y")
    return buffer.getvalue()


def _stored_npz_of_zeros() -> bytes:
    # np.savez_compressed deflates 1024 * 1024 * 3 float32 zeros (12 MiB) to about 12 KiB; the archive stores
    # the .npz as it is, so only its inner member shows the ratio (about 1000, over 200).
    npz = io.BytesIO()
    np.savez_compressed(npz, images=np.zeros((1024, 1024, 3), np.float32))
    return zip_bytes({"data/tiny_nerf_data.npz": npz.getvalue()}, compression=zipfile.ZIP_STORED)


@pytest.mark.parametrize(
    "data, code, member",
    [
        (zip_bytes({**SCENE_MARKER, "../evil.txt": b"x"}), "unsafe_archive", "../evil.txt"),
        (zip_bytes({**SCENE_MARKER, "/etc/evil": b"x"}), "unsafe_archive", "/etc/evil"),
        (zip_bytes({**SCENE_MARKER, "scene/../../evil": b"x"}), "unsafe_archive", "scene/../../evil"),
        (tar_bytes({**SCENE_MARKER, "../evil.txt": b"x"}), "unsafe_archive", "../evil.txt"),
        (tar_bytes({**SCENE_MARKER, "/abs/evil.txt": b"x"}), "unsafe_archive", "/abs/evil.txt"),
        (tar_with_link("scene/link", "/etc/passwd"), "unsafe_archive", "scene/link"),
        (tar_with_link("scene/hard", "scene/transforms.json", hard=True), "unsafe_archive", "scene/hard"),
        (zip_with_symlink("scene/link", "/etc/passwd"), "unsafe_archive", "scene/link"),
        (zip_bytes({"notes/readme.txt": b"no scene here"}), "unknown_scene_format", None),
        (b"just some bytes, not an archive", "not_an_archive", None),
        (_zip_with_duplicate("scene/notes.txt"), "unsafe_archive", "scene/notes.txt"),
        (zip_bytes({**SCENE_MARKER, "scene/a": b"x", "scene/a/b": b"y"}), "unsafe_archive", "scene/a/b"),
    ],
    ids=[
        "zip-dotdot",
        "zip-absolute",
        "zip-inner-dotdot",
        "tar-dotdot",
        "tar-absolute",
        "tar-symlink",
        "tar-hardlink",
        "zip-symlink",
        "no-scene",
        "not-archive",
        "duplicate-member",
        "file-and-folder",
    ],
)
def test_refused_archives_are_422(sqlite_api, data, code, member):
    before = sqlite_api.client.get("/v1/scenes").json()["total"]
    response = upload(sqlite_api.client, data)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert (error["code"], error["field"]) == (code, "archive")
    if member:
        assert error["message"].startswith(f"{member}:")
    assert sqlite_api.client.get("/v1/scenes").json()["total"] == before


@pytest.mark.parametrize(
    "data, code",
    [
        # 9 MiB of zeros: over the 8 MiB uncompressed limit while the zip itself is about 9 KiB.
        (zip_bytes({**SCENE_MARKER, "scene/zeros.bin": b"\0" * (9 * 1024**2)}), "archive_too_large"),
        # 2 MiB of zeros deflate about 1000:1, over the 200:1 ratio limit.
        (zip_bytes({**SCENE_MARKER, "scene/zeros.bin": b"\0" * (2 * 1024**2)}), "archive_too_large"),
        # 51 members against a limit of 50.
        (zip_bytes({**SCENE_MARKER, **{f"scene/f{i}.txt": b"x" for i in range(50)}}), "archive_too_large"),
        # 1000 x 1000 = 1,000,000 pixels against LENS_MAX_IMAGE_PIXELS = 400,000 (a few KiB as PNG).
        (zip_bytes({**SCENE_MARKER, "scene/images/big.png": png_bytes(1000, 1000)}), "image_too_large"),
        (tar_bytes({**SCENE_MARKER, "scene/images/big.png": png_bytes(1000, 1000)}), "image_too_large"),
        (_stored_npz_of_zeros(), "archive_too_large"),
    ],
    ids=["total-size", "ratio", "members", "zip-image-pixels", "tar-image-pixels", "npz-inner-ratio"],
)
def test_decompression_bombs_are_413(sqlite_api, data, code):
    response = upload(sqlite_api.client, data)
    assert response.status_code == 413, response.text
    assert (response.json()["error"]["code"], response.json()["error"]["field"]) == (code, "archive")


def test_upload_over_body_limit_is_413(sqlite_api):
    too_big = b"\0" * (2 * 1024**2 + 1)  # one byte over LENS_MAX_UPLOAD_BYTES once wrapped in multipart
    response = upload(sqlite_api.client, too_big)
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "content_too_large"


def test_streamed_upload_without_length_over_limit_is_413(sqlite_api):
    boundary = "lensboundary"
    head = (f'--{boundary}\r\nContent-Disposition: form-data; name="archive"; filename="a.zip"\r\n\r\n').encode()

    def body():
        yield head
        for _ in range(40):  # 40 x 64 KiB = 2.5 MiB, chunked, so no Content-Length to refuse early
            yield b"\0" * 65536
        yield f"\r\n--{boundary}--\r\n".encode()

    response = sqlite_api.client.post(
        "/v1/scenes", content=body(), headers={"Content-Type": f"multipart/form-data; boundary={boundary}"}
    )
    assert response.status_code == 413
    assert "content-length" not in {k.lower() for k in response.request.headers}


def test_upload_without_archive_field_is_422(sqlite_api):
    response = sqlite_api.client.post("/v1/scenes", files={"other": ("a.zip", b"x")})
    assert response.status_code == 422
    assert response.json()["error"]["field"] == "archive"


def test_upload_other_media_type_is_415(sqlite_api):
    response = sqlite_api.client.post("/v1/scenes", content=b"x", headers={"Content-Type": "text/plain"})
    assert response.status_code == 415


def test_get_unknown_scene_is_404(api):
    response = api.client.get("/v1/scenes/00000000-0000-0000-0000-000000000000")
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "not_found"


@pytest.mark.parametrize("params", [{"limit": 0}, {"limit": 201}, {"offset": -1}, {"validation": "maybe"}])
def test_list_scenes_bad_query_is_422(sqlite_api, params):
    response = sqlite_api.client.get("/v1/scenes", params=params)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == next(iter(params))


def test_list_scenes_paginates(sqlite_api, shared_data):
    data = zip_bytes(seven_scenes_files(shared_data))
    for _ in range(3):
        assert upload(sqlite_api.client, data).status_code == 201
    total = sqlite_api.client.get("/v1/scenes").json()["total"]
    first = sqlite_api.client.get("/v1/scenes", params={"limit": 2, "offset": 0}).json()
    second = sqlite_api.client.get("/v1/scenes", params={"limit": 2, "offset": 2}).json()
    assert len(first["items"]) == 2 and first["total"] == total
    assert len(second["items"]) == min(2, total - 2)
    assert not {i["id"] for i in first["items"]} & {i["id"] for i in second["items"]}


def test_delete_scene(api, shared_data):
    scene = upload(api.client, zip_bytes(seven_scenes_files(shared_data))).json()
    assert api.client.delete(f"/v1/scenes/{scene['id']}").status_code == 204
    assert api.client.get(f"/v1/scenes/{scene['id']}").status_code == 404
    assert api.client.delete(f"/v1/scenes/{scene['id']}").status_code == 404
    # The pending validation job is cancelled with the scene.
    validation = api.client.get(f"/v1/jobs/{scene['validation']['job_id']}").json()
    assert validation["state"] == "cancelled"


def test_delete_scene_in_use_is_409_until_the_job_ends(api, shared_data):
    scene = upload(api.client, zip_bytes(seven_scenes_files(shared_data))).json()
    job = api.client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene["id"]}).json()
    response = api.client.delete(f"/v1/scenes/{scene['id']}")
    assert response.status_code == 409
    assert job["id"] in response.json()["error"]["message"]
    db = Database(api.server.database_url)
    with db.session() as session:
        session.get(Job, job["id"]).state = JobState.succeeded.value
    db.dispose()
    assert api.client.delete(f"/v1/scenes/{scene['id']}").status_code == 204
    assert api.client.get(f"/v1/jobs/{job['id']}").json()["scene_id"] is None


def test_truncated_tar_is_422(sqlite_api, shared_data):
    data = tar_bytes(seven_scenes_files(shared_data), compression="gz")
    response = upload(sqlite_api.client, data[: len(data) // 2])
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "not_an_archive"


def test_cancelling_a_validation_ends_the_scene_invalid(api, shared_data):
    # A scene whose validation will never run is not left pending (jobs on it would wait for ever): it ends
    # invalid, and a job on it is refused with 409.
    scene = upload(api.client, zip_bytes(seven_scenes_files(shared_data))).json()
    job_id = scene["validation"]["job_id"]
    assert api.client.post(f"/v1/jobs/{job_id}/cancel").status_code == 200
    shown = api.client.get(f"/v1/scenes/{scene['id']}").json()["validation"]
    assert (shown["status"], shown["error"]) == ("invalid", f"its validation job {job_id} was cancelled; upload the "
                                                            "scene again")
    refused = api.client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": scene["id"]})
    assert (refused.status_code, refused.json()["error"]["code"]) == (409, "scene_invalid")
