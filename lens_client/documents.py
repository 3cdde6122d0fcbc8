"""The stage documents the client reads from a farm's object store, typed (pydantic 2).

- `RegressorMetrics`: `jobs/{id}/metrics.json` of a train_regressor or pipeline job (`lens farm compare`);
- `ChunkReport`: `jobs/{id}/render/chunks/{index}.json`, one render chunk's timings (bench/farm_scaling.py).

The farm writes them with `services.domain.documents`; the client may not import the server, so these are its
own small models of the fields it reads (the rest of a document is ignored, and so is whatever a newer farm adds),
parsed once where the bytes arrive (`from_json`) and read by attribute afterwards. A document without a `version`
reads as version 1, as on the server.
`tests/client/test_client_documents.py` parses documents the domain package wrote into these models, so the two
cannot drift apart.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Document(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    version: int = Field(1, ge=1, description="Document version; files without one are version 1.")

    @classmethod
    def from_json(cls, data: bytes | str):
        """Parse a stored document; pydantic.ValidationError (a ValueError) naming the field that does not fit."""
        return cls.model_validate_json(data)


class RegressorMetrics(_Document):
    """What the client reads of metrics.json: the training data's mix and the test-split errors."""

    job_id: str
    real_frames: int = Field(ge=0, description="Real training frames.")
    synthetic_frames: int = Field(ge=0, description="Synthetic (rendered) training frames.")
    frames: int = Field(0, ge=0, description="Test frames evaluated (0: none).")
    median_translation_m: float | None = None
    median_rotation_deg: float | None = None
    translation_m: list[float] | None = Field(None, description="Per-frame position errors; absent without test "
                                                                "frames.")
    rotation_deg: list[float] | None = Field(None, description="Per-frame rotation errors (degrees); absent "
                                                               "without test frames.")

    @property
    def synthetic_ratio(self) -> float:
        """Synthetic training frames per real training frame (0: real only; no real frame counts as one)."""
        return self.synthetic_frames / max(self.real_frames, 1)

    @property
    def has_test_errors(self) -> bool:
        """Whether per-frame test errors were recorded."""
        return bool(self.translation_m) and self.rotation_deg is not None


class ChunkReport(_Document):
    """What the client reads of a render chunk report: its worker and where its time went. Instants are epoch
    seconds: the task sent (`sent_at`, None when its header was missing), the task running (`task_started_at`),
    the chunk claimed and rendering (`began_at`), its last view stored (`views_done_at`). Durations are seconds:
    rendering, storing the views, and bookkeeping (lease, progress and cancel checks)."""

    job_id: str
    index: int = Field(ge=0, description="The chunk's index in the job's render ledger.")
    worker: str = Field(description="The Celery worker (`name@host`).")
    sent_at: float | None
    task_started_at: float
    began_at: float
    views_done_at: float
    render_s: float
    store_s: float
    bookkeeping_s: float

    @property
    def worker_name(self) -> str:
        """The worker's name without its host (`gpu1` of `gpu1@host`)."""
        return self.worker.split("@")[0]
