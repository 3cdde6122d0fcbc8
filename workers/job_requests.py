"""Reading a job's stored request: the part each stage needs, and where its inputs are in object storage.

The API stored the validated body of POST /v1/jobs (`services.api.schemas.jobs`); a `pipeline` job nests the
parameters of every stage, and its stages read each other's outputs under its own `jobs/{id}/` prefix.
"""

from __future__ import annotations

from services.api.schemas.jobs import (
    JobRef,
    NerfParams,
    NerfTrainJobCreate,
    PipelineJobCreate,
    PoseSelection,
    PosesJobCreate,
    RegressorParams,
    RenderJobCreate,
    RenderSettings,
    TrainRegressorJobCreate,
)
from services.contracts import JobKind
from services.storage import ObjectStore
from services.storage.keys import checkpoint_prefix, dataset_manifest_key, poses_key
from workers.base import JobFailure
from workers.jobstate import JobRecord

CHECKPOINT_FILES = ("checkpoint.json", "model.safetensors")
"""A URI naming either file of a NeRF-W checkpoint folder stands for the folder."""


def _parse(job: JobRecord, model):
    try:
        return model.model_validate(job.request)
    except ValueError as exc:
        raise JobFailure("invalid_input", f"job {job.id}: stored request does not parse: {exc}") from None


def pipeline_request(job: JobRecord) -> PipelineJobCreate:
    return _parse(job, PipelineJobCreate)


def nerf_params(job: JobRecord) -> NerfParams:
    if job.kind == JobKind.pipeline:
        return pipeline_request(job).nerf
    return _parse(job, NerfTrainJobCreate)


def pose_selection(job: JobRecord) -> PoseSelection:
    if job.kind == JobKind.pipeline:
        return pipeline_request(job).poses
    return _parse(job, PosesJobCreate)


def render_settings(job: JobRecord) -> RenderSettings:
    if job.kind == JobKind.pipeline:
        return pipeline_request(job).render
    return _parse(job, RenderJobCreate)


def regressor_params(job: JobRecord) -> RegressorParams:
    if job.kind == JobKind.pipeline:
        return pipeline_request(job).regressor
    return _parse(job, TrainRegressorJobCreate)


def _ref_key(store: ObjectStore, ref: JobRef, what: str) -> str:
    key = store.key_from_uri(ref.uri or "")
    if key is None:
        raise JobFailure("invalid_input", f"{what}: {ref.uri!r} is not inside the farm's store {store.url}")
    return key


def checkpoint_location(job: JobRecord, store: ObjectStore) -> str:
    """The prefix (`.../checkpoint/`) of the NeRF-W checkpoint a poses, render or pipeline job uses."""
    if job.kind == JobKind.pipeline:
        return checkpoint_prefix(job.id)
    ref = _parse(job, PosesJobCreate if job.kind == JobKind.poses else RenderJobCreate).checkpoint
    if ref.job_id is not None:
        return checkpoint_prefix(ref.job_id)
    key = _ref_key(store, ref, "checkpoint.uri")
    folder, _, name = key.rpartition("/")
    if name not in CHECKPOINT_FILES or not folder:
        raise JobFailure("invalid_input", f"checkpoint.uri: {ref.uri!r} names neither file of a NeRF-W checkpoint "
                                          f"folder ({', '.join(CHECKPOINT_FILES)})")
    return folder + "/"


def poses_location(job: JobRecord) -> str | None:
    """The pose-query key a render or pipeline job renders; None when a render job lists its poses."""
    if job.kind == JobKind.pipeline:
        return poses_key(job.id)
    request = _parse(job, RenderJobCreate)
    return None if request.poses_job_id is None else poses_key(request.poses_job_id)


def synthetic_manifests(job: JobRecord, store: ObjectStore) -> list[str]:
    """Dataset manifest keys of the synthetic datasets a regressor is trained on."""
    if job.kind == JobKind.pipeline:
        return [dataset_manifest_key(job.id)]
    refs = _parse(job, TrainRegressorJobCreate).synthetic
    return [
        dataset_manifest_key(ref.job_id) if ref.job_id is not None else _ref_key(store, ref, f"synthetic[{i}].uri")
        for i, ref in enumerate(refs)
    ]
