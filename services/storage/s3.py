"""`S3Store`: objects in an S3 bucket under a prefix, through boto3.

Works with AWS and with S3-compatible servers (MinIO, Ceph, moto): `endpoint_url`, path-style addressing, and
checksums only where the operation requires them (newer boto3 adds CRC checksums by default, which many
S3-compatible servers reject). Credentials come from boto3's usual chain (`AWS_ACCESS_KEY_ID`, ...).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from typing import BinaryIO
from urllib.parse import urlparse

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

from services.storage.base import (
    COPY_CHUNK_BYTES,
    HashingReader,
    ObjectInfo,
    ObjectNotFound,
    StorageError,
    validate_key,
    validate_prefix,
)

_MISSING_CODES = {"404", "NoSuchKey", "NotFound"}
_DELETE_BATCH = 1000
_TRANSFER = TransferConfig(multipart_threshold=64 * 1024**2, multipart_chunksize=64 * 1024**2)


def s3_client_config() -> Config:
    """The botocore config the farm uses for every S3-compatible server."""
    return Config(
        s3={"addressing_style": "path"},
        signature_version="s3v4",
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
        retries={"max_attempts": 3, "mode": "standard"},
        connect_timeout=5,
        read_timeout=60,
    )


class S3Store:
    """Keys live at `s3://bucket/prefix/key`."""

    def __init__(
        self, bucket: str, prefix: str = "", endpoint_url: str | None = None, region: str = "us-east-1"
    ) -> None:
        if not bucket:
            raise ValueError("S3 store: empty bucket name")
        self.bucket = bucket
        self.prefix = validate_prefix(prefix.strip("/") + "/" if prefix.strip("/") else "")
        self.url = f"s3://{bucket}/{self.prefix}"
        self.client = boto3.session.Session().client(
            "s3", endpoint_url=endpoint_url, region_name=region, config=s3_client_config()
        )

    @classmethod
    def from_url(cls, url: str, endpoint_url: str | None = None, region: str = "us-east-1") -> S3Store:
        """A store for `s3://bucket/prefix`."""
        parsed = urlparse(url)
        if parsed.scheme != "s3" or not parsed.netloc:
            raise ValueError(f"{url!r}: expected s3://bucket/prefix")
        return cls(parsed.netloc, parsed.path, endpoint_url=endpoint_url, region=region)

    def _full(self, key: str) -> str:
        return self.prefix + validate_key(key)

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> ObjectInfo:
        extra = {"ContentType": content_type} if content_type else {}
        with _errors(key):
            self.client.put_object(Bucket=self.bucket, Key=self._full(key), Body=data, **extra)
        return ObjectInfo(key, len(data), None, hashlib.sha256(data).hexdigest())

    def put_file(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> ObjectInfo:
        reader = HashingReader(fileobj)
        extra = {"ContentType": content_type} if content_type else {}
        with _errors(key):
            self.client.upload_fileobj(reader, self.bucket, self._full(key), ExtraArgs=extra, Config=_TRANSFER)
        return ObjectInfo(key, reader.size, None, reader.hexdigest)

    def get_bytes(self, key: str) -> bytes:
        with _errors(key):
            return self.client.get_object(Bucket=self.bucket, Key=self._full(key))["Body"].read()

    def iter_chunks(self, key: str, chunk_bytes: int = COPY_CHUNK_BYTES) -> Iterator[bytes]:
        with _errors(key):
            body = self.client.get_object(Bucket=self.bucket, Key=self._full(key))["Body"]
        return _body_chunks(body, chunk_bytes)

    def stat(self, key: str) -> ObjectInfo:
        with _errors(key):
            head = self.client.head_object(Bucket=self.bucket, Key=self._full(key))
        return ObjectInfo(key, int(head["ContentLength"]), head.get("LastModified"))

    def exists(self, key: str) -> bool:
        try:
            self.stat(key)
        except ObjectNotFound:
            return False
        return True

    def list(self, prefix: str, start_after: str | None = None, limit: int | None = None) -> list[ObjectInfo]:
        validate_prefix(prefix)
        params = {"Bucket": self.bucket, "Prefix": self.prefix + prefix}
        if start_after is not None:
            params["StartAfter"] = self.prefix + start_after
        found: list[ObjectInfo] = []
        with _errors(prefix):
            for page in self.client.get_paginator("list_objects_v2").paginate(**params):
                for item in page.get("Contents", []):
                    found.append(ObjectInfo(item["Key"][len(self.prefix) :], int(item["Size"]), item["LastModified"]))
                    if limit is not None and len(found) >= limit:
                        return found
        return found

    def delete(self, key: str) -> None:
        with _errors(key):
            self.client.delete_object(Bucket=self.bucket, Key=self._full(key))

    def delete_prefix(self, prefix: str) -> int:
        keys = [info.key for info in self.list(prefix)]
        for start in range(0, len(keys), _DELETE_BATCH):
            batch = [{"Key": self._full(key)} for key in keys[start : start + _DELETE_BATCH]]
            with _errors(prefix):
                self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
        return len(keys)

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        with _errors(key):
            return self.client.generate_presigned_url(
                "get_object", Params={"Bucket": self.bucket, "Key": self._full(key)}, ExpiresIn=expires_s
            )

    def uri(self, key: str) -> str:
        return f"s3://{self.bucket}/{self._full(key)}"

    def key_from_uri(self, uri: str) -> str | None:
        parsed = urlparse(uri)
        full = parsed.path.lstrip("/")
        if parsed.scheme != "s3" or parsed.netloc != self.bucket or not full.startswith(self.prefix):
            return None
        try:
            return validate_key(full[len(self.prefix) :])
        except ValueError:
            return None

    def check(self) -> None:
        with _errors(""):
            self.client.head_bucket(Bucket=self.bucket)


class _errors:
    """Turns boto3 errors into ObjectNotFound / StorageError naming the key."""

    def __init__(self, key: str) -> None:
        self.key = key

    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type, exc, tb) -> None:
        if isinstance(exc, ClientError):
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if code in _MISSING_CODES:
                raise ObjectNotFound(self.key) from exc
            raise StorageError(f"{self.key or 'bucket'}: S3 error {code}: {exc}") from exc
        if isinstance(exc, BotoCoreError):
            raise StorageError(f"{self.key or 'bucket'}: S3 unreachable: {exc}") from exc


def _body_chunks(body, chunk_bytes: int) -> Iterator[bytes]:
    try:
        yield from body.iter_chunks(chunk_bytes)
    finally:
        body.close()
