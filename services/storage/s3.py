"""`S3Store`: objects in an S3 bucket under a prefix, through boto3.

Works with AWS and with S3-compatible servers (MinIO, Ceph, moto): `endpoint_url`, path-style addressing, and
checksums only where the operation requires them (newer boto3 adds CRC checksums by default, which many
S3-compatible servers reject). Credentials come from boto3's usual chain (`AWS_ACCESS_KEY_ID`, ...).

Every operation is retried with exponential backoff (`S3Retry`) while the endpoint cannot be reached or answers
with a transient error (5xx, throttling): a storage outage of a few seconds costs time, not a failed task. Writes
are safe to retry: keys are deterministic and a retried PUT stores the same bytes under the same key.
"""

from __future__ import annotations

import hashlib
import logging
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import BinaryIO, TypeVar
from urllib.parse import urlparse

import boto3
from boto3.exceptions import S3UploadFailedError
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError, HTTPClientError
from botocore.exceptions import ConnectionError as BotoConnectionError

from services.storage.base import (
    COPY_CHUNK_BYTES,
    HashingReader,
    ObjectInfo,
    ObjectNotFound,
    StorageError,
    validate_key,
    validate_prefix,
)

log = logging.getLogger("lens.storage")
Result = TypeVar("Result")

_MISSING_CODES = {"404", "NoSuchKey", "NotFound"}
_TRANSIENT_CODES = {"500", "502", "503", "504", "InternalError", "ServiceUnavailable", "SlowDown", "RequestTimeout",
                    "Throttling", "ThrottlingException", "RequestTimeTooSkewed"}
_DELETE_BATCH = 1000
_TRANSFER = TransferConfig(multipart_threshold=64 * 1024**2, multipart_chunksize=64 * 1024**2)


@dataclass(frozen=True)
class S3Retry:
    """How long and how often an operation is tried while S3 is unreachable or answers a transient error."""

    max_elapsed_s: float = 30.0
    """Give up (StorageError) once this long has passed since the first try, seconds."""
    first_delay_s: float = 0.1
    """Wait before the second try, seconds; each later wait doubles, up to `max_delay_s`."""
    max_delay_s: float = 5.0
    """Longest wait between two tries, seconds."""
    jitter: float = 0.2
    """Each wait is stretched by a random factor in [1, 1 + jitter], so many workers do not retry in step."""

    def delay(self, retry: int) -> float:
        """The wait before retry number `retry` (0 for the first retry), seconds."""
        return min(self.first_delay_s * 2**retry, self.max_delay_s) * (1 + self.jitter * random.random())


def s3_client_config() -> Config:
    """The botocore config the farm uses for every S3-compatible server (retries are the store's own)."""
    return Config(
        s3={"addressing_style": "path"},
        signature_version="s3v4",
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
        retries={"total_max_attempts": 1, "mode": "standard"},
        connect_timeout=5,
        read_timeout=60,
    )


def is_transient(exc: BaseException) -> bool:
    """Whether an S3 error may go away by itself: no connection, a dropped one, a 5xx or throttling."""
    if isinstance(exc, BotoConnectionError | HTTPClientError):
        return True
    if isinstance(exc, S3UploadFailedError):  # boto3 wraps the ClientError of a failed upload
        return exc.__context__ is None or is_transient(exc.__context__)
    if isinstance(exc, ClientError):
        error = exc.response.get("Error", {})
        status = str(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", ""))
        return str(error.get("Code", "")) in _TRANSIENT_CODES or status in _TRANSIENT_CODES
    return False


class S3Store:
    """Keys live at `s3://bucket/prefix/key`."""

    def __init__(
        self, bucket: str, prefix: str = "", endpoint_url: str | None = None, region: str = "us-east-1",
        retry: S3Retry = S3Retry(),
    ) -> None:
        if not bucket:
            raise ValueError("S3 store: empty bucket name")
        self.bucket = bucket
        self.retry = retry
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

    def _call(self, key: str, operation: Callable[[], Result]) -> Result:
        """Run `operation` (boto3 calls), retrying transient errors with backoff for up to
        `retry.max_elapsed_s`; S3 errors come out as ObjectNotFound / StorageError naming the key."""
        started = time.monotonic()
        retry = 0
        while True:
            try:
                with _errors(key):
                    return operation()
            except StorageError as exc:
                cause = exc.__cause__
                if isinstance(exc, ObjectNotFound) or cause is None or not is_transient(cause):
                    raise
                delay = self.retry.delay(retry)
                elapsed = time.monotonic() - started
                if elapsed + delay > self.retry.max_elapsed_s:
                    raise StorageError(f"{exc} (gave up after {retry + 1} tries in {elapsed:.1f} s)") from cause
                log.warning("S3 %s: %s; retry %d in %.2f s", key or "bucket", type(cause).__name__, retry + 1, delay)
                time.sleep(delay)
                retry += 1

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> ObjectInfo:
        extra = {"ContentType": content_type} if content_type else {}
        self._call(key, lambda: self.client.put_object(Bucket=self.bucket, Key=self._full(key), Body=data, **extra))
        return ObjectInfo(key, len(data), None, hashlib.sha256(data).hexdigest())

    def put_file(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> ObjectInfo:
        extra = {"ContentType": content_type} if content_type else {}
        start = fileobj.tell() if fileobj.seekable() else None
        readers: list[HashingReader] = []

        def upload() -> None:
            if readers:  # a retry: read the file again from where the first try began
                if start is None:
                    raise StorageError(f"{key}: upload failed and the source cannot be read again")
                fileobj.seek(start)
            readers.append(HashingReader(fileobj))
            self.client.upload_fileobj(readers[-1], self.bucket, self._full(key), ExtraArgs=extra, Config=_TRANSFER)

        self._call(key, upload)
        return ObjectInfo(key, readers[-1].size, None, readers[-1].hexdigest)

    def get_bytes(self, key: str) -> bytes:
        return self._call(key, lambda: self.client.get_object(Bucket=self.bucket, Key=self._full(key))["Body"].read())

    def iter_chunks(self, key: str, chunk_bytes: int = COPY_CHUNK_BYTES) -> Iterator[bytes]:
        body = self._call(key, lambda: self.client.get_object(Bucket=self.bucket, Key=self._full(key))["Body"])
        return _body_chunks(body, chunk_bytes)

    def stat(self, key: str) -> ObjectInfo:
        head = self._call(key, lambda: self.client.head_object(Bucket=self.bucket, Key=self._full(key)))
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

        def pages() -> list[ObjectInfo]:  # the whole listing is one retried operation
            found: list[ObjectInfo] = []
            for page in self.client.get_paginator("list_objects_v2").paginate(**params):
                for item in page.get("Contents", []):
                    found.append(ObjectInfo(item["Key"][len(self.prefix) :], int(item["Size"]), item["LastModified"]))
                    if limit is not None and len(found) >= limit:
                        return found
            return found

        return self._call(prefix, pages)

    def delete(self, key: str) -> None:
        self._call(key, lambda: self.client.delete_object(Bucket=self.bucket, Key=self._full(key)))

    def delete_prefix(self, prefix: str) -> int:
        keys = [info.key for info in self.list(prefix)]
        for start in range(0, len(keys), _DELETE_BATCH):
            batch = [{"Key": self._full(key)} for key in keys[start : start + _DELETE_BATCH]]
            self._call(prefix, lambda batch=batch: self.client.delete_objects(
                Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True}))
        return len(keys)

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        with _errors(key):  # signed locally: no request, nothing to retry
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

    def remove_stale_temp_files(self, older_than: datetime) -> list[str]:
        """None: an S3 PUT or multipart upload appears whole or not at all (an abandoned multipart upload is not
        an object)."""
        return []

    def check(self) -> None:
        with _errors(""):  # a readiness probe answers now: no retry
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
        if isinstance(exc, S3UploadFailedError):
            raise StorageError(f"{self.key}: S3 upload failed: {exc}") from exc


def _body_chunks(body, chunk_bytes: int) -> Iterator[bytes]:
    try:
        yield from body.iter_chunks(chunk_bytes)
    finally:
        body.close()
