"""`LocalStore`: objects as files under one folder. The default store; writes are atomic (temp file + rename)."""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import BinaryIO
from urllib.parse import unquote, urlparse

from services.storage.base import (
    COPY_CHUNK_BYTES,
    InvalidKey,
    ObjectInfo,
    ObjectNotFound,
    StorageError,
    validate_key,
    validate_prefix,
)

_TEMP_PREFIX = ".tmp-"


class LocalStore:
    """A folder holding one file per key (`root/key`)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.url = self.root.as_uri()

    @classmethod
    def from_url(cls, url: str) -> LocalStore:
        """A store for a `file:///folder` URL."""
        parsed = urlparse(url)
        if parsed.scheme != "file" or parsed.netloc not in ("", "localhost"):
            raise ValueError(f"{url!r}: expected file:///absolute/folder")
        return cls(unquote(parsed.path))

    def _path(self, key: str) -> Path:
        path = self.root / validate_key(key)
        # A key is relative and has no '..', but a symlink inside the folder could still point out of it.
        if not path.resolve().is_relative_to(self.root):
            raise InvalidKey(f"{key!r}: resolves outside the store")
        return path

    def put_bytes(self, key: str, data: bytes, content_type: str | None = None) -> ObjectInfo:
        path = self._path(key)
        with self._atomic_writer(path) as out:
            out.write(data)
        return ObjectInfo(key, len(data), _mtime(path), hashlib.sha256(data).hexdigest())

    def put_file(self, key: str, fileobj: BinaryIO, content_type: str | None = None) -> ObjectInfo:
        path = self._path(key)
        digest, size = hashlib.sha256(), 0
        with self._atomic_writer(path) as out:
            while chunk := fileobj.read(COPY_CHUNK_BYTES):
                out.write(chunk)
                digest.update(chunk)
                size += len(chunk)
        return ObjectInfo(key, size, _mtime(path), digest.hexdigest())

    def _atomic_writer(self, path: Path) -> _AtomicFile:
        path.parent.mkdir(parents=True, exist_ok=True)
        return _AtomicFile(path)

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise ObjectNotFound(key) from None

    def iter_chunks(self, key: str, chunk_bytes: int = COPY_CHUNK_BYTES) -> Iterator[bytes]:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(key)
        return _file_chunks(path, chunk_bytes)

    def stat(self, key: str) -> ObjectInfo:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(key)
        stat = path.stat()
        return ObjectInfo(key, stat.st_size, datetime.fromtimestamp(stat.st_mtime, timezone.utc))

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def list(self, prefix: str, start_after: str | None = None, limit: int | None = None) -> list[ObjectInfo]:
        validate_prefix(prefix)
        # Walk only the deepest folder the prefix names in full; filter the rest by string prefix, as S3 does.
        folder = self.root / prefix.rsplit("/", 1)[0] if "/" in prefix else self.root
        if not folder.is_dir():
            return []
        keys = sorted(
            key
            for path in folder.rglob("*")
            if path.is_file() and not path.name.startswith(_TEMP_PREFIX)
            for key in [path.relative_to(self.root).as_posix()]
            if key.startswith(prefix) and (start_after is None or key > start_after)
        )
        if limit is not None:
            keys = keys[:limit]
        return [self.stat(key) for key in keys]

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> int:
        objects = self.list(validate_prefix(prefix))
        for info in objects:
            self.delete(info.key)
        return len(objects)

    def presigned_url(self, key: str, expires_s: int) -> str | None:
        return None

    def uri(self, key: str) -> str:
        return (self.root / validate_key(key)).as_uri()

    def key_from_uri(self, uri: str) -> str | None:
        parsed = urlparse(uri)
        if parsed.scheme != "file" or parsed.netloc not in ("", "localhost"):
            return None
        path = Path(unquote(parsed.path))
        if not path.is_absolute() or not path.is_relative_to(self.root):
            return None
        key = path.relative_to(self.root).as_posix()
        try:
            return validate_key(key)
        except InvalidKey:
            return None

    def remove_stale_temp_files(self, older_than: datetime) -> list[str]:
        cutoff = older_than.timestamp()
        removed = []
        for path in self.root.rglob(f"{_TEMP_PREFIX}*"):
            try:
                if path.is_file() and path.stat().st_mtime < cutoff:
                    path.unlink()
                    removed.append(path.relative_to(self.root).as_posix())
            except OSError:
                continue  # renamed into place or removed meanwhile
        return removed

    def check(self) -> None:
        if not self.root.is_dir() or not os.access(self.root, os.W_OK):
            raise StorageError(f"{self.root}: the storage folder is missing or not writable")


class _AtomicFile:
    """Writes to a temp file beside `path` and renames it over `path` on success."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> BinaryIO:
        fd, self.temp_name = tempfile.mkstemp(prefix=_TEMP_PREFIX, dir=self.path.parent)
        self.file = os.fdopen(fd, "wb")
        return self.file

    def __exit__(self, exc_type, exc, tb) -> None:
        self.file.close()
        if exc_type is None:
            os.replace(self.temp_name, self.path)
        else:
            os.unlink(self.temp_name)


def _file_chunks(path: Path, chunk_bytes: int) -> Iterator[bytes]:
    with path.open("rb") as file:
        while chunk := file.read(chunk_bytes):
            yield chunk


def _mtime(path: Path) -> datetime:
    return datetime.fromtimestamp(path.stat().st_mtime, timezone.utc)
