"""What each stage is asked to do: typed specs (pydantic), each with `to_core()` building the lens_core config,
and the job requests composed of them (the body of POST /v1/jobs, stored with the job and read by the workers).

Poses are camera-to-world in OpenCV axes (DESIGN.md): a 4x4 matrix, or a position plus a unit quaternion
(w first). Rules that involve two fields are checked on the later field, so the error names it.

Inputs are strict: an integer field takes a JSON integer only (not `"10"`, `10.5` or `true`), a float field a
JSON number (not a string or a boolean), and ids, names and URIs are printable text (`services.domain.text`).

lens_core is imported inside `to_core()` only: importing this module stays torch-free.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationInfo,
    field_validator,
    model_validator,
)

from services.contracts import MAX_PRIORITY
from services.domain.text import PrintableStr

QUATERNION_TOLERANCE = 1e-3
"""A quaternion is unit when | |q| - 1 | <= this."""
ROTATION_TOLERANCE = 1e-3
"""A matrix's rotation block is orthonormal when every entry of R^T R - I is within this."""
HARD_MAX_RESOLUTION = 65536
"""Schema bound on width and height; the server's LENS_MAX_RESOLUTION is usually lower."""

StrictInt = Annotated[int, Strict()]
"""An integer given as one: a string (`"10"`), a float (`10.0`) or a boolean is refused (`int_type`)."""
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A number that is neither NaN nor infinite; an integer is taken, a string or a boolean is refused."""
Priority = Annotated[
    StrictInt, Field(ge=0, le=MAX_PRIORITY, description=f"0 (lowest) to {MAX_PRIORITY} (most urgent).")
]
Id = Annotated[PrintableStr, Field(min_length=1, max_length=64)]
"""A scene or job id: 1 to 64 printable characters."""
Uri = Annotated[PrintableStr, Field(min_length=1, max_length=2048)]
"""An object-store URI: 1 to 2,048 printable characters."""

NERF_PRESETS = ("paper", "fast")
"""NeRF-W presets, the names lens_core.nerf.config.preset knows."""
DEPRECATED_NERF_PRESETS = {"vanilla": "paper", "small": "fast"}
"""Earlier farm names of the NeRF-W presets, still accepted (and stored under the current name)."""
NERF_PRESET_STEPS = {"paper": 300_000, "fast": 20_000}
"""Training steps of each NeRF-W preset (lens_core.nerf.config.preset's `train.iterations`), known here without
importing lens_core so that the API can check a job's steps against its limit."""
PRESET_R_V = 128
"""Density volume resolution r_v of both LENS presets (lens_core.lens.presets, the paper's value)."""
PRESET_E_MAX_M = {"outdoor": 1.0, "indoor": 0.2}
"""Growth E_max of the camera box of each LENS preset, metres (lens_core.lens.presets' `box_margin`)."""


class StrictModel(BaseModel):
    """Request bodies: unknown fields are errors."""

    model_config = ConfigDict(extra="forbid")


def _exactly_one(value: Any, info: ValidationInfo, other: str) -> Any:
    """Check that exactly one of `other` (validated earlier) and this field is given."""
    if other in info.data and (value is None) == (info.data[other] is None):
        raise ValueError(f"give exactly one of `{other}` or `{info.field_name}`")
    return value


class JobRef(StrictModel):
    """Another farm job's output, or an object-store URI."""

    job_id: Id | None = Field(None, description="A farm job whose output this is.")
    uri: Uri | None = Field(None, validate_default=True)

    @field_validator("uri")
    @classmethod
    def _one(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _exactly_one(value, info, "job_id")


# ---- NeRF-W training -----------------------------------------------------------------------------------------


class NerfSpec(StrictModel):
    """NeRF-W training (the `nerf_train` stage)."""

    preset: Literal["paper", "fast"] = Field(
        "paper",
        description="paper: nerf_pl's NeRF-W (8x256 MLP, 64 coarse + 64 fine samples per ray, 300,000 steps); "
        "fast: the same NeRF-W heads on a hash-grid encoding with a one-layer 64-wide trunk, marched through an "
        "occupancy grid (up to 256 samples per ray), 20,000 steps. The earlier names `vanilla` (paper) and "
        "`small` (fast) are still accepted, and deprecated.",
    )
    steps: StrictInt | None = Field(None, ge=1, le=10_000_000, description="Training steps (default: the preset's).")

    @field_validator("preset", mode="before")
    @classmethod
    def _current_name(cls, value: Any) -> Any:
        return DEPRECATED_NERF_PRESETS.get(value, value) if isinstance(value, str) else value

    @property
    def training_steps(self) -> int:
        """The steps this spec trains: `steps`, else the preset's."""
        return self.steps if self.steps is not None else NERF_PRESET_STEPS[self.preset]

    def to_core(self):
        """The lens_core NerfConfig: the preset, `steps` as the iteration count, one checkpoint (at the end)."""
        from lens_core.nerf.config import preset

        config = preset(self.preset)
        train = dataclasses.replace(config.train, checkpoint_every=0)
        if self.steps is not None:
            train = dataclasses.replace(train, iterations=self.steps)
        return config.replace(train=train)


# ---- virtual cameras -----------------------------------------------------------------------------------------


class PoseParameters(StrictModel):
    """LENS virtual camera parameters (paper sec. 3.3); distances in metres."""

    grid: Literal["2d", "3d"] = Field(description="2d plane (outdoor) or 3d grid (indoor).")
    r_v: StrictInt = Field(128, ge=8, le=1024, description="Density volume resolution.")
    t_sigma: FiniteFloat = Field(20.0, gt=0, description="Density threshold.")
    d_max_m: FiniteFloat = Field(gt=0, description="Largest distance to a training camera.")
    d_sigma_m: FiniteFloat = Field(gt=0, description="Smallest distance to a dense point.")
    e_max_m: FiniteFloat = Field(ge=0, description="Growth of the camera bounding box.")
    r_0: StrictInt = Field(1, ge=1, le=4096, description="Initial grid resolution.")
    sigma_r: StrictInt = Field(1, ge=1, le=4096, description="Grid resolution step.")
    theta_deg: FiniteFloat = Field(gt=0, le=180, description="Orientation perturbation range per axis.")

    def core_values(self) -> dict[str, Any]:
        """The LensConfig fields these parameters set (lens_core.lens.presets names)."""
        return {
            "grid_dimensions": 3 if self.grid == "3d" else 2,
            "resolution": self.r_v,
            "density_threshold": self.t_sigma,
            "max_train_distance": self.d_max_m,
            "min_density_distance": self.d_sigma_m,
            "box_margin": self.e_max_m,
            "initial_ratio": float(self.r_0),
            "ratio_step": float(self.sigma_r),
            "rotation_range_deg": self.theta_deg,
        }


class ActiveSpec(StrictModel):
    """Uncertainty-guided placement ("active LENS", lens_core.lens.active): the view budget in rounds."""

    rounds: StrictInt = Field(3, ge=1, le=20, description="Rounds: the first on the paper's uniform grid, each "
                                                           "later one where CoordiNet is least sure.")
    score: Literal["covariance", "ensemble"] = Field(
        "covariance", description="The regressor's predicted covariance, or the spread of an ensemble of 3.")
    first_round_share: FiniteFloat = Field(0.5, gt=0, le=1, description="Share of the views placed uniformly first.")
    pool_factor: FiniteFloat = Field(4.0, ge=1, le=16, description="Candidates per view in the pool.")
    scorer_steps: StrictInt | None = Field(None, ge=1, le=1_000_000,
                                           description="Steps of each round's scoring regressor (default: the "
                                                       "regressor's budget).")

    def to_core(self):
        """The lens_core ActivePlacementConfig."""
        from lens_core.lens.active import ActivePlacementConfig

        return ActivePlacementConfig(rounds=self.rounds, score=self.score, first_round_share=self.first_round_share,
                                     pool_factor=self.pool_factor, scorer_steps=self.scorer_steps)


class PosesSpec(StrictModel):
    """Virtual cameras (the `poses` stage): a paper preset or explicit parameters, and a count or a ratio."""

    preset: Literal["outdoor", "indoor"] | None = Field(None, description="Paper presets (DESIGN.md).")
    parameters: PoseParameters | None = Field(None, validate_default=True)
    n: StrictInt | None = Field(None, ge=1, description="Number of virtual cameras.")
    ratio: FiniteFloat | None = Field(None, gt=0, le=1000, validate_default=True, description="n = ratio x real.")
    seed: StrictInt = Field(0, ge=0)
    placement: Literal["uniform", "active"] = Field(
        "uniform", description="uniform: the paper's grid (sec. 3.3); active: in rounds where the regressor is least "
                               "sure (a pipeline job only: its rounds train CoordiNet on renders).")
    active: ActiveSpec = Field(default_factory=ActiveSpec, description="Rounds and score of the active placement.")

    @field_validator("parameters")
    @classmethod
    def _preset_or_parameters(cls, value: PoseParameters | None, info: ValidationInfo) -> PoseParameters | None:
        return _exactly_one(value, info, "preset")

    @field_validator("ratio")
    @classmethod
    def _n_or_ratio(cls, value: float | None, info: ValidationInfo) -> float | None:
        return _exactly_one(value, info, "n")

    @property
    def volume_resolution(self) -> int:
        """The density volume resolution r_v these cameras are placed from."""
        return self.parameters.r_v if self.parameters is not None else PRESET_R_V

    @property
    def box_margin_m(self) -> float:
        """E_max, metres: the growth of the training cameras' box into B+."""
        return self.parameters.e_max_m if self.parameters is not None else PRESET_E_MAX_M[self.preset]

    def volume_cells(self, bounds: dict | None = None, metric_scale: float | None = None) -> int:
        """Cells of the density volume grid these parameters imply (lens_core.lens.volume.planned_grid): the
        smallest edge of B+ cut into r_v cells, the other edges at the same spacing. Without the scene's camera
        bounds (`{"min": [x, y, z], "max": [...]}`, scene units) the least it can be: a cube, r_v^3."""
        r_v = self.volume_resolution
        if not bounds:
            return r_v**3
        margin = self.box_margin_m if metric_scale is None else self.box_margin_m / metric_scale
        edges = [float(hi) - float(lo) + 2 * margin for lo, hi in zip(bounds["min"], bounds["max"], strict=True)]
        smallest = min(edges)
        if not all(math.isfinite(edge) for edge in edges) or smallest <= 0:
            return r_v**3  # a flat box: the poses stage refuses it with its own message
        spacing = smallest / r_v
        cells = 1
        for edge in edges:
            cells *= max(1, math.ceil(edge / spacing - 1e-9))
        return cells

    def view_count(self, train_count: int) -> int:
        """The number of virtual cameras for a scene of `train_count` training frames: `n`, else
        max(1, round(ratio x train_count)) (lens_core.lens.virtual_cameras.virtual_camera_count)."""
        if self.n is not None:
            return self.n
        return max(1, int(round(self.ratio * train_count)))

    def to_core(self, train_count: int):
        """The lens_core LensConfig for a scene of `train_count` training frames (`n` becomes a ratio)."""
        from lens_core.lens.presets import lens_preset

        if self.preset is not None:
            name, values = self.preset, {}
        else:
            name = "indoor" if self.parameters.grid == "3d" else "outdoor"
            values = self.parameters.core_values()
        if self.n is not None:
            values["views_per_image"] = self.n / max(train_count, 1)  # n = round(views_per_image x train)
        elif self.ratio is not None:
            values["views_per_image"] = self.ratio
        return lens_preset(name, **values)


# ---- rendering -----------------------------------------------------------------------------------------------


class Resolution(StrictModel):
    width: StrictInt = Field(ge=1, le=HARD_MAX_RESOLUTION)
    height: StrictInt = Field(ge=1, le=HARD_MAX_RESOLUTION)


class AppearancePlan(StrictModel):
    """Which NeRF-W appearance embedding each view gets."""

    mode: Literal["interpolate", "fixed", "mean"] = Field(
        "interpolate", description="interpolate: random interpolation of two training embeddings (LENS sec. 3.4)."
    )
    embedding: StrictInt | None = Field(None, ge=0, validate_default=True, description="Training frame (fixed mode).")
    seed: StrictInt = Field(0, ge=0)

    @field_validator("embedding")
    @classmethod
    def _embedding_for_fixed(cls, value: int | None, info: ValidationInfo) -> int | None:
        if info.data.get("mode") == "fixed" and value is None:
            raise ValueError("`fixed` appearance needs `embedding`")
        if info.data.get("mode") != "fixed" and value is not None:
            raise ValueError("`embedding` applies to `fixed` appearance only")
        return value

    def to_core(self, train_ids, count: int) -> tuple:
        """One lens_core AppearanceSpec per view: LENS's random interpolation of two training embeddings
        (sec. 3.4), one fixed training appearance, or the mean of all (equal weights). PoseQueryError (a
        ValueError) when the plan does not fit the training ids."""
        import numpy as np

        from lens_core.lens.pose_query import AppearanceSpec, appearance_plan

        ids = sorted({int(i) for i in train_ids})
        if self.mode == "mean":
            return tuple(AppearanceSpec(tuple(ids), tuple([1.0 / len(ids)] * len(ids))) for _ in range(count))
        return appearance_plan(ids, count, np.random.default_rng(self.seed),
                               self.embedding if self.mode == "fixed" else None)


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

    def to_core(self):
        """(4, 4) float64 camera-to-world (lens_core.cameras conventions)."""
        import numpy as np

        from lens_core.cameras import make_pose, quaternion_to_matrix

        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=np.float64)
        return make_pose(quaternion_to_matrix(np.asarray(self.quaternion)), np.asarray(self.position))


def _det3(m: list[list[float]]) -> float:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


class RenderSpec(StrictModel):
    """Rendering views (the `render` stage): their size, appearances and the chunking of the work."""

    resolution: Resolution
    appearance: AppearancePlan = Field(default_factory=AppearancePlan)
    chunk_size: StrictInt = Field(64, ge=1, le=4096, description="Poses per render task.")

    def to_core(self, train_ids, count: int) -> tuple:
        """The appearances of `count` views as lens_core AppearanceSpecs (`AppearancePlan.to_core`); the views'
        cameras are the source's, resized to `resolution`."""
        return self.appearance.to_core(train_ids, count)


# ---- CoordiNet -----------------------------------------------------------------------------------------------


class RegressorSpec(StrictModel):
    """CoordiNet training on real + synthetic views (the `train_regressor` stage, LENS sec. 3.5)."""

    backbone: Literal["efficientnet_b0", "efficientnet_b3", "mobilenet_v3_small"] = "efficientnet_b3"
    epochs: StrictInt = Field(ge=1, le=10_000)
    batch_size: StrictInt = Field(32, ge=1, le=1024)
    synthetic_fraction: FiniteFloat = Field(0.5, ge=0, le=1, description="Share of synthetic images per batch.")
    seed: StrictInt = Field(0, ge=0)
    mode: Literal["batch", "streaming"] = Field(
        "batch", description="batch: train once every view is rendered; streaming (pipeline jobs only): start on the "
                             "real images while the farm renders, taking each render chunk once it is finalised "
                             "(same steps as batch; lens_core.regress.streaming).")
    final_share: FiniteFloat = Field(0.25, gt=0, le=1, description="streaming: share of the steps that runs on the "
                                                                   "complete dataset (the trainer waits for it).")

    def to_core(self, synthetic_frames: int, cuda: bool):
        """The lens_core RegressConfig: the "paper" preset on CUDA, else "cpu", with this backbone, epochs,
        batch size, seed and real / synthetic mix. The backbone starts from ImageNet weights where the preset's
        does and the requested backbone has them (lens_core.regress.config.backbone_overrides)."""
        from lens_core.regress.config import backbone_overrides, regress_preset

        base = regress_preset("paper" if cuda else "cpu")
        real_probability = 1.0 - self.synthetic_fraction if synthetic_frames else None
        return base.replace(
            model=backbone_overrides(base.model, self.backbone, None),
            train={"epochs": self.epochs, "batch_size": self.batch_size, "seed": self.seed,
                   "real_probability": real_probability},
        )


# ---- job requests --------------------------------------------------------------------------------------------


class NerfTrainJob(NerfSpec):
    kind: Literal["nerf_train"]
    scene_id: Id
    priority: Priority = 5


class PosesJob(PosesSpec):
    kind: Literal["poses"]
    checkpoint: JobRef = Field(description="A nerf_train (or pipeline) job, or a checkpoint URI.")
    priority: Priority = 5

    @field_validator("placement")
    @classmethod
    def _uniform_only(cls, value: str) -> str:
        if value != "uniform":
            raise ValueError("active placement needs a pipeline job: its rounds train CoordiNet on views rendered at "
                             "the pipeline's render.resolution")
        return value


class RenderJob(RenderSpec):
    kind: Literal["render"]
    checkpoint: JobRef
    poses: list[Pose] | None = Field(None, min_length=1, description="Explicit poses.")
    poses_job_id: Id | None = Field(None, validate_default=True, description="Use the output of a poses job.")
    priority: Priority = 5

    @field_validator("poses_job_id")
    @classmethod
    def _poses_or_job(cls, value: str | None, info: ValidationInfo) -> str | None:
        return _exactly_one(value, info, "poses")


class TrainRegressorJob(RegressorSpec):
    kind: Literal["train_regressor"]
    scene_id: Id = Field(description="The real scene.")
    synthetic: list[JobRef] = Field(
        default_factory=list, max_length=64, description="Synthetic datasets: render jobs or dataset manifest URIs."
    )
    priority: Priority = 5

    @field_validator("mode")
    @classmethod
    def _batch_only(cls, value: str) -> str:
        if value != "batch":
            raise ValueError("streaming needs a pipeline job: the trainer takes the chunks of the pipeline's own "
                             "render stage as they are finalised")
        return value


class PipelineJob(StrictModel):
    """Every step in order: NeRF-W training, virtual cameras, rendering, CoordiNet training."""

    kind: Literal["pipeline"]
    scene_id: Id
    nerf: NerfSpec = Field(default_factory=NerfSpec)
    poses: PosesSpec
    render: RenderSpec
    regressor: RegressorSpec
    priority: Priority = 5


JobRequest = Annotated[
    NerfTrainJob | PosesJob | RenderJob | TrainRegressorJob | PipelineJob,
    Field(discriminator="kind"),
]
"""A job request, by kind."""

JOB_REQUEST = TypeAdapter(JobRequest)
"""Validates a stored request: `JOB_REQUEST.validate_python(job.request)`."""


def nerf_spec(request: NerfTrainJob | PipelineJob) -> NerfSpec:
    """The NeRF-W part of a nerf_train or pipeline request."""
    return request.nerf if isinstance(request, PipelineJob) else request


def poses_spec(request: PosesJob | PipelineJob) -> PosesSpec:
    return request.poses if isinstance(request, PipelineJob) else request


def render_spec(request: RenderJob | PipelineJob) -> RenderSpec:
    return request.render if isinstance(request, PipelineJob) else request


def streams(request: JobRequest) -> bool:
    """Whether the job is a pipeline whose trainer streams (starts with the render stage, takes finished chunks)."""
    return isinstance(request, PipelineJob) and request.regressor.mode == "streaming"


def regressor_spec(request: TrainRegressorJob | PipelineJob) -> RegressorSpec:
    return request.regressor if isinstance(request, PipelineJob) else request
