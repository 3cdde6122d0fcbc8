"""The streaming trainer's view of a growing dataset: the render chunks a streaming pipeline has finalised.

`lens.render_chunk` publishes each chunk once its views are stored (workers.tasks.render): the manifest of its views
(`jobs/{id}/dataset/chunks/{index}.json`, with their sha256) and, after the chunk succeeded in the ledger, the
cumulative chunk list of the dataset version it was given (`jobs/{id}/dataset/versions/{v}.json`). `ChunkStream`
(a lens_core.regress.streaming.SyntheticStream) reads the newest list at each poll and hands out the chunks it has
not taken yet, each as a lens_core Scene. It reads nothing else: a chunk that is still rendering, or whose worker
died before finalising it, is in no list, so its views (some stored, some not) are never fetched; a chunk finalised
twice (re-rendered after a lost worker, a redelivered message) has one version and is taken once, by index. Each
view is checked against the sha256 its manifest lists before it is used.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pydantic import ValidationError

from services.domain.documents import DatasetVersion, FinalisedChunk, VersionedChunkRef
from services.domain.vocabulary import ErrorReason, JobState, Stage
from services.storage import ObjectNotFound
from services.storage.keys import dataset_versions_prefix, job_prefix, render_query_key, view_key
from services.storage.manifest import read_manifest
from workers import jobstate
from workers.base import JobContext, JobFailure

if TYPE_CHECKING:
    from lens_core.lens.pose_query import PoseQuery

STREAM_FILE = "stream-chunk-{index:06d}.json"
"""The local nerfstudio transforms of one taken chunk, beside the cached views (file paths `views/...`)."""


@dataclass
class ChunkStream:
    """The finalised chunks of the job's render stage, taken in the order of their dataset versions."""

    ctx: JobContext
    final_share: float
    poll_s: float
    planned_frames: int = 0
    planned_chunks: int = 0
    version: int = 0
    """The newest dataset version read."""
    taken: dict[int, int] = field(default_factory=dict)
    """Chunk index -> its views, for every chunk handed out."""
    versions: list[int] = field(default_factory=list)
    """Each dataset version that brought chunks, in the order taken."""
    query: PoseQuery | None = None
    """The job's render query (lens_core PoseQuery: every view's pose and camera), read once."""

    @classmethod
    def open(cls, ctx: JobContext, final_share: float, poll_s: float) -> ChunkStream:
        """The stream of the job's render ledger (written by `lens.plan_render` before it sent the trainer)."""
        with ctx.session() as session:
            size = jobstate.ledger_size(session, ctx.job_id)
        if size.chunks == 0:
            raise JobFailure(ErrorReason.input_missing, "streaming: the render stage has no ledger yet")
        from lens_core.lens.pose_query import PoseQuery

        query = PoseQuery.from_dict(json.loads(ctx.store.get_bytes(render_query_key(ctx.job_id))))
        return cls(ctx, final_share, poll_s, size.views, size.chunks, query=query)

    def poll(self):
        """The chunks of the newest dataset version not taken yet; complete once every chunk is taken and the
        render stage has succeeded (its dataset manifest is written, so the job can end after the trainer)."""
        from lens_core.regress.streaming import StreamUpdate

        scenes = []
        latest = self.newest_version()
        if latest is not None and latest.dataset_version > self.version:
            self.version = latest.dataset_version
            fresh = [ref for ref in latest.chunks if ref.index not in self.taken]
            scenes = [self.take(ref) for ref in fresh]
            if fresh:
                self.versions.append(self.version)
        return StreamUpdate(tuple(scenes), self.complete(), self.version)

    def wait(self) -> None:
        time.sleep(self.poll_s)

    def complete(self) -> bool:
        if len(self.taken) < self.planned_chunks:
            return False
        with self.ctx.session() as session:
            return jobstate.stage_state(session, self.ctx.job_id, Stage.render) == JobState.succeeded

    def newest_version(self) -> DatasetVersion | None:
        store = self.ctx.store
        keys = sorted(info.key for info in store.list(dataset_versions_prefix(self.ctx.job_id)))
        if not keys:
            return None
        try:
            return DatasetVersion.from_json(store.get_bytes(keys[-1]))
        except (ValidationError, ValueError):
            raise JobFailure(ErrorReason.invalid_input, f"{keys[-1]}: not a dataset version document") from None

    def take(self, ref: VersionedChunkRef):
        """The chunk as a Scene of its views, each checked against its manifest's sha256."""
        from lens_core.datasets import load_scene
        from lens_core.datasets.nerfstudio import write_transforms_json

        store, files, job_id = self.ctx.store, self.ctx.services.files, self.ctx.job_id
        try:
            manifest = read_manifest(store, ref.manifest_key)
            chunk = FinalisedChunk.model_validate(manifest.get("metadata", {}))
        except (ObjectNotFound, ValidationError, ValueError):
            raise JobFailure(ErrorReason.views_missing, f"{ref.manifest_key}: the manifest of a listed render chunk "
                                                        "is missing or unreadable") from None
        indices = list(range(chunk.first_pose, chunk.first_pose + chunk.pose_count))
        listed = {entry["key"]: entry.get("sha256") for entry in manifest.get("objects", [])}
        keys = [view_key(job_id, i) for i in indices]
        if chunk.index != ref.index or sorted(listed) != keys:
            raise JobFailure(ErrorReason.views_missing,
                             f"{ref.manifest_key}: lists {len(listed)} views, not chunk {ref.index}'s "
                             f"{chunk.pose_count} ({keys[0]}..)")
        for key, path in zip(keys, files.fetch_all(keys), strict=True):
            if hashlib.sha256(path.read_bytes()).hexdigest() != listed[key]:
                raise JobFailure(ErrorReason.views_missing, f"{key}: its bytes differ from the chunk manifest's sha256")
        query = self.query
        folder = files.path(job_prefix(job_id).rstrip("/"))
        names = [key[len(job_prefix(job_id)):] for key in keys]  # views/000012.png, beside the JSON
        transforms = write_transforms_json(folder / STREAM_FILE.format(index=ref.index), names,
                                           query.poses[indices], [query.intrinsics[i] for i in indices],
                                           metric_scale=query.metric_scale)
        self.taken[ref.index] = chunk.pose_count
        self.ctx.info(f"streaming: took render chunk {ref.index} ({chunk.pose_count} views, dataset version "
                      f"{ref.version})")
        return load_scene(transforms, format="nerfstudio")
