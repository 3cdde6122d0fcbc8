"""What stages hand each other through the object store, as typed, versioned documents.

- `DatasetManifest`: the metadata of `jobs/{id}/dataset.json` (written by `lens.finalize_render`, read by
  `lens.train_regressor`): the rendered views and the real scene's splits.
- `RegressorMetrics`: `jobs/{id}/metrics.json` (written by `lens.train_regressor`): test-split errors, the data
  used and the per-epoch history.
- `ChunkReport`: `jobs/{id}/render/chunks/{index}.json` (written by each `lens.render_chunk`): its timings.
- `FinalisedChunk` and `DatasetVersion`: a streaming pipeline's growing dataset (written by `lens.render_chunk` as
  each chunk is finalised, read by the streaming trainer): one chunk's views, and the chunks of one version.

Each has a `version`; a file written before documents carried one reads as version 1. Unknown fields are
ignored on read, so a reader accepts a newer writer's additions. `to_json()` writes the same JSON as the dicts
these documents replaced, plus `version`.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Document(BaseModel):
    """A JSON document one stage writes and another reads."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    version: int = Field(1, ge=1, description="Document version; files without one are version 1.")

    def to_json(self, indent: int | None = None) -> bytes:
        return self.model_dump_json(indent=indent).encode()

    @classmethod
    def from_json(cls, data: bytes | str):
        """Parse a stored document (pydantic.ValidationError, a ValueError, when it does not fit)."""
        return cls.model_validate_json(data)


# ---- dataset manifest ----------------------------------------------------------------------------------------

DATASET_FORMAT = "lens-dataset"


class SyntheticFrame(BaseModel):
    key: str = Field(description="Object key of the rendered view (PNG).")
    name: str = Field(description="Image name of the view (e.g. virtual/000000.png).")
    c2w: list[list[float]] = Field(description="(4, 4) camera-to-world, OpenCV axes.")


class SyntheticViews(BaseModel):
    count: int = Field(ge=0, description="Rendered views.")
    transforms_key: str = Field(description="nerfstudio transforms.json of the views.")
    cambridge_key: str = Field(description="Cambridge-style virtual_poses.txt of the views.")
    render_query_key: str = Field(description="The pose query that was rendered.")
    frames: list[SyntheticFrame]


class RealFrame(BaseModel):
    name: str
    c2w: list[list[float]] = Field(description="(4, 4) camera-to-world, OpenCV axes.")


class RealScene(BaseModel):
    scene_id: str
    archive_key: str
    format: str
    metric_scale: float | None
    splits: dict[str, list[RealFrame]] = Field(description="train / val / test frames of the real scene.")


class DatasetManifest(Document):
    """The dataset manifest's metadata: a LENS synthetic dataset and the real scene it extends."""

    format: Literal["lens-dataset"] = DATASET_FORMAT
    version: int = Field(1, ge=1)
    job_id: str
    scene_name: str
    metric_scale: float | None
    synthetic: SyntheticViews
    real: RealScene | None = Field(None, description="None when the render job had no scene.")

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any]) -> DatasetManifest:
        """The dataset metadata of a manifest document (`services.storage.manifest.read_manifest`)."""
        return cls.model_validate(manifest.get("metadata", {}) if isinstance(manifest, dict) else manifest)


# ---- a streaming dataset -------------------------------------------------------------------------------------


class FinalisedChunk(Document):
    """The metadata of `jobs/{id}/dataset/chunks/{index}.json`, the manifest of one chunk's views (their keys,
    sizes and sha256, listed after every view was stored)."""

    job_id: str
    index: int = Field(ge=0)
    first_pose: int = Field(ge=0)
    pose_count: int = Field(ge=1)


class VersionedChunkRef(BaseModel):
    index: int = Field(ge=0)
    first_pose: int = Field(ge=0)
    pose_count: int = Field(ge=1)
    version: int = Field(ge=1, description="The dataset version that first listed the chunk.")
    manifest_key: str = Field(description="Its FinalisedChunk manifest.")


class DatasetVersion(Document):
    """`jobs/{id}/dataset/versions/{v}.json`: every chunk finalised up to dataset version v (cumulative, so the
    newest version alone says what exists; a version written late says the same as one written on time)."""

    job_id: str
    dataset_version: int = Field(ge=1)
    planned_chunks: int = Field(ge=1, description="Chunks in the render ledger.")
    planned_views: int = Field(ge=1)
    chunks: list[VersionedChunkRef]

    @property
    def complete(self) -> bool:
        return len(self.chunks) == self.planned_chunks


# ---- regressor metrics ---------------------------------------------------------------------------------------


class TrainingTimeline(BaseModel):
    """When a train_regressor stage's milestones happened (epoch seconds), batch or streaming alike."""

    mode: Literal["batch", "streaming"]
    started_at: float = Field(description="The trainer started (this attempt).")
    first_checkpoint_at: float | None = Field(description="The first usable regressor checkpoint (an epoch's "
                                                          "weights, config and pose normalisation) was stored.")
    last_view_at: float | None = Field(description="The last rendered view of the job's dataset was finalised.")
    finished_at: float = Field(description="The final checkpoint, its export and plots were stored.")
    dataset_versions: list[int] = Field(default_factory=list, description="Streaming: the versions taken, in order.")


class RegressorMetrics(Document):
    """metrics.json: test-split errors (metres, degrees), the data used and the per-epoch history."""

    job_id: str
    scene_id: str | None
    split: str = Field(description="The real scene's split the errors are measured on.")
    metric: bool = Field(description="Whether the scene has a metric scale (errors in metres).")
    real_frames: int = Field(ge=0, description="Real training frames.")
    synthetic_frames: int = Field(ge=0, description="Synthetic training frames.")
    synthetic_datasets: list[str] = Field(description="Dataset manifest keys of the synthetic data.")
    backbone: str
    image_size: list[int] = Field(description="(height, width) of the regressor's input.")
    epochs: int = Field(ge=0, description="Epochs trained.")
    train_seconds: float
    history: list[dict[str, Any]] = Field(description="lens_core.regress EpochRecord of each epoch.")
    frames: int = Field(0, ge=0, description="Test frames evaluated (0: none).")
    median_translation_m: float | None = None
    median_rotation_deg: float | None = None
    translation_m: list[float] | None = Field(None, description="Per-frame errors; absent without test frames.")
    rotation_deg: list[float] | None = Field(None, description="Per-frame errors; absent without test frames.")
    timeline: TrainingTimeline | None = Field(None, description="Milestones of the stage (absent in older files).")

    def to_json(self, indent: int | None = 2) -> bytes:
        absent = {name for name in ("translation_m", "rotation_deg", "timeline") if getattr(self, name) is None}
        return self.model_dump_json(indent=indent, exclude=absent).encode()


# ---- render chunk reports ------------------------------------------------------------------------------------


class ChunkReport(Document):
    """One render chunk attempt: what it rendered and where its time went (epoch seconds, durations in s)."""

    job_id: str
    index: int = Field(ge=0)
    worker: str
    attempt: int = Field(ge=1)
    first_pose: int = Field(ge=0)
    pose_count: int = Field(ge=0)
    rendered: int = Field(ge=0, description="Views rendered by this attempt.")
    skipped: int = Field(ge=0, description="Views already stored (by an earlier attempt).")
    sent_at: float | None = Field(description="When the task was sent (None: the header was missing).")
    task_started_at: float
    began_at: float
    views_done_at: float
    load_s: float = Field(description="Loading the pose query and the renderer.")
    render_s: float
    store_s: float
    bookkeeping_s: float = Field(description="Lease, progress and cancel checks.")
