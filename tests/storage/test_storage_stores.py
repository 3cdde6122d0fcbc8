"""LocalStore and S3Store (moto's server over HTTP) behave the same through the ObjectStore interface."""

from __future__ import annotations

import hashlib
import io
import json

import httpx
import pytest

from services.storage import InvalidKey, LocalStore, ObjectNotFound, StorageError, open_store
from services.storage.manifest import read_manifest, write_manifest
from services.storage.s3 import S3Retry, S3Store


def test_put_get_stat(store):
    info = store.put_bytes("jobs/a/poses.json", b'{"poses": []}')
    assert (info.key, info.size, info.sha256) == ("jobs/a/poses.json", 13, hashlib.sha256(b'{"poses": []}').hexdigest())
    assert store.get_bytes("jobs/a/poses.json") == b'{"poses": []}'
    assert store.stat("jobs/a/poses.json").size == 13
    assert store.exists("jobs/a/poses.json")
    assert not store.exists("jobs/a/other.json")
    store.put_bytes("jobs/a/poses.json", b"{}")  # replacing
    assert store.get_bytes("jobs/a/poses.json") == b"{}"


def test_put_file_streams_and_hashes(store):
    data = bytes(range(256)) * 20_000  # 5.12 MB, several copy chunks
    source = io.BytesIO(b"skipped" + data)
    source.seek(7)
    info = store.put_file("scenes/s/archive.zip", source)
    assert info.size == len(data)
    assert info.sha256 == hashlib.sha256(data).hexdigest()
    assert b"".join(store.iter_chunks("scenes/s/archive.zip", 1 << 20)) == data


def test_missing_objects(store):
    with pytest.raises(ObjectNotFound):
        store.get_bytes("jobs/none/x")
    with pytest.raises(ObjectNotFound):
        store.stat("jobs/none/x")
    with pytest.raises(ObjectNotFound):
        store.iter_chunks("jobs/none/x")
    store.delete("jobs/none/x")  # no error


def test_list_is_sorted_prefixed_and_pages(store):
    keys = [f"jobs/j/views/{i:06d}.png" for i in (3, 0, 2, 1)] + ["jobs/j/poses.json", "jobs/jx/poses.json"]
    for key in keys:
        store.put_bytes(key, key.encode())
    assert [i.key for i in store.list("jobs/j/")] == [
        "jobs/j/poses.json",
        "jobs/j/views/000000.png",
        "jobs/j/views/000001.png",
        "jobs/j/views/000002.png",
        "jobs/j/views/000003.png",
    ]
    # A string prefix, as in S3: "jobs/j" also matches "jobs/jx/...".
    assert len(store.list("jobs/j")) == 6
    page = store.list("jobs/j/views/", start_after="jobs/j/views/000001.png", limit=1)
    assert [i.key for i in page] == ["jobs/j/views/000002.png"]
    assert all(info.size == len(info.key) for info in store.list("jobs/"))
    assert store.list("nothing/") == []


def test_delete_prefix(store):
    for i in range(3):
        store.put_bytes(f"scenes/a/{i}", b"x")
    store.put_bytes("scenes/b/0", b"y")
    assert store.delete_prefix("scenes/a/") == 3
    assert [i.key for i in store.list("scenes/")] == ["scenes/b/0"]


@pytest.mark.parametrize("key", ["", "/abs", "a/../b", "..", "a//b", "a/./b", ".hidden", "a/b/", "a\\b", "a b"])
def test_invalid_keys_are_refused(store, key):
    with pytest.raises(InvalidKey):
        store.put_bytes(key, b"x")


def test_uri_round_trip(store):
    store.put_bytes("uploads/scene.zip", b"zip")
    uri = store.uri("uploads/scene.zip")
    assert store.key_from_uri(uri) == "uploads/scene.zip"
    assert store.key_from_uri("s3://other-bucket/farm/uploads/scene.zip") is None
    assert store.key_from_uri("file:///etc/passwd") is None
    assert store.key_from_uri("https://example.com/x") is None


def test_manifest_is_written_last_and_lists_only_stored_objects(store):
    infos = [store.put_bytes(f"jobs/m/views/{i:06d}.png", bytes([i]) * (i + 1)) for i in range(3)]
    info = write_manifest(store, "jobs/m/manifest.json", infos, {"job_id": "m"})
    manifest = read_manifest(store, info.key)
    assert manifest["metadata"] == {"job_id": "m"}
    # Sizes 1, 2, 3 bytes, in the order written.
    assert [(o["key"], o["size"]) for o in manifest["objects"]] == [
        ("jobs/m/views/000000.png", 1),
        ("jobs/m/views/000001.png", 2),
        ("jobs/m/views/000002.png", 3),
    ]
    assert manifest["objects"][2]["sha256"] == hashlib.sha256(b"\x02\x02\x02").hexdigest()
    store.delete("jobs/m/views/000001.png")
    with pytest.raises(ValueError, match="not stored"):
        write_manifest(store, "jobs/m/manifest.json", infos)


def test_check(store):
    store.check()


def test_s3_check_fails_for_a_missing_bucket(moto, aws_env):
    with pytest.raises(StorageError):
        S3Store("no-such-bucket", endpoint_url=moto.endpoint_url).check()


def test_s3_unreachable_endpoint_is_a_storage_error(aws_env):
    store = S3Store("bucket", endpoint_url="http://127.0.0.1:9", retry=S3Retry(max_elapsed_s=0.5))
    with pytest.raises(StorageError):
        store.get_bytes("jobs/a/b")


def test_s3_presigned_url_downloads_without_credentials(moto, aws_env):
    moto.create_bucket("presign")
    store = S3Store("presign", "p", endpoint_url=moto.endpoint_url)
    store.put_bytes("jobs/a/metrics.json", json.dumps({"median_rotation_deg": 1.5}).encode())
    url = store.presigned_url("jobs/a/metrics.json", 60)
    assert url.startswith(f"{moto.endpoint_url}/presign/p/jobs/a/metrics.json?")  # path-style addressing
    assert httpx.get(url).json() == {"median_rotation_deg": 1.5}


def test_s3_keys_stay_under_the_prefix(moto, aws_env):
    moto.create_bucket("prefixed")
    inner = S3Store("prefixed", "farm-a", endpoint_url=moto.endpoint_url)
    outer = S3Store("prefixed", "", endpoint_url=moto.endpoint_url)
    inner.put_bytes("jobs/x/poses.json", b"[]")
    assert [i.key for i in outer.list("")] == ["farm-a/jobs/x/poses.json"]
    assert [i.key for i in inner.list("")] == ["jobs/x/poses.json"]


def test_local_store_refuses_symlinks_out_of_its_folder(tmp_path):
    store = LocalStore(tmp_path / "store")
    (tmp_path / "secret.txt").write_text("secret")
    (tmp_path / "store" / "jobs").mkdir()
    (tmp_path / "store" / "jobs" / "evil").symlink_to(tmp_path / "secret.txt")
    with pytest.raises(InvalidKey, match="outside"):
        store.get_bytes("jobs/evil")


def test_local_store_writes_atomically(tmp_path):
    store = LocalStore(tmp_path / "store")

    class Broken(io.BytesIO):
        def read(self, size=-1):
            raise OSError("disk went away")

    with pytest.raises(OSError):
        store.put_file("jobs/a/poses.json", Broken())
    assert not store.exists("jobs/a/poses.json")
    assert list((tmp_path / "store" / "jobs" / "a").iterdir()) == []  # no temp file left behind


def test_open_store_by_url(tmp_path, moto, aws_env):
    assert isinstance(open_store((tmp_path / "s").as_uri()), LocalStore)
    s3 = open_store("s3://bucket/some/prefix", endpoint_url=moto.endpoint_url)
    assert isinstance(s3, S3Store) and s3.prefix == "some/prefix/"
    with pytest.raises(ValueError):
        open_store("ftp://x/y")


def test_s3_requests_carry_no_default_checksums(moto, aws_env):
    # boto3 >= 1.36 adds CRC checksum headers to every upload unless told "when_required"; many S3-compatible
    # servers (older MinIO, Ceph RGW) reject them. Capture what is actually sent.
    moto.create_bucket("checksums")
    store = S3Store("checksums", endpoint_url=moto.endpoint_url)
    sent: list[dict[str, str]] = []
    store.client.meta.events.register("before-send.s3.*", lambda request, **_: sent.append(dict(request.headers)))
    store.put_bytes("jobs/a/poses.json", b"[]")
    store.put_file("jobs/a/views/000000.png", io.BytesIO(b"png"))
    assert store.get_bytes("jobs/a/poses.json") == b"[]"
    assert len(sent) == 3
    for headers in sent:
        names = {name.lower() for name in headers}
        assert not any(name.startswith("x-amz-checksum-") for name in names), names
        assert "x-amz-sdk-checksum-algorithm" not in names
        assert "x-amz-trailer" not in names
