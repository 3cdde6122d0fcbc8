"""Farm settings, read once from the environment (`LENS_` prefix). Bad values fail at start, naming the variable.

The API, the CLI and the workers all read this one `Settings` class. Defaults run the farm embedded: a SQLite
file and a local storage folder under `LENS_DATA_DIR`, Redis on localhost.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.archives import ArchiveLimits

DEFAULT_SECRET = "lens-development-secret-do-not-use-in-production"
"""The development secret; production refuses to start with it."""
MIN_PRODUCTION_SECRET_LENGTH = 32


class Settings(BaseSettings):
    """Every knob of the API and its helpers. Each field is the environment variable `LENS_<NAME>`."""

    # Only the environment (no .env file); errors never echo the values, which hold secrets.
    model_config = SettingsConfigDict(env_prefix="LENS_", extra="ignore", frozen=True, hide_input_in_errors=True)

    env: Literal["development", "production"] = "development"
    """`production` refuses defaults that are only safe on a developer's machine (the secret)."""
    data_dir: Path = Path("lens_data")
    """Folder for the embedded defaults: the SQLite file and the local object store."""
    database_url: str = ""
    """SQLAlchemy URL of the job store; empty means `sqlite:///<data_dir>/lens.db`."""
    storage_url: str = ""
    """`file:///folder` (local store) or `s3://bucket/prefix`; empty means `file://<data_dir>/storage`."""
    s3_endpoint_url: str | None = None
    """Endpoint of an S3-compatible server (MinIO, Ceph, moto); None for AWS itself."""
    s3_region: str = "us-east-1"
    """Region used to sign S3 requests."""
    presign_expiry_s: int = Field(3600, ge=1, le=7 * 24 * 3600)
    """Lifetime of presigned artifact URLs, seconds."""
    events_poll_s: float = Field(0.5, gt=0, le=60)
    """How often a job's event stream (`GET /v1/jobs/{id}/events`) reads the job store, seconds."""
    events_heartbeat_s: float = Field(15.0, gt=0, le=300)
    """Silence after which the event stream sends a keep-alive comment (proxies close idle streams), seconds."""
    broker_url: str = "redis://127.0.0.1:6379/0"
    """Celery broker (Redis URL)."""
    broker_key_prefix: str = ""
    """Prefix of every Redis key the farm's queues use, to share one Redis between farms (workers must match)."""
    broker_timeout_s: float = Field(2.0, gt=0)
    """How long a send to the broker may wait for a connection before the API answers 503."""
    dispatch_retry_s: float = Field(5.0, gt=0, le=3600)
    """First wait before the reconciler sends again a task the broker could not take (the dispatch outbox),
    seconds; doubled after each failed send, up to `dispatch_retry_max_s`."""
    dispatch_retry_max_s: float = Field(300.0, gt=0, le=86400)
    """Longest wait between two sends of one outbox record, seconds."""
    migrate_on_start: bool = True
    """Upgrade the job store's schema when the API starts (the embedded default). Deployments that run
    `lens admin migrate` as a one-shot step first set false: the API then refuses to start on an older schema."""
    api_threads: int = Field(4, ge=1, le=256)
    """Threads running the API's blocking handlers (database and broker calls), per process."""
    api_switch_interval_ms: float = Field(0.1, ge=0.05, le=100)
    """Python's thread switch interval in the API process (`sys.setswitchinterval`), milliseconds: how long a
    thread holding the GIL keeps it while another waits. A localize request's thread waits for the GIL after each
    model run, behind the event loop and the other requests' threads; a shorter interval bounds that wait. Python's
    own is 5; bench/localize_http.py times both (with 8 clients on 2 cores, 0.1 served 327 images/s at p99 39 ms
    where 5 served 267 at p99 51)."""
    api_key_cache_s: float = Field(2.0, ge=0, le=300)
    """Seconds an API process trusts a key the job store confirmed, without asking again (0: ask on every
    request). A revoked key stops working within this time."""
    secret_key: SecretStr = SecretStr(DEFAULT_SECRET)
    """Key of the HMAC that hashes API keys; changing it invalidates every key."""
    max_request_bytes: int = Field(8 * 1024**2, ge=1024)
    """Largest JSON request body (413 above)."""
    max_upload_bytes: int = Field(4 * 1024**3, ge=1024)
    """Largest scene archive upload, bytes (413 above)."""
    max_archive_members: int = Field(200_000, ge=1)
    """Most members a scene archive may hold."""
    max_archive_uncompressed_bytes: int = Field(32 * 1024**3, ge=1024)
    """Largest total uncompressed size of a scene archive (decompression-bomb limit, 413 above)."""
    max_compression_ratio: float = Field(200.0, gt=1)
    """Largest uncompressed / compressed size of one zip member (decompression-bomb limit)."""
    max_image_pixels: int = Field(50_000_000, ge=1)
    """Largest width x height of any image in a scene (decompression-bomb limit)."""
    max_array_bytes: int = Field(1024**3, ge=1024)
    """Largest array in a scene's `.npy` or `.npz` files, read from the array's header before it is loaded (422
    above; 413 when the archive's total is what is over)."""
    max_poses: int = Field(100_000, ge=1)
    """Most views in one job: the poses of a render job, and the virtual cameras a poses or pipeline job asks
    for (`n`, or `ratio` x the scene's training frames once the scene is validated)."""
    max_nerf_steps: int = Field(300_000, ge=1)
    """Most NeRF-W training steps in one job: its `steps`, else its preset's (paper 300,000, fast 20,000). The
    default is the paper preset's count, nerf_pl's NeRF-W schedule (the longest run the farm is meant for, about a
    day on one GPU); the schema's own bound, 10^7 steps, would hold a GPU for about a month."""
    max_r_v: int = Field(256, ge=8)
    """Largest density volume resolution r_v of a poses or pipeline job (LENS sec. 3.2: the volume's smallest
    edge is cut into r_v cells, so a cube queries the field at r_v^3 points). The paper's presets use 128 (2.1
    million queries); the default 256 allows twice that resolution (16.8 million), the schema's 1024 would be
    1.07 billion (hours on a CPU)."""
    max_volume_cells: int = Field(64 * 1024**2, ge=512)
    """Most cells in the density volume grid a poses or pipeline job implies (422 naming r_v above): the grid
    cuts the smallest edge of B+ into r_v cells and the other edges at the same spacing, so an elongated scene
    holds r_v^3 x (its edge ratios) cells. Checked at job creation from r_v alone (r_v^3, a cube) and, once the
    scene is validated, from its camera bounds and E_max. The default 2^26 (67 million, 256 MiB of float32
    densities) fits a cube at r_v = 256 (16.8 million) with a box four times longer than it is wide."""
    max_regressor_epochs: int = Field(300, ge=1)
    """Most CoordiNet training epochs in one job: three times the paper preset's 100 (the CPU preset trains 30);
    the schema's own bound, 10,000, is a GPU busy for weeks."""
    max_resolution: int = Field(4096, ge=16)
    """Largest render width or height, pixels."""
    localize_max_images: int = Field(64, ge=1, le=1024)
    """Most images in one POST /v1/regressors/{job_id}/localize request (422 above)."""
    localize_max_image_bytes: int = Field(16 * 1024**2, ge=1024)
    """Largest encoded image sent to localize, bytes (422 above)."""
    localize_max_image_pixels: int = Field(25_000_000, ge=1)
    """Largest width x height of an image sent to localize (decompression-bomb limit, 422 above)."""
    localize_max_request_bytes: int = Field(128 * 1024**2, ge=1024)
    """Largest localize request body, all images together (413 above)."""
    localize_model_cache: int = Field(4, ge=1, le=1024)
    """Exported regressors (ONNX Runtime sessions) an API process keeps in memory, least recently used dropped."""
    localize_threads: int = Field(1, ge=1, le=64)
    """Threads ONNX Runtime uses inside one model run (intra-op); runs of different requests go in parallel."""

    quota_running_jobs: int = Field(32, ge=1, le=1_000_000)
    """Per owner: a job submitted while the owner already has this many jobs running is refused (429, quota
    `running_jobs`). Checked at submission; the workers do not hold back jobs already queued."""
    quota_queued_jobs: int = Field(1000, ge=1, le=10_000_000)
    """Per owner: a job submitted while the owner already has this many jobs queued is refused (429, quota
    `queued_jobs`). Scene validation jobs count toward neither job quota."""
    quota_stored_bytes: int = Field(1024**4, ge=1024)
    """Per owner: bytes the job store records for the owner (scene archives plus each job's artifacts, counted when
    its stages end). A scene upload that would pass it, or a job submitted once it is reached, is refused (429,
    quota `stored_bytes`); deleting scenes frees room. Default 1 TiB."""
    quota_retry_after_s: int = Field(30, ge=1, le=86_400)
    """The `Retry-After` (seconds) of a 429 past a quota."""

    @field_validator("database_url", "storage_url", "broker_url")
    @classmethod
    def _strip(cls, value: str) -> str:
        return value.strip()

    @model_validator(mode="after")
    def _check_production(self) -> Settings:
        if self.env == "production":
            secret = self.secret_key.get_secret_value().strip()
            if secret == DEFAULT_SECRET or len(secret) < MIN_PRODUCTION_SECRET_LENGTH:
                raise ValueError(
                    "LENS_SECRET_KEY: production needs a secret of at least "
                    f"{MIN_PRODUCTION_SECRET_LENGTH} characters that is not the development default"
                )
        if not (self.storage_url == "" or self.storage_url.startswith(("file://", "s3://"))):
            raise ValueError(
                f"LENS_STORAGE_URL: expected file:///folder or s3://bucket/prefix, got {self.storage_url!r}"
            )
        if self.dispatch_retry_max_s < self.dispatch_retry_s:
            raise ValueError(f"LENS_DISPATCH_RETRY_MAX_S ({self.dispatch_retry_max_s:g}) is below "
                             f"LENS_DISPATCH_RETRY_S ({self.dispatch_retry_s:g})")
        return self

    def dispatch_retry_delay_s(self, failures: int) -> float:
        """The wait before the next send of an outbox record that failed `failures` times (1, 2, ...)."""
        return min(self.dispatch_retry_max_s, self.dispatch_retry_s * 2 ** max(0, min(failures - 1, 30)))

    @property
    def resolved_database_url(self) -> str:
        """The job store URL, the SQLite default filled in."""
        return self.database_url or f"sqlite:///{(self.data_dir / 'lens.db').resolve()}"

    @property
    def resolved_storage_url(self) -> str:
        """The object store URL, the local default filled in."""
        return self.storage_url or (self.data_dir / "storage").resolve().as_uri()

    @property
    def archive_limits(self) -> ArchiveLimits:
        """Limits of a scene archive: checked by the API on upload, applied again while a worker extracts it."""
        return ArchiveLimits(
            max_members=self.max_archive_members,
            max_uncompressed_bytes=self.max_archive_uncompressed_bytes,
            max_compression_ratio=self.max_compression_ratio,
            max_image_pixels=self.max_image_pixels,
            max_array_bytes=self.max_array_bytes,
        )


def load_settings() -> Settings:
    """Read the settings from the environment; a bad value raises pydantic's ValidationError naming it."""
    return Settings()
