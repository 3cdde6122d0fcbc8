"""Worker settings: the farm's `LENS_*` settings plus the knobs only workers read. Bad values fail at start.

`WorkerSettings` extends `services.settings.Settings`, so the database, storage and broker come from the same
variables the API reads (`LENS_DATABASE_URL`, `LENS_STORAGE_URL`, `LENS_BROKER_URL`, `LENS_BROKER_KEY_PREFIX`, ...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, PositiveFloat, model_validator

from services.domain.vocabulary import Stage
from services.settings import Settings


class WorkerSettings(Settings):
    """Every knob of a worker process. Each field is the environment variable `LENS_<NAME>`."""

    visibility_timeout_s: int = Field(6 * 3600, ge=60)
    """Seconds before Redis hands an unacknowledged task to another worker; well above the longest chunk."""
    chunk_max_attempts: int = Field(3, ge=1, le=100)
    """A render chunk started this many times without finishing fails its job, naming the chunk; so does a stage
    whose lease lapsed (its worker lost) after it was started this many times (`jobs.attempts`)."""
    task_max_retries: int = Field(3, ge=0, le=100)
    """Retries of a task after a transient error (storage or database unreachable) before its job fails."""
    retry_delay_s: float = Field(2.0, ge=0)
    """Delay before such a retry, seconds (doubled on each retry)."""
    dependency_poll_s: float = Field(5.0, gt=0)
    """How often a job waiting for the jobs it depends on checks them again, seconds."""
    checkpoint_cache_size: int = Field(2, ge=1, le=64)
    """NeRF checkpoints each worker process keeps loaded (least recently used dropped first)."""
    cache_dir: Path | None = None
    """Folder for downloaded scenes, checkpoints and datasets; None means `<data_dir>/worker-cache`."""
    scene_cache_max_bytes: int = Field(64 * 1024**3, ge=1024)
    """Most bytes of extracted scenes a worker machine keeps in its cache (`workers.files`): past it the least
    recently used scenes are dropped. At least LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES (checked at start: a scene the API
    accepts must fit); the default is twice that default."""
    scene_cache_min_idle_s: float = Field(600.0, ge=0)
    """A cached scene used within this many seconds is not dropped to make room (a task may still read it)."""
    torch_threads: int = Field(1, ge=1, le=256)
    """torch threads per worker process (concurrent torch processes each use one; DESIGN.md)."""
    heartbeat_interval_s: float = Field(5.0, gt=0)
    """How often the heartbeat file is touched, seconds."""
    heartbeat_max_age_s: float = Field(60.0, gt=0)
    """`lens worker --healthcheck` fails when the heartbeat file is older than this, seconds."""
    cancel_check_interval_s: float = Field(1.0, ge=0)
    """Least time between two cancellation checks of a long step (NeRF-W and CoordiNet training, the density
    volume and the camera placement of the poses stage), seconds."""
    render_chunk_rays: int | None = Field(None, ge=64)
    """Rays per forward pass when rendering (bounds GPU memory); None: 1024 on the CPU, 8192 on CUDA
    (`lens_core.nerf.view_renderer.default_chunk_rays`)."""
    render_occupancy: Literal["trained", "density_grid"] = "trained"
    """Empty-space skipping of the render workers: the occupancy grid the NeRF-W was trained with, or the density
    grid its nerf_train stage stored with the checkpoint (lens_core.nerf.checkpoint.load_checkpoint;
    bench/density_grid.py: 8-31 % slower for +0.1-0.2 dB)."""
    keep_buffers_in_heap: bool = True
    """Raise glibc's mmap and trim thresholds in each worker process (`lens_core.heap`): torch's render buffers
    stay in the heap instead of being page-faulted in again on every forward pass."""
    chunk_lease_s: float = Field(120.0, gt=0)
    """Lease of a claimed render chunk, seconds. Its worker renews it every quarter of this while the process
    lives (`workers.leases`); a chunk whose lease expired lost its worker, and the reconciler hands it on."""
    stage_lease_s: float = Field(120.0, gt=0)
    """Lease of a running stage (NeRF-W training, the poses plan, CoordiNet training, a render plan, a scene's
    validation), seconds: its worker renews it every quarter of this while the process lives (`workers.leases`);
    a stage whose lease lapsed lost its worker, and the reconciler sends it again (up to `chunk_max_attempts`
    starts), where NeRF-W and CoordiNet training resume from their last periodic checkpoint."""
    stage_wall_time_s: float = Field(24 * 3600.0, gt=0)
    """Wall-time limit of every stage, seconds, counted from the stage's first start (re-sends included): a stage
    still running past it fails its job with `wall_time_exceeded`. The worker stops at its next cancellation
    check; the reconciler fails a stage that is still running a lease after its limit."""
    stage_wall_time_limits: dict[Stage, PositiveFloat] = Field(default_factory=dict)
    """Per-stage wall-time limits overriding `stage_wall_time_s`, seconds, as JSON:
    `LENS_STAGE_WALL_TIME_LIMITS='{"nerf_train": 86400, "poses": 3600}'` (keys: the stage names)."""
    nerf_checkpoint_every: int = Field(1000, ge=1)
    """NeRF-W training steps between two resume checkpoints, which the worker stores under
    `jobs/{id}/resume/nerf_train/` (a re-sent stage continues from the last one; removed once the stage is done)."""
    regressor_checkpoint_every: int = Field(1, ge=1)
    """CoordiNet epochs between two resume checkpoints (`jobs/{id}/resume/train_regressor/`, as for NeRF-W)."""
    reconcile_interval_s: float = Field(30.0, ge=0)
    """How often the reconciler in each worker consuming `cpu` re-sends lost work, seconds; 0 turns it off."""
    reconcile_grace_s: float = Field(30.0, ge=0)
    """Work that has had no message in the broker for this long since it was last sent is sent again, seconds."""
    gc_interval_s: float = Field(600.0, ge=0)
    """How often the reconciler collects garbage in the object store (orphaned uploads, `.tmp-*` files), seconds;
    0 turns it off."""
    gc_grace_s: float = Field(3600.0, ge=60)
    """Age past which an uploaded archive with no scene row (an upload that failed or whose API died between the
    store and the job store) and a `.tmp-*` partial write (a killed writer's) are removed, seconds; well above the
    longest upload."""
    metrics_port: int = Field(0, ge=0, le=65535)
    """Port of this worker's Prometheus metrics (`workers.metrics`; `lens worker --metrics-port`); 0 turns them
    off. Workers on one host each need their own."""
    metrics_addr: str = "0.0.0.0"
    """Address the metrics port listens on (`127.0.0.1` to keep it on the host)."""
    chunk_hook: str = Field("", pattern=r"^$|^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
    """Test seam (`workers.hooks`): `module:factory` of a hook run before each render chunk, which a test harness
    installs; empty in production, and refused unless LENS_ENV=development."""
    fault_injection: str = ""
    """Rules for the fault-injection hook that tests/faults installs through `chunk_hook`
    (`ACTION:JOB_ID:CHUNK_INDEX,...`); read by that hook only, and refused here unless LENS_ENV=development."""

    @model_validator(mode="after")
    def _scene_cache_holds_a_scene(self) -> WorkerSettings:
        if self.scene_cache_max_bytes < self.max_archive_uncompressed_bytes:
            raise ValueError(f"LENS_SCENE_CACHE_MAX_BYTES ({self.scene_cache_max_bytes}) is below "
                             f"LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES ({self.max_archive_uncompressed_bytes}): a scene "
                             "the API accepts would not fit in the worker's scene cache")
        return self

    @model_validator(mode="after")
    def _test_seams_only_in_development(self) -> WorkerSettings:
        if self.env != "development":
            if self.fault_injection.strip():
                raise ValueError("LENS_FAULT_INJECTION: fault injection is for tests; it is refused unless "
                                 "LENS_ENV=development")
            if self.chunk_hook:
                raise ValueError("LENS_CHUNK_HOOK: test hooks are for tests; they are refused unless "
                                 "LENS_ENV=development")
        return self

    def wall_time_s(self, stage: Stage | str) -> float:
        """The wall-time limit of `stage`, seconds: its own in `stage_wall_time_limits`, else `stage_wall_time_s`."""
        return self.stage_wall_time_limits.get(Stage(stage), self.stage_wall_time_s)

    @property
    def resolved_cache_dir(self) -> Path:
        """The local cache folder, the default filled in."""
        return (self.cache_dir or self.data_dir / "worker-cache").resolve()


def load_worker_settings() -> WorkerSettings:
    """Read the worker settings from the environment; a bad value raises pydantic's ValidationError naming it."""
    return WorkerSettings()
