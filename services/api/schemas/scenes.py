"""Scene schemas: the JSON form of POST /v1/scenes, and the scene records."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from services.api.schemas.common import Page, StrictModel
from services.contracts import ValidationStatus
from services.domain.specs import Uri
from services.domain.text import PrintableStr


class SceneFromUri(StrictModel):
    """Register a scene archive already in the farm's object store."""

    uri: Uri = Field(description="`s3://bucket/key` or `file:///...` inside the store.")
    name: PrintableStr | None = Field(
        None, min_length=1, max_length=200, description="Display name (default: the file name)."
    )


class Bounds(BaseModel):
    """Axis-aligned box of the training camera centres, scene units."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]


class SceneValidation(BaseModel):
    status: ValidationStatus = Field(description="pending until the validation job has run.")
    error: str | None = Field(None, description="Why the scene is invalid (file, line, problem).")
    job_id: str | None = Field(None, description="The validation job.")
    validated_at: datetime | None = None


class SceneArchive(BaseModel):
    key: str = Field(description="Object key of the stored archive.")
    kind: str = Field(description="zip or tar.")
    bytes: int
    members: int


class ScenePublic(BaseModel):
    id: str
    name: str
    format: str = Field(description="Detected format, e.g. 7scenes, cambridge, colmap, nerfstudio, llff.")
    root: str = Field(description="Scene folder (or file) inside the archive.")
    archive: SceneArchive
    source_uri: str | None = Field(None, description="Object-store URI the scene was registered from.")
    frames: int | None = Field(None, description="Frame count (after validation).")
    split_sizes: dict[str, int] | None = Field(None, description="Frames per split: train, val, test.")
    bounds: Bounds | None = None
    metric_scale: float | None = Field(None, description="Metres per scene unit, when known.")
    validation: SceneValidation
    created_at: datetime


class SceneList(Page):
    items: list[ScenePublic]
