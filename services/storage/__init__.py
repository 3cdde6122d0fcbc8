"""Object storage: one `ObjectStore` interface, `LocalStore` (a folder) and `S3Store` (boto3), key builders.

Shared by the API and the workers; it imports no web framework and no torch.
"""

from __future__ import annotations

from services.storage.base import InvalidKey, ObjectInfo, ObjectNotFound, ObjectStore, StorageError, validate_key
from services.storage.local import LocalStore


def open_store(url: str, endpoint_url: str | None = None, region: str = "us-east-1") -> ObjectStore:
    """The store for `file:///folder` or `s3://bucket/prefix` (boto3 is imported only for S3)."""
    if url.startswith("file://"):
        return LocalStore.from_url(url)
    if url.startswith("s3://"):
        from services.storage.s3 import S3Store

        return S3Store.from_url(url, endpoint_url=endpoint_url, region=region)
    raise ValueError(f"{url!r}: storage URL must be file:///folder or s3://bucket/prefix")


__all__ = [
    "InvalidKey",
    "LocalStore",
    "ObjectInfo",
    "ObjectNotFound",
    "ObjectStore",
    "StorageError",
    "open_store",
    "validate_key",
]
