"""Response models of the LENS farm API, as the client sees them (pydantic 2).

These mirror `services/api/schemas` without importing the server (no FastAPI, SQLAlchemy or torch in a
notebook); fields the server adds later are ignored, so an older client keeps working against a newer server.
`tests/client` checks that every field here exists in the server's OpenAPI schema.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

try:
    from enum import StrEnum  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    from backports.strenum import StrEnum


class _Response(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


TERMINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})
"""States a job never leaves."""


class JobKind(StrEnum):
    validate_scene = "validate_scene"
    nerf_train = "nerf_train"
    poses = "poses"
    render = "render"
    train_regressor = "train_regressor"
    pipeline = "pipeline"


class ValidationStatus(StrEnum):
    pending = "pending"
    valid = "valid"
    invalid = "invalid"


class ArtifactKind(StrEnum):
    checkpoint = "checkpoint"
    poses = "poses"
    view = "view"
    dataset_manifest = "dataset_manifest"
    regressor = "regressor"
    metrics = "metrics"
    plot = "plot"
    manifest = "manifest"
    other = "other"


# ---- health ------------------------------------------------------------------------------------------------------


class Liveness(_Response):
    status: str = Field(description="`ok` when the process answers.")


class Check(_Response):
    ok: bool
    seconds: float
    error: str | None = None


class Readiness(_Response):
    status: str = Field(description="`ready` or `unready`.")
    checks: dict[str, Check] = Field(description="database, broker and storage.")

    @property
    def ready(self) -> bool:
        return self.status == "ready"


# ---- scenes ------------------------------------------------------------------------------------------------------


class Bounds(_Response):
    """Axis-aligned box of the training camera centres, scene units."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]


class SceneValidation(_Response):
    status: ValidationStatus
    error: str | None = None
    job_id: str | None = None
    validated_at: datetime | None = None


class SceneArchive(_Response):
    key: str
    kind: str
    bytes: int
    members: int


class Scene(_Response):
    id: str
    name: str
    format: str = Field(description="Detected format, e.g. 7scenes, cambridge, colmap, nerfstudio, llff.")
    root: str
    archive: SceneArchive
    source_uri: str | None = None
    frames: int | None = None
    split_sizes: dict[str, int] | None = None
    bounds: Bounds | None = None
    metric_scale: float | None = None
    validation: SceneValidation
    created_at: datetime


class SceneList(_Response):
    items: list[Scene]
    total: int
    limit: int
    offset: int


# ---- jobs --------------------------------------------------------------------------------------------------------


class Progress(_Response):
    done: int
    total: int
    fraction: float | None = Field(None, description="done / total, when total is known.")


class JobError(_Response):
    reason: str
    message: str


class Timings(_Response):
    created_at: datetime
    dispatched_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    queued_s: float | None = None
    running_s: float | None = None


class Stage(_Response):
    name: str
    state: JobState
    progress: Progress
    started_at: datetime | None = None
    finished_at: datetime | None = None
    error: str | None = None


class JobLinks(_Response):
    self: str
    artifacts: str
    cancel: str


class JobSummary(_Response):
    id: str
    kind: JobKind
    state: JobState
    priority: int
    scene_id: str | None = None
    stage: str | None = Field(None, description="The stage running now (or the last one).")
    progress: Progress
    error: JobError | None = None
    attempts: int
    timings: Timings
    links: JobLinks

    @property
    def finished(self) -> bool:
        """Whether the job is in a terminal state (succeeded, failed or cancelled)."""
        return self.state in TERMINAL_STATES


class Job(JobSummary):
    stages: list[Stage]
    depends_on: list[str]
    request: dict[str, Any] = Field(description="The validated request body.")


class JobList(_Response):
    items: list[JobSummary]
    total: int
    limit: int
    offset: int


# ---- artifacts ---------------------------------------------------------------------------------------------------


class Artifact(_Response):
    key: str = Field(description="Object key, e.g. jobs/{id}/views/000012.png.")
    name: str = Field(description="Path relative to the job's folder.")
    kind: ArtifactKind
    size: int
    modified: datetime | None = None
    url: str = Field(description="Presigned URL (S3) or the API's streaming endpoint (needs the API key).")
    url_expires_at: datetime | None = None

    @property
    def presigned(self) -> bool:
        """Whether `url` is a presigned object-store URL (fetched without the API key)."""
        return self.url_expires_at is not None


class ArtifactList(_Response):
    job_id: str
    items: list[Artifact]
    next_after: str | None = None


# ---- localize ----------------------------------------------------------------------------------------------------


class RegressorModel(_Response):
    """The exported regressor that answered a localize request."""

    key: str = Field(description="Object key of the ONNX model, jobs/{id}/regressor/regressor.onnx.")
    input_width: int
    input_height: int
    format_version: int
    position_unit: str = Field(description="`m` when the training scene is metric, else `scene unit`.")
    scene_id: str | None = None
    backbone: str | None = None
    lens_version: str | None = None


class LocalizedImage(_Response):
    """One image's camera pose in the training scene's frame and metres (OpenCV camera axes)."""

    name: str
    width: int = Field(description="Width of the image as sent, pixels.")
    height: int = Field(description="Height of the image as sent, pixels.")
    position: tuple[float, float, float] = Field(description="Camera centre (x, y, z).")
    quaternion_wxyz: tuple[float, float, float, float] = Field(description="Camera-to-world rotation, w first.")
    quaternion_xyzw: tuple[float, float, float, float] = Field(description="The same rotation, x-y-z-w (ROS order).")
    camera_to_world: list[list[float]] = Field(description="4x4 camera-to-world matrix.")
    covariance: list[list[float]] = Field(
        description="6x6, ROS PoseWithCovariance layout (x, y, z, rot x, rot y, rot z); m^2 and rad^2.")
    seconds: float
    warnings: list[str]

    @property
    def translation_std(self) -> tuple[float, float, float]:
        """Standard deviation of x, y and z (square roots of the covariance's diagonal), metres."""
        x, y, z = (math.sqrt(self.covariance[i][i]) for i in range(3))
        return x, y, z

    @property
    def rotation_std_deg(self) -> tuple[float, float, float]:
        """Standard deviation of the rotation about x, y and z, degrees."""
        x, y, z = (math.degrees(math.sqrt(self.covariance[i][i])) for i in range(3, 6))
        return x, y, z


class Localization(_Response):
    """The answer of POST /v1/regressors/{job_id}/localize: one `LocalizedImage` per image, in order."""

    job_id: str
    model: RegressorModel
    images: list[LocalizedImage]
    seconds: float


# ---- errors ------------------------------------------------------------------------------------------------------


class ErrorBody(_Response):
    code: str
    message: str
    field: str | None = None


class ValidationIssue(_Response):
    loc: list[str | int]
    msg: str
    type: str


class QuotaIssue(_Response):
    """The owner's quota a 429 names: `running_jobs`, `queued_jobs` or `stored_bytes`."""

    name: str
    limit: int
    used: int
    setting: str


class ErrorResponse(_Response):
    error: ErrorBody
    detail: list[ValidationIssue] | None = None
    quota: QuotaIssue | None = None
