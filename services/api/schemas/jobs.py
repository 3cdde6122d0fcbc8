"""Job schemas: the request body of POST /v1/jobs (a union on `kind`) and the job records.

Poses are camera-to-world in OpenCV axes (DESIGN.md): a 4x4 matrix, or a position plus a unit quaternion
(w first). Rules that involve two fields are checked on the later field, so the error names it.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, ValidationInfo, field_validator, model_validator

from services.api.schemas.common import FiniteFloat, Page, StrictModel
from services.contracts import MAX_PRIORITY, JobKind, JobState

QUATERNION_TOLERANCE = 1e-3
"""A quaternion is unit when | |q| - 1 | <= this."""
ROTATION_TOLERANCE = 1e-3
"""A matrix's rotation block is orthonormal when every entry of R^T R - I is within this."""
HARD_MAX_RESOLUTION = 65536
"""Schema bound on width and height; the server's LENS_MAX_RESOLUTION is usually lower."""

Priority = Annotated[int, Field(ge=0, le=MAX_PRIORITY, description=f"0 (lowest) to {MAX_PRIORITY} (most urgent).")]
Id = Annotated[str, Field(min_length=1, max_length=64)]


def _exactly_one(value: Any, info: ValidationInfo, other: str) -> Any:
    """Check that exactly one of `other` (validated earlier) and this field is given."""
    if other in info.data and (value is None) == (info.data[other] is None):
        raise ValueError(f"give exactly one of `{other}` or `{info.field_name}`")
    return value


class JobRef(StrictModel):
    """Another farm job's output, or an object-store URI."""

    job_id: Id | None = Field(None, description="A farm job whose output this is.")
    uri: str | None = Field(None, min_length=1, max_length=2048, validate_default=True)

    @field_validator("uri")
    @classmethod
    def _one(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _exactly_one(value, info, "job_id")


class NerfParams(StrictModel):
    preset: Literal["vanilla", "small"] = Field(
        "vanilla", description="vanilla: the paper's NeRF-W (8x256, 64+64 samples); small: 4x64, 32+32 samples."
    )
    steps: int | None = Field(None, ge=1, le=10_000_000, description="Training steps (default: the preset's).")


class PoseParameters(StrictModel):
    """LENS virtual camera parameters (paper sec. 3.3); distances in metres."""

    grid: Literal["2d", "3d"] = Field(description="2d plane (outdoor) or 3d grid (indoor).")
    r_v: int = Field(128, ge=8, le=1024, description="Density volume resolution.")
    t_sigma: FiniteFloat = Field(20.0, gt=0, description="Density threshold.")
    d_max_m: FiniteFloat = Field(gt=0, description="Largest distance to a training camera.")
    d_sigma_m: FiniteFloat = Field(gt=0, description="Smallest distance to a dense point.")
    e_max_m: FiniteFloat = Field(ge=0, description="Growth of the camera bounding box.")
    r_0: int = Field(1, ge=1, le=4096, description="Initial grid resolution.")
    sigma_r: int = Field(1, ge=1, le=4096, description="Grid resolution step.")
    theta_deg: FiniteFloat = Field(gt=0, le=180, description="Orientation perturbation range per axis.")


class PoseSelection(StrictModel):
    preset: Literal["outdoor", "indoor"] | None = Field(None, description="Paper presets (DESIGN.md).")
    parameters: PoseParameters | None = Field(None, validate_default=True)
    n: int | None = Field(None, ge=1, description="Number of virtual cameras.")
    ratio: FiniteFloat | None = Field(None, gt=0, le=1000, validate_default=True, description="n = ratio x real.")
    seed: int = Field(0, ge=0)

    @field_validator("parameters")
    @classmethod
    def _preset_or_parameters(cls, value: PoseParameters | None, info: ValidationInfo) -> PoseParameters | None:
        return _exactly_one(value, info, "preset")

    @field_validator("ratio")
    @classmethod
    def _n_or_ratio(cls, value: float | None, info: ValidationInfo) -> float | None:
        return _exactly_one(value, info, "n")


class Resolution(StrictModel):
    width: int = Field(ge=1, le=HARD_MAX_RESOLUTION)
    height: int = Field(ge=1, le=HARD_MAX_RESOLUTION)


class AppearancePlan(StrictModel):
    """Which NeRF-W appearance embedding each view gets."""

    mode: Literal["interpolate", "fixed", "mean"] = Field(
        "interpolate", description="interpolate: random interpolation of two training embeddings (LENS sec. 3.4)."
    )
    embedding: int | None = Field(None, ge=0, validate_default=True, description="Training frame (fixed mode).")
    seed: int = Field(0, ge=0)

    @field_validator("embedding")
    @classmethod
    def _embedding_for_fixed(cls, value: int | None, info: ValidationInfo) -> int | None:
        if info.data.get("mode") == "fixed" and value is None:
            raise ValueError("`fixed` appearance needs `embedding`")
        if info.data.get("mode") != "fixed" and value is not None:
            raise ValueError("`embedding` applies to `fixed` appearance only")
        return value


class Pose(StrictModel):
    """A camera-to-world pose: `[[4 x 4]]` (also accepted bare), or `position` + `quaternion` (w, x, y, z)."""

    matrix: list[list[FiniteFloat]] | None = None
    position: tuple[FiniteFloat, FiniteFloat, FiniteFloat] | None = None
    quaternion: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat] | None = Field(None, validate_default=True)

    @model_validator(mode="before")
    @classmethod
    def _bare_matrix(cls, value: Any) -> Any:
        return {"matrix": value} if isinstance(value, list) else value

    @field_validator("matrix")
    @classmethod
    def _rigid(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return None
        if len(value) != 4 or any(len(row) != 4 for row in value):
            raise ValueError("a pose matrix is 4x4")
        if value[3] != [0.0, 0.0, 0.0, 1.0]:
            raise ValueError("the last row of a pose matrix must be [0, 0, 0, 1]")
        rotation = [row[:3] for row in value[:3]]
        for i in range(3):
            for j in range(3):
                dot = sum(rotation[k][i] * rotation[k][j] for k in range(3))  # (R^T R)_ij
                if abs(dot - (1.0 if i == j else 0.0)) > ROTATION_TOLERANCE:
                    raise ValueError(f"the rotation block is not orthonormal within {ROTATION_TOLERANCE}")
        if _det3(rotation) < 0:
            raise ValueError("the rotation block has determinant -1 (a reflection)")
        return value

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, value: tuple[float, ...] | None, info: ValidationInfo) -> tuple[float, ...] | None:
        if value is not None:
            norm = math.sqrt(sum(c * c for c in value))
            if abs(norm - 1.0) > QUATERNION_TOLERANCE:
                raise ValueError(f"quaternion norm is {norm:.6g}; it must be 1 within {QUATERNION_TOLERANCE}")
        has_position = info.data.get("position") is not None
        if "position" in info.data and has_position != (value is not None):
            raise ValueError("`position` and `quaternion` go together")
        if info.data.get("matrix") is not None and (value is not None or has_position):
            raise ValueError("give a `matrix` or `position` + `quaternion`, not both")
        if "matrix" in info.data and "position" in info.data and info.data["matrix"] is None and value is None:
            raise ValueError("give a `matrix` or `position` + `quaternion`")
        return value


def _det3(m: list[list[float]]) -> float:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


class RenderSettings(StrictModel):
    resolution: Resolution
    appearance: AppearancePlan = Field(default_factory=AppearancePlan)
    chunk_size: int = Field(64, ge=1, le=4096, description="Poses per render task.")


class RegressorParams(StrictModel):
    backbone: Literal["efficientnet_b0", "efficientnet_b3", "mobilenet_v3_small"] = "efficientnet_b3"
    epochs: int = Field(ge=1, le=10_000)
    batch_size: int = Field(32, ge=1, le=1024)
    synthetic_fraction: FiniteFloat = Field(0.5, ge=0, le=1, description="Share of synthetic images per batch.")
    seed: int = Field(0, ge=0)


class NerfTrainJobCreate(NerfParams):
    kind: Literal["nerf_train"]
    scene_id: Id
    priority: Priority = 5


class PosesJobCreate(PoseSelection):
    kind: Literal["poses"]
    checkpoint: JobRef = Field(description="A nerf_train (or pipeline) job, or a checkpoint URI.")
    priority: Priority = 5


class RenderJobCreate(RenderSettings):
    kind: Literal["render"]
    checkpoint: JobRef
    poses: list[Pose] | None = Field(None, min_length=1, description="Explicit poses.")
    poses_job_id: Id | None = Field(None, validate_default=True, description="Use the output of a poses job.")
    priority: Priority = 5

    @field_validator("poses_job_id")
    @classmethod
    def _poses_or_job(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _exactly_one(value, info, "poses")


class TrainRegressorJobCreate(RegressorParams):
    kind: Literal["train_regressor"]
    scene_id: Id = Field(description="The real scene.")
    synthetic: list[JobRef] = Field(
        default_factory=list, max_length=64, description="Synthetic datasets: render jobs or dataset manifest URIs."
    )
    priority: Priority = 5


class PipelineJobCreate(StrictModel):
    """Every step in order: NeRF-W training, virtual cameras, rendering, CoordiNet training."""

    kind: Literal["pipeline"]
    scene_id: Id
    nerf: NerfParams = Field(default_factory=NerfParams)
    poses: PoseSelection
    render: RenderSettings
    regressor: RegressorParams
    priority: Priority = 5


JobCreate = Annotated[
    NerfTrainJobCreate | PosesJobCreate | RenderJobCreate | TrainRegressorJobCreate | PipelineJobCreate,
    Field(discriminator="kind"),
]


class Progress(BaseModel):
    done: int
    total: int
    fraction: float | None = Field(None, description="done / total, when total is known.")


class JobError(BaseModel):
    reason: str = Field(description="Stable machine name, e.g. scene_invalid, dispatch_failed, worker_lost.")
    message: str


class Timings(BaseModel):
    created_at: datetime
    dispatched_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    queued_s: float | None = Field(None, description="Seconds from creation to start (or to now).")
    running_s: float | None = Field(None, description="Seconds from start to finish (or to now).")


class StagePublic(BaseModel):
    name: str
    state: JobState
    progress: Progress
    started_at: datetime | None = None
    finished_at: datetime | None = None
    error: str | None = None


class JobLinks(BaseModel):
    self: str
    artifacts: str
    cancel: str


class JobSummary(BaseModel):
    id: str
    kind: JobKind
    state: JobState
    priority: int
    scene_id: str | None
    stage: str | None = Field(None, description="The stage running now (or the last one).")
    progress: Progress
    error: JobError | None = None
    attempts: int
    timings: Timings
    links: JobLinks


class JobPublic(JobSummary):
    stages: list[StagePublic]
    depends_on: list[str]
    request: dict[str, Any] = Field(description="The validated request body.")


class JobList(Page):
    items: list[JobSummary]
