"""The object store interface shared by the API and the workers, its errors and its key rules.

Keys are relative, `/`-separated, and built by the server only (see `keys.py`); `validate_key` refuses anything
else, so no key can climb out of the store's folder or prefix.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import BinaryIO, Protocol

_SEGMENT = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
MAX_KEY_LENGTH = 1024
COPY_CHUNK_BYTES = 1024 * 1024


class StorageError(RuntimeError):
    """The store could not be reached or refused an operation."""


class ObjectNotFound(StorageError):
    """No object under that key."""

    def __init__(self, key: str) -> None:
        self.key = key
        super().__init__(f"{key}: no such object")


class InvalidKey(ValueError):
    """A key breaks the key rules (empty segment, `..`, leading `/`, odd characters)."""


def validate_key(key: str) -> str:
    """`key` when it is a well-formed object key, else InvalidKey naming the problem."""
    if not key or len(key) > MAX_KEY_LENGTH:
        raise InvalidKey(f"{key!r}: a key has 1 to {MAX_KEY_LENGTH} characters")
    for segment in key.split("/"):
        if not _SEGMENT.fullmatch(segment):
            raise InvalidKey(f"{key!r}: segment {segment!r} is not [A-Za-z0-9][A-Za-z0-9._-]*")
        if ".." in segment:
            raise InvalidKey(f"{key!r}: segment {segment!r} contains '..'")
    return key


def validate_prefix(prefix: str) -> str:
    """`prefix` when it is empty or a key, optionally ending in `/`."""
    if prefix:
        validate_key(prefix.removesuffix("/"))
    return prefix


@dataclass(frozen=True)
class ObjectInfo:
    """One stored object."""

    key: str
    """Its key, relative to the store."""
    size: int
    """Size in bytes."""
    modified: datetime | None = None
    """Last modification time (UTC), when the store reports it."""
    sha256: str | None = None
    """Hex SHA-256 of the content, known when this process wrote it."""


class ObjectStore(Protocol):
    """A flat key -> bytes store: a local folder or an S3 bucket prefix."""

    url: str
    """The store's URL (`file:///folder` or `s3://bucket/prefix`)."""

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> ObjectInfo:
        """Store `data` under `key` (replacing any object there)."""
        ...

    def put_file(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> ObjectInfo:
        """Stream `fileobj` (from its current position to its end) into `key`."""
        ...

    def get_bytes(self, key: str) -> bytes:
        """The whole content of `key`; ObjectNotFound when absent."""
        ...

    def iter_chunks(self, key: str, chunk_bytes: int = COPY_CHUNK_BYTES) -> Iterator[bytes]:
        """The content of `key` in chunks, for streaming; ObjectNotFound (raised at once) when absent."""
        ...

    def stat(self, key: str) -> ObjectInfo:
        """Size and time of `key`; ObjectNotFound when absent."""
        ...

    def exists(self, key: str) -> bool:
        """Whether `key` holds an object."""
        ...

    def list(self, prefix: str, start_after: str | None = None, limit: int | None = None) -> list[ObjectInfo]:
        """Objects whose keys start with `prefix`, sorted by key, after `start_after`, at most `limit`."""
        ...

    def delete(self, key: str) -> None:
        """Remove `key` (no error when absent)."""
        ...

    def delete_prefix(self, prefix: str) -> int:
        """Remove every object under `prefix`; the number removed."""
        ...

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        """A URL that downloads `key` without credentials for `expires_s`, or None when the store has none."""
        ...

    def uri(self, key: str) -> str:
        """The full URI of `key` (`file:///...` or `s3://bucket/...`)."""
        ...

    def key_from_uri(self, uri: str) -> str | None:
        """The key that `uri` names inside this store, or None when it points elsewhere."""
        ...

    def check(self) -> None:
        """Raise StorageError when the store cannot be used (readiness probe)."""
        ...

    def remove_stale_temp_files(self, older_than: datetime) -> list[str]:
        """Remove the partial writes of killed writers last modified before `older_than`; their paths relative to
        the store (a local folder's `.tmp-*` files; none on S3, whose uploads appear whole or not at all)."""
        ...


class HashingReader:
    """Wraps a binary file: counts and hashes the bytes read through it."""

    def __init__(self, fileobj: BinaryIO) -> None:
        self.fileobj = fileobj
        self.size = 0
        self._sha256 = hashlib.sha256()

    def read(self, size: int = -1) -> bytes:
        data = self.fileobj.read(size)
        self.size += len(data)
        self._sha256.update(data)
        return data

    @property
    def hexdigest(self) -> str:
        return self._sha256.hexdigest()
