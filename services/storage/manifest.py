"""Manifests: the JSON list of a prefix's objects, written after every object it lists.

A reader that finds the manifest knows that every object it names is complete; a prefix without one is
unfinished. `write_manifest` is therefore the last write of a scene upload or a job.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any

from services.storage.base import ObjectInfo, ObjectStore

MANIFEST_VERSION = 1


def manifest_document(objects: Sequence[ObjectInfo], metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest JSON for `objects`, with free-form `metadata`."""
    return {
        "version": MANIFEST_VERSION,
        "written_at": datetime.now(timezone.utc).isoformat(),
        "metadata": metadata or {},
        "objects": [{"key": info.key, "size": info.size, "sha256": info.sha256} for info in objects],
    }


def write_manifest(
    store: ObjectStore, key: str, objects: Sequence[ObjectInfo], metadata: dict[str, Any] | None = None
) -> ObjectInfo:
    """Write the manifest of `objects` to `key`. Call it after every listed object is stored."""
    missing = [info.key for info in objects if not store.exists(info.key)]
    if missing:
        raise ValueError(f"{key}: manifest lists objects that are not stored: {missing[:5]}")
    data = json.dumps(manifest_document(objects, metadata), indent=2).encode()
    return store.put_bytes(key, data, content_type="application/json")


def read_manifest(store: ObjectStore, key: str) -> dict[str, Any]:
    """The manifest stored under `key` (ObjectNotFound when absent)."""
    return json.loads(store.get_bytes(key))
