"""Deterministic object keys. Only the server builds keys; every builder checks the ids it is given.

scenes/{scene_id}/archive.{zip|tar}        the uploaded scene archive
scenes/{scene_id}/manifest.json            written last, after the archive
jobs/{job_id}/checkpoint/{name}            NeRF-W checkpoint (safetensors + JSON metadata)
jobs/{job_id}/poses.json                   virtual camera poses of a `poses` job
jobs/{job_id}/lens/{name}                  the rest of a `poses` job's plan (volume, summary)
jobs/{job_id}/render/query.json            the poses a render job renders (intrinsics, appearance resolved)
jobs/{job_id}/render/chunks/{index:06d}.json  timings of one render chunk
jobs/{job_id}/views/{index:06d}.png        rendered views
jobs/{job_id}/transforms.json              the rendered views as a nerfstudio scene (file paths views/...)
jobs/{job_id}/virtual_poses.txt            the rendered views' poses, Cambridge Landmarks format
jobs/{job_id}/dataset.json                 dataset manifest (real + synthetic frames)
jobs/{job_id}/dataset/chunks/{index:06d}.json    a streaming pipeline's finalised chunk: the manifest of its views
jobs/{job_id}/dataset/versions/{v:06d}.json      a streaming pipeline's dataset version v: every chunk listed so far
jobs/{job_id}/regressor/{name}             CoordiNet weights
jobs/{job_id}/metrics.json                 regressor metrics
jobs/{job_id}/plots/{name}                 plots
jobs/{job_id}/manifest.json                every artifact of the job, written last
jobs/{job_id}/resume/{stage}/{name}        a stage's last periodic checkpoint (NeRF-W, CoordiNet), which a re-sent
                                           stage resumes from; removed when the stage ends
"""

from __future__ import annotations

from services.storage.base import InvalidKey, validate_key

try:
    from enum import StrEnum  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    from backports.strenum import StrEnum

SCENES = "scenes"
JOBS = "jobs"
ARCHIVE_KINDS = ("zip", "tar")


class ArtifactKind(StrEnum):
    """What an object under `jobs/{id}/` is."""

    checkpoint = "checkpoint"
    poses = "poses"
    view = "view"
    dataset_manifest = "dataset_manifest"
    regressor = "regressor"
    metrics = "metrics"
    plot = "plot"
    manifest = "manifest"
    other = "other"


def _id(value: str) -> str:
    if "/" in value:
        raise InvalidKey(f"{value!r}: an id is one key segment")
    return validate_key(value)


def scene_prefix(scene_id: str) -> str:
    return f"{SCENES}/{_id(scene_id)}/"


def scene_archive_key(scene_id: str, archive_kind: str) -> str:
    if archive_kind not in ARCHIVE_KINDS:
        raise InvalidKey(f"{archive_kind!r}: archive kind must be one of {ARCHIVE_KINDS}")
    return f"{scene_prefix(scene_id)}archive.{archive_kind}"


def scene_manifest_key(scene_id: str) -> str:
    return f"{scene_prefix(scene_id)}manifest.json"


def job_prefix(job_id: str) -> str:
    return f"{JOBS}/{_id(job_id)}/"


def job_manifest_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}manifest.json"


def checkpoint_key(job_id: str, name: str = "model.safetensors") -> str:
    return f"{job_prefix(job_id)}checkpoint/{_id(name)}"


def checkpoint_prefix(job_id: str) -> str:
    return f"{job_prefix(job_id)}checkpoint/"


def poses_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}poses.json"


def lens_output_key(job_id: str, name: str) -> str:
    return f"{job_prefix(job_id)}lens/{_id(name)}"


def render_query_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}render/query.json"


def _counter(value: int, what: str, least: int = 0) -> int:
    """A chunk index, view index or version in a key: at least `least`, else InvalidKey naming it."""
    if value < least:
        raise InvalidKey(f"{what} {value}: must be >= {least}")
    return value


def chunk_report_key(job_id: str, index: int) -> str:
    return f"{job_prefix(job_id)}render/chunks/{_counter(index, 'chunk index'):06d}.json"


def views_prefix(job_id: str) -> str:
    return f"{job_prefix(job_id)}views/"


def view_key(job_id: str, index: int) -> str:
    return f"{views_prefix(job_id)}{_counter(index, 'view index'):06d}.png"


def transforms_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}transforms.json"


def cambridge_poses_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}virtual_poses.txt"


def dataset_manifest_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}dataset.json"


def chunk_manifest_key(job_id: str, index: int) -> str:
    return f"{job_prefix(job_id)}dataset/chunks/{_counter(index, 'chunk index'):06d}.json"


def dataset_versions_prefix(job_id: str) -> str:
    return f"{job_prefix(job_id)}dataset/versions/"


def dataset_version_key(job_id: str, version: int) -> str:
    return f"{dataset_versions_prefix(job_id)}{_counter(version, 'dataset version', least=1):06d}.json"


def regressor_key(job_id: str, name: str = "model.safetensors") -> str:
    return f"{job_prefix(job_id)}regressor/{_id(name)}"


def resume_prefix(job_id: str, stage: str) -> str:
    """Folder of the stage's resume checkpoint (its files are stored under it by name, metadata last)."""
    return f"{job_prefix(job_id)}resume/{_id(stage)}/"


def metrics_key(job_id: str) -> str:
    return f"{job_prefix(job_id)}metrics.json"


def plot_key(job_id: str, name: str) -> str:
    return f"{job_prefix(job_id)}plots/{_id(name)}"


_KIND_OF_FOLDER = {
    "checkpoint": ArtifactKind.checkpoint,
    "views": ArtifactKind.view,
    "regressor": ArtifactKind.regressor,
    "plots": ArtifactKind.plot,
    "dataset": ArtifactKind.dataset_manifest,
}
_KIND_OF_FILE = {
    "poses.json": ArtifactKind.poses,
    "dataset.json": ArtifactKind.dataset_manifest,
    "transforms.json": ArtifactKind.dataset_manifest,
    "virtual_poses.txt": ArtifactKind.dataset_manifest,
    "metrics.json": ArtifactKind.metrics,
    "manifest.json": ArtifactKind.manifest,
}


def artifact_kind(key: str) -> ArtifactKind:
    """The kind of a key under `jobs/{id}/`, from its layout above."""
    parts = validate_key(key).split("/")
    if len(parts) < 3 or parts[0] != JOBS:
        return ArtifactKind.other
    rest = parts[2:]
    if len(rest) == 1:
        return _KIND_OF_FILE.get(rest[0], ArtifactKind.other)
    return _KIND_OF_FOLDER.get(rest[0], ArtifactKind.other)
