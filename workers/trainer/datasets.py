"""Reading training data from object storage: the real scene (its uploaded archive) and rendered datasets.

A rendered dataset is named by its manifest (`jobs/{id}/dataset.json`, written by `lens.finalize_render`): its
views and `transforms.json` are streamed into the worker's local cache, mirroring their keys, so the nerfstudio
reader finds the views beside the JSON.
"""

from __future__ import annotations

from pydantic import ValidationError

from services.domain.documents import DATASET_FORMAT, DatasetManifest
from services.domain.vocabulary import ErrorReason
from services.storage import ObjectStore
from services.storage.manifest import read_manifest
from workers.base import JobFailure
from workers.files import LocalFiles


def synthetic_scene(files: LocalFiles, store: ObjectStore, manifest_key: str):
    """The rendered dataset named by the manifest at `manifest_key`, as a lens_core Scene (frames all "train")."""
    from lens_core.datasets import load_scene

    try:
        dataset = DatasetManifest.from_manifest(read_manifest(store, manifest_key))
    except (ValidationError, ValueError):
        raise JobFailure(ErrorReason.invalid_input,
                         f"{manifest_key}: not a LENS dataset manifest (format {DATASET_FORMAT!r})") from None
    files.fetch_all(frame.key for frame in dataset.synthetic.frames)
    return load_scene(files.fetch(dataset.synthetic.transforms_key), format="nerfstudio")
