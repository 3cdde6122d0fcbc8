"""Reading training data from object storage: the real scene (its uploaded archive) and rendered datasets.

A rendered dataset is named by its manifest (`jobs/{id}/dataset.json`, written by `lens.finalize_render`): its
views and `transforms.json` are streamed into the worker's local cache, mirroring their keys, so the nerfstudio
reader finds the views beside the JSON.
"""

from __future__ import annotations

from services.storage import ObjectStore
from services.storage.manifest import read_manifest
from workers.base import JobFailure
from workers.files import LocalFiles

DATASET_FORMAT = "lens-dataset"


def synthetic_scene(files: LocalFiles, store: ObjectStore, manifest_key: str):
    """The rendered dataset named by the manifest at `manifest_key`, as a lens_core Scene (frames all "train")."""
    from lens_core.datasets import load_scene

    metadata = read_manifest(store, manifest_key).get("metadata", {})
    if metadata.get("format") != DATASET_FORMAT or "synthetic" not in metadata:
        raise JobFailure("invalid_input", f"{manifest_key}: not a LENS dataset manifest (format {DATASET_FORMAT!r})")
    synthetic = metadata["synthetic"]
    files.fetch_all(frame["key"] for frame in synthetic["frames"])
    return load_scene(files.fetch(synthetic["transforms_key"]), format="nerfstudio")
