"""Reading a job's stored request: the part each stage needs, and where its inputs are in object storage.

The API stored the validated body of POST /v1/jobs, a `services.domain.specs` job request; a task parses it
once (`parse_request`) and hands the parsed request to the helpers here. A `pipeline` job nests the spec of
every stage, and its stages read each other's outputs under its own `jobs/{id}/` prefix.
"""

from __future__ import annotations

from pydantic import ValidationError

from services.domain.specs import (
    JOB_REQUEST,
    JobRef,
    PipelineJob,
    PosesJob,
    RenderJob,
    TrainRegressorJob,
    nerf_spec,
    poses_spec,
    regressor_spec,
    render_spec,
)
from services.domain.vocabulary import ErrorReason
from services.storage import ObjectStore
from services.storage.keys import checkpoint_prefix, dataset_manifest_key, poses_key
from workers.base import JobFailure
from workers.jobstate import JobRecord

CHECKPOINT_FILES = ("checkpoint.json", "model.safetensors")
"""A URI naming either file of a NeRF-W checkpoint folder stands for the folder."""

__all__ = [
    "CHECKPOINT_FILES",
    "checkpoint_location",
    "nerf_spec",
    "parse_request",
    "poses_location",
    "poses_spec",
    "regressor_spec",
    "render_spec",
    "synthetic_manifests",
]


def parse_request(job: JobRecord, *kinds: type):
    """The job's stored request as its typed job request (one of `kinds`, when given; the job's kind when the
    request names none); JobFailure (invalid_input) when it does not parse or is not one of them."""
    try:
        request = JOB_REQUEST.validate_python({"kind": job.kind.value, **job.request})
    except ValidationError as exc:
        raise JobFailure(ErrorReason.invalid_input, f"job {job.id}: stored request does not parse: {exc}") from None
    if kinds and not isinstance(request, kinds):
        raise JobFailure(ErrorReason.invalid_input,
                         f"job {job.id}: stored request is a {request.kind} request, not what this stage reads")
    return request


def _ref_key(store: ObjectStore, ref: JobRef, what: str) -> str:
    key = store.key_from_uri(ref.uri or "")
    if key is None:
        raise JobFailure(ErrorReason.invalid_input, f"{what}: {ref.uri!r} is not inside the farm's store {store.url}")
    return key


def checkpoint_location(job_id: str, request: PosesJob | RenderJob | PipelineJob, store: ObjectStore) -> str:
    """The prefix (`.../checkpoint/`) of the NeRF-W checkpoint a poses, render or pipeline job uses."""
    if isinstance(request, PipelineJob):
        return checkpoint_prefix(job_id)
    ref = request.checkpoint
    if ref.job_id is not None:
        return checkpoint_prefix(ref.job_id)
    key = _ref_key(store, ref, "checkpoint.uri")
    folder, _, name = key.rpartition("/")
    if name not in CHECKPOINT_FILES or not folder:
        raise JobFailure(ErrorReason.invalid_input,
                         f"checkpoint.uri: {ref.uri!r} names neither file of a NeRF-W checkpoint folder "
                         f"({', '.join(CHECKPOINT_FILES)})")
    return folder + "/"


def poses_location(job_id: str, request: RenderJob | PipelineJob) -> str | None:
    """The pose-query key a render or pipeline job renders; None when a render job lists its poses."""
    if isinstance(request, PipelineJob):
        return poses_key(job_id)
    return None if request.poses_job_id is None else poses_key(request.poses_job_id)


def synthetic_manifests(job_id: str, request: TrainRegressorJob | PipelineJob, store: ObjectStore) -> list[str]:
    """Dataset manifest keys of the synthetic datasets a regressor is trained on."""
    if isinstance(request, PipelineJob):
        return [dataset_manifest_key(job_id)]
    return [
        dataset_manifest_key(ref.job_id) if ref.job_id is not None else _ref_key(store, ref, f"synthetic[{i}].uri")
        for i, ref in enumerate(request.synthetic)
    ]

