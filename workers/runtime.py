"""What a worker process holds: the job store, the object store, the local file cache and the render caches.

`WorkerServices` is attached to the Celery app and opens everything on first use in each process (it checks the
process id), so a prefork parent never shares a database connection with its children, never imports torch and
never touches CUDA. `configure_process` sets the torch thread count and the heap thresholds once per process.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass

from sqlalchemy import select

from lens_core.heap import keep_buffers_in_heap
from services.db import Database, Scene
from services.storage import ObjectStore, open_store
from workers.files import LocalFiles
from workers.hooks import load_chunk_hook
from workers.metrics import WorkerMetrics
from workers.render_cache import RenderCache
from workers.settings import WorkerSettings


@dataclass
class _ProcessHandles:
    """Everything opened in one process."""

    pid: int
    db: Database
    store: ObjectStore
    files: LocalFiles
    renderers: RenderCache
    queries: RenderCache


def existing_scenes(db: Database, scene_ids: list[str]) -> set[str]:
    """Those of `scene_ids` the job store still holds."""
    with db.session() as session:
        return set(session.scalars(select(Scene.id).where(Scene.id.in_(scene_ids))))


class WorkerServices:
    """Per-process handles of a worker, opened lazily."""

    def __init__(self, settings: WorkerSettings) -> None:
        self.settings = settings
        self.metrics = WorkerMetrics()
        """This worker's Prometheus metrics (per process in a prefork pool: see `workers.metrics`)."""
        self.chunk_hook = load_chunk_hook(settings)
        """The test seam of `workers.hooks`, run at the two points of a render chunk below."""
        self._handles: _ProcessHandles | None = None

    def before_chunk(self, job_id: str, chunk_index: int) -> None:
        """The hook, once the chunk is claimed and before it renders."""
        self.chunk_hook(job_id, chunk_index, "claimed")

    def before_chunk_end(self, job_id: str, chunk_index: int) -> None:
        """The hook, once the chunk's views are stored and before it is finalised."""
        self.chunk_hook(job_id, chunk_index, "rendered")

    def _open(self) -> _ProcessHandles:
        if self._handles is not None and self._handles.pid == os.getpid():
            return self._handles
        configure_process(self.settings)
        settings = self.settings
        store = open_store(settings.resolved_storage_url, settings.s3_endpoint_url, settings.s3_region)
        db = Database(settings.resolved_database_url)
        files = LocalFiles(store, settings.resolved_cache_dir, settings.archive_limits,
                           max_scene_bytes=settings.scene_cache_max_bytes, min_idle_s=settings.scene_cache_min_idle_s,
                           existing_scenes=lambda ids: existing_scenes(db, ids))
        self._handles = _ProcessHandles(
            pid=os.getpid(),
            db=db,
            store=store,
            files=files,
            renderers=RenderCache(settings.checkpoint_cache_size, self._load_renderer),
            queries=RenderCache(4, self._load_query),
        )
        return self._handles

    @property
    def db(self) -> Database:
        return self._open().db

    @property
    def store(self) -> ObjectStore:
        return self._open().store

    @property
    def files(self) -> LocalFiles:
        return self._open().files

    @property
    def renderers(self) -> RenderCache:
        """NerfRenderer per checkpoint prefix (`jobs/{id}/checkpoint/`), least recently used dropped first."""
        return self._open().renderers

    @property
    def queries(self) -> RenderCache:
        """PoseQuery per render query key."""
        return self._open().queries

    def _load_renderer(self, checkpoint_prefix: str):
        from lens_core.nerf.checkpoint import load_checkpoint
        from lens_core.nerf.view_renderer import NerfRenderer, default_chunk_rays, default_device

        folder = self.files.fetch_prefix(checkpoint_prefix)
        device = default_device()
        loaded = load_checkpoint(folder, device=device, occupancy=self.settings.render_occupancy)
        chunk = self.settings.render_chunk_rays or default_chunk_rays(device)
        return NerfRenderer(loaded.model, loaded.bounds, chunk=chunk, device=device)

    def _load_query(self, key: str):
        from lens_core.lens.pose_query import PoseQuery

        return PoseQuery.load(self.files.fetch(key))

    def close(self) -> None:
        if self._handles is not None and self._handles.pid == os.getpid():
            self._handles.db.dispose()
        self._handles = None


def configure_process(settings: WorkerSettings) -> None:
    """Once per process: torch uses `settings.torch_threads` threads (1 when several processes share a machine),
    and large buffers stay in the heap where `settings.keep_buffers_in_heap` asks for it."""
    if settings.keep_buffers_in_heap:
        keep_buffers_in_heap()
    os.environ.setdefault("OMP_NUM_THREADS", str(settings.torch_threads))
    import torch

    torch.set_num_threads(settings.torch_threads)


def process_name(node_name: str | None) -> str:
    """Who is doing a piece of work: the Celery node name (or the host) and the process id."""
    return f"{node_name or socket.gethostname()}/{os.getpid()}"
