"""Rendering: plan the chunks, render each chunk of views, finalise the dataset. The render ledger is the
`render_chunks` table: one row per chunk with its state, attempts and worker.

- `lens.plan_render` (cpu) resolves the views to render (poses, intrinsics at the requested resolution,
  appearances) into `jobs/{id}/render/query.json`, writes the ledger and sends one `lens.render_chunk` per chunk.
- `lens.render_chunk` (gpu) renders its views to `jobs/{id}/views/{index:06d}.png`. It is idempotent: a view
  already stored is skipped, and a view rendered again gives the same bytes. Progress counts every view; the
  cancel flag is read with each count, so a cancelled job stops within one view and keeps the views it stored.
  A chunk has one owner at a time: claiming it starts its lease (`heartbeat_at`), which the worker renews while it
  lives (`workers.leases`) and with every stored view; a duplicate message for a chunk that a live worker renders
  is dropped, and a worker whose lease expired (the reconciler, `workers.reconciler`, handed the chunk on) stops
  at its next view. A chunk started more than `LENS_CHUNK_MAX_ATTEMPTS` times fails its job, naming the chunk.
  The task that finishes the last chunk sends `lens.finalize_render`.
- `lens.finalize_render` (cpu) writes the synthetic dataset (nerfstudio `transforms.json`, Cambridge
  `virtual_poses.txt`), a contact sheet of the first views (`jobs/{id}/plots/contact_sheet.png`) and the
  dataset manifest `jobs/{id}/dataset.json`; finishing the stage is one
  conditional UPDATE, so when several finalisers race exactly one moves the job on (for a pipeline: to CoordiNet
  training).

A streaming pipeline (`regressor.mode = "streaming"`) also publishes its dataset as it grows: `plan_render` opens
the train_regressor stage beside the render stage; each chunk, once its views are stored, writes the manifest of
its views (`jobs/{id}/dataset/chunks/{index}.json`, sha256 of each), and the worker that finishes it gives it the
job's next dataset version in the same transaction (`services.domain.states.version_chunk`, once per chunk) and
writes that version's cumulative chunk list (`jobs/{id}/dataset/versions/{v}.json`). A chunk whose worker was
lost has no version until another worker finishes it; the trainer (workers.trainer.streaming) reads only listed
chunks. `finalize_render` writes the newest list again, so the complete one exists even when its writer died.
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np
from celery import shared_task

from lens_core.stage_functions import render_views_stage
from lens_pictures.png import png_bytes
from services.contracts import JobPayload, RenderChunkPayload
from services.db import utcnow
from services.domain.documents import (
    ChunkReport,
    DatasetManifest,
    DatasetVersion,
    FinalisedChunk,
    RealFrame,
    RealScene,
    SyntheticFrame,
    SyntheticViews,
    VersionedChunkRef,
)
from services.domain.specs import PipelineJob, RenderJob, RenderSpec, render_spec, streams
from services.domain.stages import TaskName, stage_task_id
from services.domain.vocabulary import ErrorReason, JobState, Stage
from services.storage import ObjectInfo
from services.storage.keys import (
    cambridge_poses_key,
    chunk_manifest_key,
    chunk_report_key,
    dataset_manifest_key,
    dataset_version_key,
    job_prefix,
    plot_key,
    render_query_key,
    transforms_key,
    view_key,
    views_prefix,
)
from services.storage.manifest import write_manifest
from workers import jobstate
from workers.base import SENT_AT_HEADER, JobContext, JobFailure, JobTask, Outcome, error_reason, transient_reason
from workers.job_requests import checkpoint_location, parse_request, poses_location
from workers.jobstate import ChunkClaim
from workers.leases import LeaseKeeper

RENDER_STAGE = Stage.render
DEFAULT_FOV_X_DEG = 60.0
"""Horizontal field of view of explicit poses when the job has no scene to copy a camera from."""
VIRTUAL_NAME = "virtual/{index:06d}.png"
CONTACT_SHEET = "contact_sheet.png"
CONTACT_SHEET_VIEWS = 16
"""Views on the contact sheet: the first ones, in a grid of 4 columns."""


def chunk_task_id(job_id: str, index: int) -> str:
    """Task id of the `lens.render_chunk` message of a chunk (the same for every send of it)."""
    return f"{job_id}-chunk-{index:06d}"


def finalize_task_id(job_id: str) -> str:
    return f"{job_id}-finalize"


def chunk_cap_message(index: int, first_pose: int, pose_count: int, cap: int, last_error: str | None) -> str:
    """Why a chunk that reached the attempt cap fails its job."""
    reason = last_error or "its worker was lost (killed or disconnected) while rendering"
    return (f"{describe_chunk(index, first_pose, pose_count)} was started {cap} times without finishing; "
            f"last attempt: {reason}")


def describe_chunk(index: int, first_pose: int, pose_count: int) -> str:
    return f"render chunk {index} (poses {first_pose}..{first_pose + pose_count - 1})"


# ---- the views to render -----------------------------------------------------------------------------------------


def appearances(spec: RenderSpec, train_ids, count: int) -> tuple:
    """One AppearanceSpec per view (`AppearancePlan.to_core`); a plan that does not fit the training ids fails
    the job (invalid_input)."""
    from lens_core.lens.pose_query import PoseQueryError

    try:
        return spec.to_core(train_ids, count)
    except PoseQueryError as exc:
        raise JobFailure(ErrorReason.invalid_input, f"appearance: {exc}") from None


def render_query(ctx: JobContext, request: RenderJob | PipelineJob, train_ids):
    """The job's views as a PoseQuery: poses and cameras resized to the requested resolution, appearances drawn."""
    from lens_core.cameras import Intrinsics
    from lens_core.lens.pose_query import PoseQuery

    spec = render_spec(request)
    width, height = spec.resolution.width, spec.resolution.height
    source = poses_location(ctx.job_id, request)
    if source is not None:
        base = PoseQuery.from_dict(json.loads(ctx.store.get_bytes(source)))
        names, poses, metric_scale, scene_name = base.names, base.poses, base.metric_scale, base.scene_name
        cameras = tuple(camera.resized(width, height) for camera in base.intrinsics)
    else:
        explicit = [pose.to_core() for pose in request.poses or []]  # a render job that lists its poses
        names = tuple(VIRTUAL_NAME.format(index=i) for i in range(len(explicit)))
        poses = np.stack(explicit)
        if ctx.job.scene_id is not None:
            scene = ctx.load_scene(ctx.job.scene_id)
            camera = scene.intrinsics[int(scene.indices("train")[0])].resized(width, height)
            metric_scale, scene_name = scene.metric_scale, scene.name
        else:
            camera = Intrinsics.from_fov(width, height, DEFAULT_FOV_X_DEG)
            metric_scale, scene_name = None, ""
        cameras = (camera,) * len(explicit)
    return PoseQuery(scene_name=scene_name, names=names, poses=poses, intrinsics=cameras,
                     appearance=appearances(spec, train_ids, len(names)),
                     metric_scale=metric_scale, seed=spec.appearance.seed)


@shared_task(base=JobTask, name=TaskName.plan_render.value, stage=RENDER_STAGE, closes_stage=False)
def plan_render(ctx: JobContext) -> Outcome:
    """Store the render query, write the ledger, send a render_chunk task per chunk still queued."""
    from lens_core.nerf.checkpoint import read_metadata

    request = parse_request(ctx.job, RenderJob, PipelineJob)
    prefix = checkpoint_location(ctx.job_id, request, ctx.store)
    train_ids = read_metadata(ctx.services.files.fetch(prefix + "checkpoint.json"))["appearance_ids"]
    query = render_query(ctx, request, train_ids)
    ctx.store.put_bytes(render_query_key(ctx.job_id), json.dumps(query.to_dict()).encode(), "application/json")
    chunk_size = render_spec(request).chunk_size
    with ctx.session() as session:
        chunks = jobstate.ensure_chunks(session, ctx.job_id, len(query), chunk_size, utcnow())
        jobstate.set_total(session, ctx.job_id, RENDER_STAGE, len(query))
    with ctx.session() as session:
        queued = jobstate.chunks_in(session, ctx.job_id, [JobState.queued.value])
        unfinished = jobstate.unfinished_chunks(session, ctx.job_id)
    ctx.info(f"{len(query)} views in {chunks} chunks of {chunk_size}; sending {len(queued)}")
    for index in queued:
        ctx.send(TaskName.render_chunk, RenderChunkPayload(job_id=ctx.job_id, chunk_index=index),
                 chunk_task_id(ctx.job_id, index))
    if streams(request) and ctx.job.stages.get(Stage.train_regressor) == JobState.queued:
        ctx.info("streaming: the trainer starts beside the render stage")
        ctx.send(TaskName.train_regressor, JobPayload(job_id=ctx.job_id),
                 stage_task_id(ctx.job_id, Stage.train_regressor))
    if unfinished == 0:
        send_finalize(ctx)
    return Outcome.continues


def send_finalize(ctx: JobContext) -> None:
    ctx.send(TaskName.finalize_render, JobPayload(job_id=ctx.job_id), finalize_task_id(ctx.job_id))


def job_streams(ctx: JobContext) -> bool:
    """Whether the job is a streaming pipeline (its chunks are published as they are finalised)."""
    return streams(parse_request(ctx.job, RenderJob, PipelineJob))


def store_chunk_manifest(ctx: JobContext, chunk: ChunkClaim, stored: dict[str, ObjectInfo]) -> None:
    """The manifest of the chunk's views, after every one is stored: `stored` has the infos (with sha256) of the
    views this attempt wrote; the others (an earlier attempt's) are read back to hash them."""
    keys = [view_key(ctx.job_id, i) for i in range(chunk.first_pose, chunk.first_pose + chunk.pose_count)]
    infos = []
    for key in keys:
        info = stored.get(key)
        if info is None:
            data = ctx.store.get_bytes(key)
            info = ObjectInfo(key, len(data), None, hashlib.sha256(data).hexdigest())
        infos.append(info)
    document = FinalisedChunk(job_id=ctx.job_id, index=chunk.index, first_pose=chunk.first_pose,
                              pose_count=chunk.pose_count)
    write_manifest(ctx.store, chunk_manifest_key(ctx.job_id, chunk.index), infos, document.model_dump(mode="json"))


def publish_dataset_version(ctx: JobContext, version: int | None) -> None:
    """Write dataset version `version`'s chunk list (every chunk of version <= it); nothing for None."""
    if version is None:
        return
    with ctx.session() as session:
        chunks = jobstate.versioned_chunks(session, ctx.job_id, version)
        planned = jobstate.ledger_size(session, ctx.job_id)
    refs = [VersionedChunkRef(index=c.index, first_pose=c.first_pose, pose_count=c.pose_count, version=c.version,
                              manifest_key=chunk_manifest_key(ctx.job_id, c.index)) for c in chunks]
    document = DatasetVersion(job_id=ctx.job_id, dataset_version=version, planned_chunks=planned.chunks,
                              planned_views=planned.views, chunks=refs)
    ctx.store.put_bytes(dataset_version_key(ctx.job_id, version), document.to_json(), "application/json")


# ---- one chunk -------------------------------------------------------------------------------------------------


class ChunkTask(JobTask):
    """A render chunk: the ledger row, not the stage, is claimed and finished (see the module docstring)."""

    stage = RENDER_STAGE
    opens_stage = False
    closes_stage = False
    payload_model = RenderChunkPayload

    def begin(self, ctx: JobContext) -> bool:
        index = ctx.payload.chunk_index
        with ctx.session() as session:
            ctx.job = jobstate.load_job(session, ctx.job_id)
            if ctx.job is None or ctx.job.state != JobState.running:
                if ctx.job is not None and ctx.job.state == JobState.cancelled:
                    jobstate.end_chunk(session, ctx.job_id, index, JobState.cancelled, utcnow())
                return False
            ctx.chunk = jobstate.claim_chunk(session, ctx.job_id, index, ctx.worker, utcnow(),
                                             ctx.settings.chunk_lease_s, self.redelivered())
            state = None if ctx.chunk is not None else jobstate.chunk_state(session, ctx.job_id, index)
        if ctx.chunk is None:
            ctx.info(f"chunk {index} skipped: it is {state}" + (" on a live worker" if state == "running" else ""))
            if state == JobState.succeeded:  # redelivered after it finished: its version and the finaliser
                self.publish(ctx, index)      # may not have been written and sent
                self.finalize_if_last(ctx)
            return False
        cap = ctx.settings.chunk_max_attempts
        if ctx.chunk.attempts > cap:
            chunk = ctx.chunk
            raise JobFailure(ErrorReason.chunk_failed, chunk_cap_message(chunk.index, chunk.first_pose,
                                                                         chunk.pose_count, cap, chunk.last_error))
        return True

    def holding(self, ctx: JobContext) -> LeaseKeeper:
        """The chunk's lease, renewed from a thread while the chunk renders (`workers.leases`)."""
        return LeaseKeeper(ctx.services.db, ctx.job_id, ctx.chunk.index, ctx.worker, ctx.settings.chunk_lease_s)

    def redelivered(self) -> bool:
        """Whether the broker handed this message out again because the consumer that had it is gone."""
        return bool((self.request.delivery_info or {}).get("redelivered"))

    def describe(self, ctx: JobContext) -> str:
        chunk = ctx.chunk
        return (describe_chunk(chunk.index, chunk.first_pose, chunk.pose_count)
                if chunk is not None else f"render chunk {ctx.payload.chunk_index}")

    def end(self, ctx: JobContext, outcome: Outcome | None) -> None:
        streaming = job_streams(ctx)
        with ctx.session() as session:
            owned = jobstate.end_chunk(session, ctx.job_id, ctx.chunk.index, JobState.succeeded, utcnow(),
                                       worker=ctx.worker)
            version = jobstate.version_chunk(session, ctx.job_id, ctx.chunk.index) if owned and streaming else None
        if not owned:
            ctx.info(f"{self.describe(ctx)} was handed to another worker before it finished here")
            return
        publish_dataset_version(ctx, version)
        self.finalize_if_last(ctx)

    def publish(self, ctx: JobContext, index: int) -> None:
        """A succeeded chunk of a streaming job: its version (given once) and that version's list."""
        if not job_streams(ctx):
            return
        with ctx.session() as session:
            version = jobstate.version_chunk(session, ctx.job_id, index)
        publish_dataset_version(ctx, version)

    def finalize_if_last(self, ctx: JobContext) -> None:
        with ctx.session() as session:
            unfinished = jobstate.unfinished_chunks(session, ctx.job_id)
        if unfinished == 0:
            send_finalize(ctx)

    def cancelled(self, ctx: JobContext) -> None:
        with ctx.session() as session:
            jobstate.end_chunk(session, ctx.job_id, ctx.payload.chunk_index, JobState.cancelled, utcnow(),
                               worker=self.owner(ctx))
        ctx.info(f"{self.describe(ctx)} stopped: the job was cancelled")

    def failed(self, ctx: JobContext, failure: JobFailure) -> None:
        with ctx.session() as session:
            jobstate.end_chunk(session, ctx.job_id, ctx.payload.chunk_index, JobState.failed, utcnow(),
                               failure.message, worker=self.owner(ctx))
        ctx.services.metrics.chunk_failures.labels(failure.reason).inc()
        super().failed(ctx, failure)

    def owner(self, ctx: JobContext) -> str | None:
        """The worker whose claim an update must hold: this one once it claimed the chunk."""
        return ctx.worker if ctx.chunk is not None else None

    def error(self, ctx: JobContext, exc: Exception) -> None:
        """Retry the chunk while it has attempts left (transient errors and bugs alike), then fail the job."""
        if ctx.chunk is None:  # before the claim (the job store was unreachable): the generic retry
            super().error(ctx, exc)
            return
        reason = error_reason(exc)
        message = f"{type(exc).__name__}: {exc}"
        if reason in (None, "worker_error") and ctx.chunk.attempts < ctx.settings.chunk_max_attempts:
            with ctx.session() as session:
                owned = jobstate.end_chunk(session, ctx.job_id, ctx.chunk.index, JobState.queued, utcnow(), message,
                                           worker=ctx.worker)
            if not owned:
                ctx.info(f"{self.describe(ctx)} attempt {ctx.chunk.attempts} failed ({message}) after it was "
                         "handed to another worker")
                return
            ctx.services.metrics.chunk_failures.labels(reason or transient_reason(exc)).inc()
            delay = ctx.settings.retry_delay_s * 2 ** (ctx.chunk.attempts - 1)
            ctx.info(f"{self.describe(ctx)} attempt {ctx.chunk.attempts} failed ({message}); retry in {delay:.1f} s")
            raise self.retry(countdown=delay, max_retries=None) from exc
        self.failed(ctx, JobFailure(reason if reason not in (None, "worker_error") else "chunk_failed",
                                    f"{self.describe(ctx)} attempt {ctx.chunk.attempts}: {message}"))


@shared_task(base=ChunkTask, name=TaskName.render_chunk.value)
def render_chunk(ctx: JobContext) -> Outcome:
    """Render the chunk's views that are not stored yet, counting each one (and seeing a cancel) as it lands. The
    stage function is the embedded pipeline's (lens_core.stage_functions), over the chunk's missing views."""
    began = time.time()
    chunk, store, metrics = ctx.chunk, ctx.store, ctx.services.metrics
    ctx.services.before_chunk(ctx.job_id, chunk.index)
    timer = time.perf_counter()
    query = ctx.services.queries.get(render_query_key(ctx.job_id))
    checkpoint = checkpoint_location(ctx.job_id, parse_request(ctx.job, RenderJob, PipelineJob), store)
    renderer = ctx.services.renderers.get(checkpoint)
    load_s = time.perf_counter() - timer
    keys = [view_key(ctx.job_id, i) for i in range(chunk.first_pose, chunk.first_pose + chunk.pose_count)]
    after = view_key(ctx.job_id, chunk.first_pose - 1) if chunk.first_pose > 0 else None
    present = {info.key for info in store.list(views_prefix(ctx.job_id), start_after=after, limit=len(keys))}
    missing = [index for index, key in enumerate(keys, start=chunk.first_pose) if key not in present]
    store_s = bookkeeping_s = 0.0
    stored: dict[str, ObjectInfo] = {}

    def store_view(index: int, view) -> None:
        nonlocal store_s, bookkeeping_s
        timer = time.perf_counter()
        info = store.put_bytes(view_key(ctx.job_id, index), png_bytes(view.rgb), "image/png")
        stored[info.key] = info
        store_s += time.perf_counter() - timer
        timer = time.perf_counter()
        camera = query.intrinsics[index]
        metrics.view_rendered(camera.width, camera.height)
        ctx.advance_chunk()  # lease + progress + the cancel flag, one transaction
        bookkeeping_s += time.perf_counter() - timer

    views = render_views_stage(renderer, query, missing, store_view)
    rendered, render_s = views.rendered, views.render_seconds
    ctx.services.before_chunk_end(ctx.job_id, chunk.index)
    if job_streams(ctx):
        store_chunk_manifest(ctx, chunk, stored)
    sent_at = ctx.task.request.get(SENT_AT_HEADER)
    report = ChunkReport(
        job_id=ctx.job_id, index=chunk.index, worker=ctx.worker, attempt=chunk.attempts,
        first_pose=chunk.first_pose, pose_count=chunk.pose_count, rendered=rendered,
        skipped=len(keys) - rendered, sent_at=sent_at, task_started_at=ctx.started_at, began_at=began,
        views_done_at=time.time(), load_s=load_s, render_s=render_s, store_s=store_s,
        bookkeeping_s=bookkeeping_s,
    )
    store.put_bytes(chunk_report_key(ctx.job_id, chunk.index), report.to_json(), "application/json")
    metrics.chunk_duration.observe(report.views_done_at - began)
    ctx.info(f"{ctx.task.describe(ctx)}: {rendered} rendered, {len(keys) - rendered} already stored, "
             f"{render_s:.2f} s rendering")
    return Outcome.continues


# ---- the dataset -----------------------------------------------------------------------------------------------


def real_split(ctx: JobContext) -> RealScene | None:
    """The real scene's frames per split (name and pose), for the dataset manifest."""
    if ctx.job.scene_id is None:
        return None
    record = ctx.scene_record(ctx.job.scene_id)
    scene = ctx.load_scene(record.id)
    splits = {
        split: [RealFrame(name=scene.image_names[i], c2w=scene.poses[i].tolist()) for i in scene.indices(split)]
        for split in ("train", "val", "test")
    }
    return RealScene(scene_id=record.id, archive_key=record.archive_key, format=record.format,
                     metric_scale=scene.metric_scale, splits=splits)


def store_contact_sheet(ctx: JobContext, keys: list[str]) -> None:
    """`plots/contact_sheet.png`: the views under `keys` tiled 4 to a row (a job with no views has none)."""
    from lens_core.contact_sheet import png_contact_sheet

    if keys:
        sheet = png_contact_sheet([ctx.store.get_bytes(key) for key in keys], columns=4)
        ctx.store.put_bytes(plot_key(ctx.job_id, CONTACT_SHEET), sheet, "image/png")


@shared_task(base=JobTask, name=TaskName.finalize_render.value, stage=RENDER_STAGE, opens_stage=False)
def finalize_render(ctx: JobContext) -> Outcome | None:
    """Write transforms.json, virtual_poses.txt and dataset.json once every chunk has succeeded."""
    from lens_core.datasets.cambridge import write_cambridge_txt
    from lens_core.datasets.nerfstudio import write_transforms_json
    from lens_core.lens.pose_query import PoseQuery

    with ctx.session() as session:
        if jobstate.unfinished_chunks(session, ctx.job_id):
            ctx.info("not finalised: some chunks have not succeeded")
            return None
    store, prefix = ctx.store, job_prefix(ctx.job_id)
    query = PoseQuery.from_dict(json.loads(store.get_bytes(render_query_key(ctx.job_id))))
    keys = [view_key(ctx.job_id, i) for i in range(len(query))]
    stored = {info.key: info for info in store.list(views_prefix(ctx.job_id))}
    missing = [key for key in keys if key not in stored]
    if missing:
        raise JobFailure(ErrorReason.views_missing,
                         f"{len(missing)} rendered views are not in the store, e.g. {missing[0]}")
    if job_streams(ctx):  # the complete list, in case the last chunk's worker died before writing it
        with ctx.session() as session:
            latest = jobstate.latest_dataset_version(session, ctx.job_id)
        publish_dataset_version(ctx, latest)
    store_contact_sheet(ctx, keys[:CONTACT_SHEET_VIEWS])
    relative = [key[len(prefix):] for key in keys]  # views/000000.png, beside transforms.json
    with ctx.workdir() as work:
        transforms = write_transforms_json(work / "transforms.json", relative, query.poses, query.intrinsics,
                                           metric_scale=query.metric_scale)
        cambridge = write_cambridge_txt(work / "virtual_poses.txt", relative, query.poses)
        written = []
        for path, key in ((transforms, transforms_key(ctx.job_id)), (cambridge, cambridge_poses_key(ctx.job_id))):
            with path.open("rb") as data:
                written.append(store.put_file(key, data))
    frames = [SyntheticFrame(key=key, name=name, c2w=pose.tolist())
              for key, name, pose in zip(keys, query.names, query.poses, strict=True)]
    dataset = DatasetManifest(
        job_id=ctx.job_id, scene_name=query.scene_name, metric_scale=query.metric_scale,
        synthetic=SyntheticViews(count=len(keys), transforms_key=written[0].key, cambridge_key=written[1].key,
                                 render_query_key=render_query_key(ctx.job_id), frames=frames),
        real=real_split(ctx),
    )
    write_manifest(store, dataset_manifest_key(ctx.job_id), [stored[key] for key in keys] + written,
                   dataset.model_dump(mode="json"))
    ctx.info(f"dataset of {len(keys)} synthetic views written")
    return Outcome.stage_done
