"""Jobs: submit (202 + Location, Idempotency-Key, priority), list, read, cancel.

The API validates the body and every job or scene it refers to, stores the body as JSON with the kind's entry task
as a dispatch outbox record in the same transaction, and sends that task by name with the job id only
(`services.domain.stages.ENTRY_TASKS`) after the commit; what it could not send the reconciler sends
(`services.domain.outbox`). Job states are written by the
domain's state machine (`services.domain.states`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Body, Header, Query
from sqlalchemy import Row, func, insert, inspect, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.api.deps import ApiKeyDep, ServicesDep, SessionDep
from services.api.errors import ApiError, FieldError, error_responses, field_path, not_found
from services.api.responses import ModelResponse
from services.api.schemas.common import DEFAULT_PAGE_SIZE, MAX_OFFSET, MAX_PAGE_SIZE, IdPath
from services.api.schemas.jobs import (
    JobCreate,
    JobError,
    JobLinks,
    JobList,
    JobPublic,
    JobRef,
    JobSummary,
    NerfTrainJobCreate,
    PipelineJobCreate,
    PosesJobCreate,
    Progress,
    RenderJobCreate,
    StagePublic,
    Timings,
    TrainRegressorJobCreate,
)
from services.contracts import JobPayload
from services.db import DispatchRecord, Job, JobStage, Scene, new_id, utcnow
from services.dispatch import DispatchError
from services.domain import outbox, states
from services.domain.specs import nerf_spec, poses_spec, regressor_spec
from services.domain.stages import ENTRY_TASKS, stages_of
from services.domain.vocabulary import TERMINAL_STATES, JobKind, JobState, ValidationStatus
from services.settings import Settings

router = APIRouter(prefix="/v1", tags=["jobs"])

_CHECKPOINT_KINDS = (JobKind.nerf_train, JobKind.pipeline)
_POSES_KINDS = (JobKind.poses, JobKind.pipeline)
_DATASET_KINDS = (JobKind.render, JobKind.pipeline)
_DEAD_STATES = (JobState.failed.value, JobState.cancelled.value)


def _seconds(start: datetime | None, end: datetime | None) -> float | None:
    return None if start is None or end is None else round((end - start).total_seconds(), 6)


def _progress(done: int, total: int) -> Progress:
    return Progress(done=done, total=total, fraction=round(done / total, 6) if total else None)


def _summary_fields(job: Job | Row) -> dict:
    """The summary of a job record: an ORM `Job`, or a row of the `jobs` table (same attribute names)."""
    now = utcnow()
    ended = job.finished_at or (None if job.state in TERMINAL_STATES else now)
    return {
        "id": job.id,
        "kind": JobKind(job.kind),
        "state": JobState(job.state),
        "priority": job.priority,
        "scene_id": job.scene_id,
        "stage": job.stage,
        "progress": _progress(job.progress_done, job.progress_total),
        "error": JobError(reason=job.error_reason, message=job.error_message or "") if job.error_reason else None,
        "attempts": job.attempts,
        "timings": Timings(
            created_at=job.created_at,
            dispatched_at=job.dispatched_at,
            started_at=job.started_at,
            finished_at=job.finished_at,
            queued_s=_seconds(job.created_at, job.started_at or ended),
            running_s=_seconds(job.started_at, ended),
        ),
        "links": JobLinks(
            self=f"/v1/jobs/{job.id}", artifacts=f"/v1/jobs/{job.id}/artifacts", cancel=f"/v1/jobs/{job.id}/cancel"
        ),
    }


def job_summary(job: Job) -> JobSummary:
    return JobSummary(**_summary_fields(job))


def job_public(job: Job | Row, stage_rows: Sequence[JobStage | Row] | None = None) -> JobPublic:
    """The full record of a job; `stage_rows` default to the ORM job's own stages."""
    stages = [
        StagePublic(
            name=stage.name,
            state=JobState(stage.state),
            progress=_progress(stage.progress_done, stage.progress_total),
            started_at=stage.started_at,
            finished_at=stage.finished_at,
            error=stage.error_message,
        )
        for stage in (job.stages if stage_rows is None else stage_rows)
    ]
    return JobPublic(**_summary_fields(job), stages=stages, depends_on=list(job.depends_on), request=job.request)


def canonical_hash(request: dict) -> str:
    """SHA-256 of the request's canonical JSON (sorted keys, defaults filled): equal bodies hash equal."""
    return hashlib.sha256(json.dumps(request, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class _References:
    """What a job body points to, once checked: its scene and the jobs it depends on."""

    def __init__(self, session: Session, services: ServicesDep) -> None:
        self.session = session
        self.services = services
        self.scene_id: str | None = None
        self.depends_on: list[str] = []

    def scene(self, scene_id: str, loc: tuple) -> None:
        scene = self.session.get(Scene, scene_id)
        if scene is None:
            raise FieldError(loc, f"no scene with id {scene_id!r}", "not_found")
        if scene.validation_status == ValidationStatus.invalid.value:
            raise ApiError(409, "scene_invalid", f"{field_path(loc)}: scene {scene_id} failed validation: "
                           f"{scene.validation_error}", field_path(loc))
        self.scene_id = scene_id

    def validated_scene(self) -> Scene | None:
        """The job's scene once its validation recorded its summary (bounds, split sizes)."""
        scene = self.session.get(Scene, self.scene_id) if self.scene_id is not None else None
        return scene if scene is not None and scene.validation_status == ValidationStatus.valid.value else None

    def train_frames(self) -> int | None:
        """The training frames of the job's scene, once its validation has counted them."""
        scene = self.session.get(Scene, self.scene_id) if self.scene_id is not None else None
        if scene is None or not scene.split_sizes:
            return None
        return scene.split_sizes.get("train")

    def job(self, job_id: str, kinds: tuple[JobKind, ...], loc: tuple) -> None:
        job = self.session.get(Job, job_id)
        if job is None:
            raise FieldError(loc, f"no job with id {job_id!r}", "not_found")
        if job.kind not in kinds:
            expected = " or ".join(kind.value for kind in kinds)
            raise FieldError(loc, f"job {job_id} is a {job.kind} job; expected {expected}", "wrong_job_kind")
        if job.state in _DEAD_STATES:
            raise FieldError(loc, f"job {job_id} is {job.state}", "job_unusable")
        self.depends_on.append(job_id)
        self.scene_id = self.scene_id or job.scene_id

    def ref(self, ref: JobRef, kinds: tuple[JobKind, ...], loc: tuple) -> None:
        if ref.job_id is not None:
            self.job(ref.job_id, kinds, (*loc, "job_id"))
            return
        key = self.services.store.key_from_uri(ref.uri or "")
        if key is None:
            raise FieldError((*loc, "uri"), f"{ref.uri!r} is not inside the farm's store {self.services.store.url}")
        if not self.services.store.exists(key):
            raise FieldError((*loc, "uri"), f"no object at {ref.uri!r}", "not_found")


def _section(body: JobCreate, name: str) -> tuple[str, ...]:
    """Where a stage's spec sits in the body: its own section of a pipeline, else the body itself."""
    return ("body", name) if isinstance(body, PipelineJobCreate) else ("body",)


def _check_limits(body: JobCreate, settings: Settings) -> None:
    """The server's compute limits on what one job may ask for (LENS_MAX_*): 422 naming the field and the limit."""
    resolution, resolution_loc, pose_count, pose_loc = None, (), None, ()
    if isinstance(body, RenderJobCreate):
        resolution, resolution_loc = body.resolution, ("body", "resolution")
        pose_count, pose_loc = (len(body.poses), ("body", "poses")) if body.poses else (None, ())
    elif isinstance(body, PipelineJobCreate):
        resolution, resolution_loc = body.render.resolution, ("body", "render", "resolution")
        pose_count, pose_loc = body.poses.n, ("body", "poses", "n")
    elif isinstance(body, PosesJobCreate):
        pose_count, pose_loc = body.n, ("body", "n")
    if resolution is not None:
        for axis in ("width", "height"):
            if getattr(resolution, axis) > settings.max_resolution:
                raise FieldError(
                    (*resolution_loc, axis),
                    f"{getattr(resolution, axis)} exceeds {settings.max_resolution} pixels",
                    "less_than_equal",
                )
    if pose_count is not None and pose_count > settings.max_poses:
        raise FieldError(pose_loc, f"{pose_count} poses exceed the limit of {settings.max_poses}", "too_long")
    if isinstance(body, NerfTrainJobCreate | PipelineJobCreate):
        nerf = nerf_spec(body)
        if nerf.training_steps > settings.max_nerf_steps:
            given = "" if nerf.steps is not None else f" (the {nerf.preset} preset's count; give fewer `steps`)"
            raise FieldError((*_section(body, "nerf"), "steps"), f"{nerf.training_steps} NeRF steps{given} exceed "
                             f"the limit of {settings.max_nerf_steps} (LENS_MAX_NERF_STEPS)", "less_than_equal")
    if isinstance(body, PosesJobCreate | PipelineJobCreate):
        poses = poses_spec(body)
        if poses.volume_resolution > settings.max_r_v:
            loc = ("parameters", "r_v") if poses.parameters is not None else ("preset",)
            raise FieldError((*_section(body, "poses"), *loc), f"r_v = {poses.volume_resolution} exceeds the limit "
                             f"of {settings.max_r_v} (LENS_MAX_R_V)", "less_than_equal")
        _check_volume_cells(body, poses, None, None, settings)
    if isinstance(body, TrainRegressorJobCreate | PipelineJobCreate):
        epochs = regressor_spec(body).epochs
        if epochs > settings.max_regressor_epochs:
            raise FieldError((*_section(body, "regressor"), "epochs"), f"{epochs} epochs exceed the limit of "
                             f"{settings.max_regressor_epochs} (LENS_MAX_REGRESSOR_EPOCHS)", "less_than_equal")


def _check_volume_cells(body: JobCreate, poses, bounds: dict | None, metric_scale: float | None,
                        settings: Settings) -> None:
    """The density volume grid the job implies (r_v^3 for a cube; r_v^3 x the edge ratios of the scene's B+ once
    its camera bounds are known) against LENS_MAX_VOLUME_CELLS: 422 naming r_v (or the preset)."""
    cells = poses.volume_cells(bounds, metric_scale)
    if cells > settings.max_volume_cells:
        loc = ("parameters", "r_v") if poses.parameters is not None else ("preset",)
        shape = "the scene's camera box grown by E_max" if bounds else "a cube"
        raise FieldError((*_section(body, "poses"), *loc), f"r_v = {poses.volume_resolution} gives a density "
                         f"volume of {cells} cells over {shape}, above the limit of {settings.max_volume_cells} "
                         "(LENS_MAX_VOLUME_CELLS); give a smaller r_v", "less_than_equal")


def _check_view_count(body: JobCreate, refs: _References, settings: Settings) -> None:
    """A `ratio` of virtual cameras per training frame, against LENS_MAX_POSES once the scene's training frames
    are known (a validated scene); `n` was checked with the other limits."""
    if not isinstance(body, PosesJobCreate | PipelineJobCreate):
        return
    scene = refs.validated_scene()
    if scene is not None and scene.bounds:
        _check_volume_cells(body, poses_spec(body), scene.bounds, scene.metric_scale, settings)
    if poses_spec(body).ratio is None:
        return
    train_frames = refs.train_frames()
    if train_frames is None:
        return
    views = poses_spec(body).view_count(train_frames)
    if views > settings.max_poses:
        raise FieldError((*_section(body, "poses"), "ratio"), f"{views} virtual cameras ({train_frames} training "
                         f"frames x {poses_spec(body).ratio:g}) exceed the limit of {settings.max_poses} "
                         "(LENS_MAX_POSES)", "too_long")


def _check_references(body: JobCreate, session: Session, services: ServicesDep) -> _References:
    refs = _References(session, services)
    if isinstance(body, NerfTrainJobCreate | PipelineJobCreate):
        refs.scene(body.scene_id, ("body", "scene_id"))
    elif isinstance(body, PosesJobCreate):
        refs.ref(body.checkpoint, _CHECKPOINT_KINDS, ("body", "checkpoint"))
    elif isinstance(body, RenderJobCreate):
        refs.ref(body.checkpoint, _CHECKPOINT_KINDS, ("body", "checkpoint"))
        if body.poses_job_id is not None:
            refs.job(body.poses_job_id, _POSES_KINDS, ("body", "poses_job_id"))
    elif isinstance(body, TrainRegressorJobCreate):
        refs.scene(body.scene_id, ("body", "scene_id"))
        for index, ref in enumerate(body.synthetic):
            refs.ref(ref, _DATASET_KINDS, ("body", "synthetic", index))
    return refs


def _accepted(job: Job, replayed: bool = False) -> ModelResponse:
    headers = {"Location": f"/v1/jobs/{job.id}"}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return ModelResponse(job_public(job), status_code=202, headers=headers)


def _entry_record(job: Job, settings: Settings) -> dict:
    """The job's entry task as a dispatch outbox record (`services.domain.outbox`), written with the job."""
    payload = JobPayload(job_id=job.id).model_dump(mode="json")
    return outbox.record_values(job.id, ENTRY_TASKS[JobKind(job.kind)], payload, job.id, job.priority,
                                job.created_at, settings.dispatch_retry_s)


def _dispatch(services: ServicesDep, session: Session, job: Job) -> bool:
    """Send the committed job's entry task and close its outbox record; False when the broker could not take it.

    The job and its outbox record are committed already, so a failed send loses nothing: the record notes the
    failure and the reconciler sends it once the broker is back (with backoff). The answer stays 202: the job is
    accepted and will run; a 503 would invite a client without an Idempotency-Key to submit a second copy."""
    now = utcnow()
    try:
        services.dispatcher.send(ENTRY_TASKS[JobKind(job.kind)], JobPayload(job_id=job.id), job.id, job.priority)
    except DispatchError as exc:
        outbox.mark_failed(session, job.id, str(exc), now, services.settings.dispatch_retry_delay_s)
        session.commit()
        job.dispatched_at = None
        return False
    outbox.mark_sent(session, job.id, now, dispatched=job.dispatched_at is not None)
    session.commit()
    if job.dispatched_at is None:
        job.dispatched_at = now
    return True


def _new_job(
    body: JobCreate, refs: _References, request: dict, request_hash: str, idempotency_key: str | None, api_key_id: str
) -> Job:
    """A transient `Job` with its stages and every column set (what the database would fill in, too), so the
    202 answer can be built from it without reading the rows back."""
    kind = JobKind(body.kind)
    now = utcnow()
    queued = JobState.queued.value
    return Job(
        id=new_id(),
        kind=kind.value,
        state=queued,
        priority=body.priority,
        scene_id=refs.scene_id,
        depends_on=refs.depends_on,
        request=request,
        request_hash=request_hash,
        idempotency_key=idempotency_key,
        api_key_id=api_key_id,
        stage=None,
        progress_done=0,
        progress_total=len(body.poses) if isinstance(body, RenderJobCreate) and body.poses else 0,
        error_reason=None,
        error_message=None,
        attempts=0,
        created_at=now,
        dispatched_at=now,
        started_at=None,
        finished_at=None,
        updated_at=now,
        stages=[
            JobStage(
                position=i,
                name=name,
                state=queued,
                progress_done=0,
                progress_total=0,
                started_at=None,
                finished_at=None,
                error_message=None,
            )
            for i, name in enumerate(stages_of(kind))
        ],
    )


def _column_values(record: Job | JobStage) -> dict:
    """The column attributes set on a transient record."""
    state = inspect(record)
    return {
        attribute.key: state.dict[attribute.key]
        for attribute in state.mapper.column_attrs
        if attribute.key in state.dict
    }


def _insert_job(session: Session, job: Job, settings: Settings) -> None:
    """INSERT a new job and its stages as two statements. The ORM's unit of work (cascades, dependency sort,
    identity map) costs more CPU than the statements themselves, and this is the API's busiest write; the
    transaction, constraints and commit are the same. The job's dispatch outbox record goes in the same
    transaction."""
    session.execute(insert(Job.__table__), [_column_values(job)])
    session.execute(insert(JobStage.__table__), [{**_column_values(stage), "job_id": job.id} for stage in job.stages])
    session.execute(insert(DispatchRecord.__table__), [_entry_record(job, settings)])


def _find_idempotent(session: Session, api_key_id: str, key: str) -> Job | None:
    return session.scalar(select(Job).where(Job.api_key_id == api_key_id, Job.idempotency_key == key))


def _replay(services: ServicesDep, session: Session, job: Job, request_hash: str) -> ModelResponse:
    if job.request_hash != request_hash:
        raise FieldError(
            ("header", "Idempotency-Key"),
            f"this key was used for job {job.id} with a different body",
            "idempotency_key_reused",
        )
    if job.state == JobState.queued.value and outbox.unsent(session, job.id):
        _dispatch(services, session, job)  # sooner than the reconciler; a failure leaves it to the reconciler
        session.refresh(job)
    return _accepted(job, replayed=True)


@router.post("/jobs", status_code=202, response_model=JobPublic, responses=error_responses(400, 401, 409, 413, 422))
def create_job(
    body: Annotated[JobCreate, Body()],
    services: ServicesDep,
    session: SessionDep,
    api_key: ApiKeyDep,
    idempotency_key: Annotated[str | None, Header(min_length=1, max_length=255)] = None,
) -> ModelResponse:
    """Submit a job; 202 with `Location: /v1/jobs/{id}`. Reusing an `Idempotency-Key` returns the same job.

    The job and its dispatch record commit together and the task is sent after the commit; while the broker is
    down the answer is still 202 (the job is `queued` with `timings.dispatched_at` null) and the reconciler sends
    it once the broker is back. 409 `scene_invalid` when the job's scene failed validation; a job on a scene whose
    validation is still running waits for it (and fails with `scene_invalid` if it fails)."""
    request = body.model_dump(mode="json")
    request_hash = canonical_hash(request)
    if idempotency_key is not None and (existing := _find_idempotent(session, api_key.id, idempotency_key)):
        return _replay(services, session, existing, request_hash)
    _check_limits(body, services.settings)
    refs = _check_references(body, session, services)
    _check_view_count(body, refs, services.settings)
    job = _new_job(body, refs, request, request_hash, idempotency_key, api_key.id)
    try:
        _insert_job(session, job, services.settings)
        session.commit()
    except IntegrityError:
        # Two requests raced with the same Idempotency-Key; the other one's job stands.
        session.rollback()
        existing = _find_idempotent(session, api_key.id, idempotency_key) if idempotency_key else None
        if existing is None:
            raise
        return _replay(services, session, existing, request_hash)
    _dispatch(services, session, job)
    return _accepted(job)


@router.get("/jobs", response_model=JobList, responses=error_responses(401, 422))
def list_jobs(
    session: SessionDep,
    api_key: ApiKeyDep,
    state: JobState | None = None,
    kind: JobKind | None = None,
    scene_id: Annotated[str | None, Query(min_length=1, max_length=64)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE)] = DEFAULT_PAGE_SIZE,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> JobList:
    """Jobs, newest first, filtered by state, kind and scene."""
    query = select(Job)
    if state is not None:
        query = query.where(Job.state == state.value)
    if kind is not None:
        query = query.where(Job.kind == kind.value)
    if scene_id is not None:
        query = query.where(Job.scene_id == scene_id)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)).all()
    return JobList(items=[job_summary(row) for row in rows], total=total, limit=limit, offset=offset)


@router.get("/jobs/{job_id}", response_model=JobPublic, responses=error_responses(401, 404, 422))
def get_job(job_id: IdPath, session: SessionDep, api_key: ApiKeyDep) -> ModelResponse:
    """A job: state, progress, stage, timings, error, attempts."""
    # Plain rows, not ORM objects: this is what pollers hit, and the identity map would only cost CPU here.
    job = session.execute(select(Job.__table__).where(Job.id == job_id)).first()
    if job is None:
        raise not_found("job", job_id)
    stages = session.execute(
        select(JobStage.__table__).where(JobStage.job_id == job_id).order_by(JobStage.position)
    ).all()
    return ModelResponse(job_public(job, stages))


@router.post("/jobs/{job_id}/cancel", response_model=JobPublic, responses=error_responses(401, 404, 409, 422))
def cancel_job(job_id: IdPath, services: ServicesDep, session: SessionDep, api_key: ApiKeyDep) -> JobPublic:
    """Cancel a queued or running job (running work stops at its next check); 409 once it has finished."""
    job = session.get(Job, job_id, with_for_update=True)
    if job is None:
        raise not_found("job", job_id)
    if not states.cancel_job(session, job_id, utcnow()):
        raise ApiError(409, "job_finished", f"job {job_id} is already {job.state}")
    if job.kind == JobKind.validate_scene.value and job.scene_id is not None:
        # A scene whose validation will never run is not left pending for ever (jobs on it would wait).
        session.execute(
            update(Scene)
            .where(Scene.id == job.scene_id, Scene.validation_status == ValidationStatus.pending.value)
            .values(validation_status=ValidationStatus.invalid.value, validated_at=utcnow(),
                    validation_error=f"its validation job {job_id} was cancelled; upload the scene again")
        )
    session.commit()
    session.expire_all()  # the job and its stages as the UPDATEs left them
    try:
        services.dispatcher.revoke(job_id)
    except DispatchError:
        pass  # workers check the job state before and while they run; the revoke only saves them the trip
    return job_public(job)
