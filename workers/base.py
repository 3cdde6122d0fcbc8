"""The base task of every farm task: job state is handled here, once.

A task receives ids only (a `services.contracts` payload). `JobTask.__call__`:

1. validates the payload and loads the job; a job that finished or was cancelled is skipped;
2. for a task that opens its stage: waits (by retrying) for the jobs it depends on, then marks the job and the
   stage running and counts one more attempt;
3. runs the adapter `run(ctx) -> Outcome` (a thin call into lens_core that stores its result);
4. records what happened: `Outcome.stage_done` finishes the stage with a conditional UPDATE (exactly one task
   can win it) and sends the next pipeline stage, or writes the job manifest and marks the job succeeded;
   `Outcome.continues` leaves the stage to later tasks (the render fan-out); `JobCancelled` (the adapter saw
   the API's cancel flag) stops quietly; a stage past its wall-time limit (`LENS_STAGE_WALL_TIME_S`) fails with
   `wall_time_exceeded`; `JobFailure` fails the job with its stable reason; transient errors
   (storage, database, broker) are retried with backoff, then fail the job; anything else fails it as
   `worker_error` and is re-raised so that the worker logs the traceback.

While a task that opens a stage runs (render chunks aside, which hold their own), it holds the stage's lease,
renewed from a thread (`workers.leases.StageLeaseKeeper`): a worker that dies leaves a lease that lapses within
`LENS_STAGE_LEASE_S`, and the reconciler sends the stage again.

Adapters talk to the job store only through `JobContext` (progress, cancellation checks, sending tasks).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

from celery import Task
from celery.exceptions import Retry
from pydantic import BaseModel, ValidationError
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from services.contracts import JobPayload
from services.db import Scene, utcnow
from services.dispatch import send_task
from services.domain.stages import STAGE_TASKS, TaskName, next_stage, stage_task_id
from services.domain.vocabulary import TERMINAL_STATES, ErrorReason, JobKind, JobState, Stage, ValidationStatus
from services.storage import ObjectNotFound, ObjectStore, StorageError
from services.storage.keys import job_manifest_key, job_prefix
from services.storage.manifest import write_manifest
from workers import jobstate
from workers.jobstate import ChunkClaim, JobRecord
from workers.leases import StageLeaseKeeper
from workers.runtime import WorkerServices, process_name
from workers.settings import WorkerSettings

try:
    from enum import StrEnum  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    from backports.strenum import StrEnum

log = logging.getLogger("lens.workers")

SENT_AT_HEADER = "lens_sent_at"
"""Message header: when the task was sent (epoch seconds), to measure queueing."""


class Outcome(StrEnum):
    """What an adapter's run means for its stage."""

    stage_done = "stage_done"
    """The stage finished: start the next pipeline stage, or finish the job."""
    continues = "continues"
    """Other tasks carry the stage on (plan_render fans out chunks; a chunk is one of many)."""


class JobFailure(Exception):
    """The job cannot succeed. `reason` is a stable machine name (shown as error.reason by the API)."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        self.message = message
        super().__init__(f"{reason}: {message}")


class JobCancelled(Exception):
    """The job was cancelled (through the API) while this task ran."""


class WaitForDependencies(Exception):
    """A job this one depends on has not finished yet."""


class LeaseLost(Exception):
    """The render chunk this task claimed is no longer its own: its lease expired and the reconciler handed it to
    another worker. The task stops without recording anything (the new owner carries the chunk on)."""


TRANSIENT_ERRORS = (StorageError, OperationalError, DBAPIError)
"""Errors worth a retry: the store, the database or the broker could not be reached."""


def error_reason(exc: BaseException) -> ErrorReason | None:
    """The stable reason for an error; None for a transient one (retried)."""
    from kombu.exceptions import OperationalError as BrokerError

    from lens_core.datasets import SceneError
    from services.archives import ArchiveError

    if isinstance(exc, ObjectNotFound):
        return ErrorReason.input_missing
    if isinstance(exc, TRANSIENT_ERRORS + (BrokerError,)):
        return None
    if isinstance(exc, SceneError | ArchiveError):
        return ErrorReason.scene_invalid
    if isinstance(exc, ValueError):  # every lens_core input error is one, and names the field and the problem
        return ErrorReason.invalid_input
    return ErrorReason.worker_error


def keeps_resume_checkpoint(exc: BaseException) -> bool:
    """Whether a stage that ended with `exc` is carried on later (a retry of a transient error, a stage handed to
    another worker, a worker shutting down), so its resume checkpoint (`workers.resume`) is kept."""
    return not isinstance(exc, Exception) or isinstance(exc, LeaseLost | Retry) or error_reason(exc) is None


def transient_reason(exc: BaseException) -> ErrorReason:
    """The stable reason of a transient error (the store, the database or the broker unreachable)."""
    if isinstance(exc, StorageError):
        return ErrorReason.storage_unavailable
    if isinstance(exc, OperationalError | DBAPIError):
        return ErrorReason.database_unavailable
    return ErrorReason.broker_unavailable


@dataclass(frozen=True)
class SceneRecord:
    """What a task needs of a scene row."""

    id: str
    name: str
    format: str
    archive_key: str
    validation_status: str
    validation_error: str | None


@dataclass
class JobContext:
    """What an adapter may use: the job, the stores, progress, cancellation and task sending."""

    task: JobTask
    services: WorkerServices
    payload: BaseModel
    stage: str | None
    job: JobRecord | None = None
    chunk: ChunkClaim | None = None
    """The render chunk a `lens.render_chunk` task claimed."""
    worker: str = ""
    started_at: float = field(default_factory=time.time)
    """When the task began (epoch seconds)."""
    last_cancel_check: float = 0.0
    deadline: float | None = None
    """When the stage passes its wall-time limit (epoch seconds), counted from its first start; None: no limit
    known (the task does not open a stage)."""
    lease: StageLeaseKeeper | None = None
    """The stage's lease while the task holds it."""

    @property
    def job_id(self) -> str:
        return self.payload.job_id

    @property
    def settings(self) -> WorkerSettings:
        return self.services.settings

    @property
    def store(self) -> ObjectStore:
        return self.services.store

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self.services.db.session() as session:
            yield session

    # ---- progress and cancellation -------------------------------------------------------------------------
    def progress(self, done: int, total: int) -> None:
        """Set the stage's (and the job's) progress; raises JobCancelled when the job was cancelled."""
        with self.session() as session:
            state = jobstate.set_progress(session, self.job_id, self.stage, done, total)
        self._raise_if_cancelled(state)

    def advance(self, count: int = 1) -> None:
        """Count `count` more items done; raises JobCancelled when the job was cancelled (one statement)."""
        with self.session() as session:
            state = jobstate.add_progress(session, self.job_id, self.stage, count)
        self._raise_if_cancelled(state)

    def advance_chunk(self) -> None:
        """One more view of the claimed chunk is stored: renew the chunk's lease and count the view, in one
        transaction. LeaseLost when the chunk was handed to another worker (the view is not counted: the new owner
        finds it stored), JobCancelled when the job was cancelled."""
        with self.session() as session:
            if not jobstate.touch_chunk(session, self.job_id, self.chunk.index, self.worker, utcnow()):
                raise LeaseLost(f"render chunk {self.chunk.index} of job {self.job_id} is no longer {self.worker}'s")
            state = jobstate.add_progress(session, self.job_id, self.stage, 1)
        self._raise_if_cancelled(state)

    def check_cancelled(self) -> None:
        """Raise JobCancelled when the job was cancelled."""
        with self.session() as session:
            state = jobstate.job_state(session, self.job_id)
        self._raise_if_cancelled(state)

    def cancel_requested(self) -> bool:
        """Whether the stage should stop: the job was cancelled (the job store is asked at most every
        `cancel_check_interval_s`), the stage passed its wall-time limit, or its lease was handed to another
        worker. A `should_stop` callback for long lens_core loops; `stop` then raises what the stop means."""
        if self.out_of_time() or (self.lease is not None and self.lease.lost.is_set()):
            return True
        now = time.monotonic()
        if now - self.last_cancel_check < self.settings.cancel_check_interval_s:
            return False
        self.last_cancel_check = now
        with self.session() as session:
            return jobstate.job_state(session, self.job_id) == JobState.cancelled

    def out_of_time(self) -> bool:
        """Whether the stage is past its wall-time limit."""
        return self.deadline is not None and time.time() >= self.deadline

    def wall_time_failure(self) -> JobFailure:
        limit = self.settings.wall_time_s(self.stage)
        return JobFailure(ErrorReason.wall_time_exceeded,
                          f"stage {self.stage} ran past its wall-time limit of {limit:g} s (LENS_STAGE_WALL_TIME_S, "
                          "LENS_STAGE_WALL_TIME_LIMITS)")

    def stop(self, where: str | None = None) -> None:
        """A long loop stopped because `cancel_requested` answered True: raise why (JobFailure
        `wall_time_exceeded`, JobCancelled, or LeaseLost when the stage was handed to another worker)."""
        if where:
            self.info(where)
        if self.out_of_time():
            raise self.wall_time_failure()
        with self.session() as session:
            state = jobstate.job_state(session, self.job_id)
        if state == JobState.running and self.lease is not None and self.lease.lost.is_set():
            raise LeaseLost(f"stage {self.stage} of job {self.job_id} is no longer {self.worker}'s")
        self._raise_if_cancelled(state)
        raise JobCancelled(self.job_id)

    def _raise_if_cancelled(self, state: JobState | None) -> None:
        if state == JobState.cancelled:
            raise JobCancelled(self.job_id)
        if state == JobState.running and self.out_of_time():
            raise self.wall_time_failure()
        if state is None or state in TERMINAL_STATES:
            raise JobFailure("job_finished", f"job {self.job_id} is {state} while a task still ran")

    # ---- inputs ---------------------------------------------------------------------------------------------
    def scene_record(self, scene_id: str | None) -> SceneRecord:
        if scene_id is None:
            raise JobFailure("invalid_input", f"job {self.job_id} has no scene")
        with self.session() as session:
            scene = session.get(Scene, scene_id)
            if scene is None:
                raise JobFailure("input_missing", f"scene {scene_id} no longer exists")
            return SceneRecord(scene.id, scene.name, scene.format, scene.archive_key, scene.validation_status,
                               scene.validation_error)

    def load_scene(self, scene_id: str | None):
        """The job's scene as a lens_core Scene, read from its extracted archive (cached on this machine)."""
        from lens_core.datasets import load_scene

        record = self.scene_record(scene_id)
        if record.validation_status == "invalid":
            raise JobFailure("scene_invalid", f"scene {record.id} failed validation: {record.validation_error}")
        root = self.services.files.scene_root(record.id, record.archive_key)
        return load_scene(root, format=record.format)

    @contextmanager
    def workdir(self) -> Iterator[Path]:
        """A scratch folder for lens_core outputs, removed afterwards."""
        with self.services.files.workdir() as folder:
            yield Path(folder)

    # ---- dispatch ---------------------------------------------------------------------------------------------
    def send(self, task: TaskName, payload: BaseModel, task_id: str) -> None:
        """Send `task` (ids only) to its queue at the job's priority."""
        priority = self.job.priority if self.job is not None else 5
        send_task(self.task.app, task, payload, task_id, priority, headers={SENT_AT_HEADER: time.time()})

    def info(self, message: str) -> None:
        log.info("job %s %s: %s", self.job_id, self.stage or self.task.name, message)


class JobTask(Task):
    """Base class of the farm's tasks (see the module docstring). Subclasses set the class attributes."""

    typing = False
    stage: str | None = None
    """The job stage this task works on (None: the pipeline entry, which starts the first stage)."""
    opens_stage = True
    """The task starts its stage: waits for dependencies, marks the job and the stage running."""
    closes_stage = True
    """Outcome.stage_done from this task finishes the stage."""
    payload_model: type[BaseModel] = JobPayload
    """The pydantic model of the keyword arguments."""

    @property
    def services(self) -> WorkerServices:
        return self.app.lens_services

    def __call__(self, **kwargs):
        try:
            payload = self.payload_model.model_validate(kwargs)
        except ValidationError as exc:
            log.error("%s: dropped a message with bad arguments %r: %s", self.name, kwargs, exc)
            return None
        ctx = JobContext(self, self.services, payload, self.stage, worker=process_name(self.request.hostname))
        started = time.perf_counter()
        try:
            if not self.begin(ctx):
                return None
            with self.holding(ctx):
                self.end(ctx, self.run(ctx))
        except Retry:
            raise
        except WaitForDependencies as exc:
            ctx.info(f"waiting for {exc}")
            raise self.retry(countdown=ctx.settings.dependency_poll_s, max_retries=None) from None
        except JobCancelled:
            self.cancelled(ctx)
        except LeaseLost as exc:
            ctx.info(f"stopped: {exc}")
        except JobFailure as exc:
            self.failed(ctx, exc)
        except Exception as exc:
            self.error(ctx, exc)
        finally:
            self.services.metrics.task_duration.labels(self.name).observe(time.perf_counter() - started)
        return None

    # ---- hooks ----------------------------------------------------------------------------------------------------
    def holding(self, ctx: JobContext) -> AbstractContextManager:
        """What the task holds while it runs and records its outcome: the stage's lease for a task that opens a
        stage (a render chunk: the chunk's lease; the render stage itself is leased chunk by chunk)."""
        if not self.opens_stage or self.stage is None or self.stage == Stage.render:
            return nullcontext()
        ctx.lease = StageLeaseKeeper(ctx.services.db, ctx.job_id, self.stage, ctx.worker, ctx.settings.stage_lease_s)
        return ctx.lease

    def begin(self, ctx: JobContext) -> bool:
        """Load the job and mark it running; False skips the task."""
        with ctx.session() as session:
            ctx.job = jobstate.load_job(session, ctx.job_id)
        job = ctx.job
        if job is None:
            log.warning("%s: job %s does not exist; message dropped", self.name, ctx.job_id)
            return False
        if job.state in TERMINAL_STATES:
            ctx.info(f"skipped: the job is {job.state}")
            return False
        stage_state = job.stages.get(self.stage) if self.stage is not None else None
        if stage_state in TERMINAL_STATES:
            ctx.info(f"skipped: stage {self.stage} is {stage_state}")
            if stage_state == JobState.succeeded:
                self.resend_next_stage(ctx)
            return False
        if not self.opens_stage:
            return job.state == JobState.running
        self.check_dependencies(ctx)
        with ctx.session() as session:
            started = jobstate.mark_running(session, job.id, self.stage, utcnow(), ctx.worker,
                                            current=not self.starts_beside(ctx))
            stage_started = None if self.stage is None else jobstate.stage_started_at(session, job.id, self.stage)
        if stage_started is not None:
            ctx.deadline = stage_started.timestamp() + ctx.settings.wall_time_s(self.stage)
        return started

    def starts_beside(self, ctx: JobContext) -> bool:
        """Whether this stage starts beside the job's current stage, which stays current (a streaming pipeline's
        trainer beside rendering: `workers.trainer.tasks`)."""
        return False

    def check_dependencies(self, ctx: JobContext) -> None:
        """Raise WaitForDependencies while a job this one depends on runs or its scene's validation is pending,
        JobFailure when one failed or the scene is invalid: no stage runs on a scene that is not valid."""
        if ctx.job.scene_id is not None and ctx.job.kind != JobKind.validate_scene:
            with ctx.session() as session:
                scene = session.get(Scene, ctx.job.scene_id)
                status, problem = (None, None) if scene is None else (scene.validation_status, scene.validation_error)
            # (A deleted scene is no business of this check: a stage that reads it fails with input_missing.)
            if status == ValidationStatus.invalid:
                raise JobFailure("scene_invalid", f"scene {ctx.job.scene_id} failed validation: {problem}")
            if status == ValidationStatus.pending:
                raise WaitForDependencies(f"the validation of scene {ctx.job.scene_id}")
        if not ctx.job.depends_on:
            return
        with ctx.session() as session:
            states = jobstate.job_states(session, ctx.job.depends_on)
        for job_id in ctx.job.depends_on:
            state = states.get(job_id)
            if state is None or state in (JobState.failed, JobState.cancelled):
                raise JobFailure("dependency_failed", f"job {job_id} this job depends on is {state or 'deleted'}")
        waiting = [job_id for job_id in ctx.job.depends_on if states[job_id] != JobState.succeeded]
        if waiting:
            raise WaitForDependencies(", ".join(waiting))

    def next_stage(self, job: JobRecord) -> Stage | None:
        """The stage after this task's in the job's stage graph (`services.domain.stages`), or None when this
        stage ends the job."""
        return next_stage(job.kind, self.stage)

    def end(self, ctx: JobContext, outcome: Outcome | None) -> None:
        """Record the adapter's outcome (see Outcome)."""
        if outcome != Outcome.stage_done or not self.closes_stage:
            return
        next_stage = self.next_stage(ctx.job)
        if next_stage is None:
            stored = write_job_manifest(ctx.store, ctx.job)
            with ctx.session() as session:
                now = utcnow()
                won = jobstate.finish_stage(session, ctx.job_id, self.stage, None, now)
                if won:
                    jobstate.succeed_job(session, ctx.job_id, now)
                    jobstate.record_artifact_bytes(session, ctx.job_id, stored)
                    self.record_stage_duration(ctx, session, now)
            ctx.info("job succeeded" if won else "stage already finished by another task")
            return
        stored = sum(info.size for info in ctx.store.list(job_prefix(ctx.job_id)))
        with ctx.session() as session:
            now = utcnow()
            won = jobstate.finish_stage(session, ctx.job_id, self.stage, next_stage, now)
            if won:
                jobstate.record_artifact_bytes(session, ctx.job_id, stored)
                self.record_stage_duration(ctx, session, now)
                next_state = jobstate.stage_state(session, ctx.job_id, next_stage)
        if won and next_state == JobState.queued:
            self.send_stage(ctx, next_stage)
        elif won:
            ctx.info(f"next stage {next_stage} is already {next_state}")

    def record_stage_duration(self, ctx: JobContext, session: Session, now) -> None:
        """The stage this task just finished, start to end, into `lens_stage_duration_seconds`."""
        if self.stage is None:
            return
        started = jobstate.stage_started_at(session, ctx.job_id, self.stage)
        if started is not None:
            seconds = max((now - started).total_seconds(), 0.0)
            self.services.metrics.stage_duration.labels(self.stage).observe(seconds)

    def send_stage(self, ctx: JobContext, stage: str) -> None:
        ctx.info(f"next stage {stage}")
        ctx.send(STAGE_TASKS[stage], JobPayload(job_id=ctx.job_id), stage_task_id(ctx.job_id, stage))

    def resend_next_stage(self, ctx: JobContext) -> None:
        """A redelivered task whose stage already succeeded: send the next stage again if it never started (the
        previous delivery may have stopped between finishing the stage and sending the next one)."""
        next_stage = self.next_stage(ctx.job)
        if next_stage is not None and ctx.job.stages.get(next_stage) == JobState.queued:
            self.send_stage(ctx, next_stage)

    def cancelled(self, ctx: JobContext) -> None:
        ctx.info("stopped: the job was cancelled")

    def failed(self, ctx: JobContext, failure: JobFailure) -> None:
        with ctx.session() as session:
            recorded = jobstate.fail_job(session, ctx.job_id, self.stage, failure.reason, failure.message, utcnow())
        if recorded:
            self.services.metrics.stage_failures.labels(self.stage or "pipeline", failure.reason).inc()
        log.error("job %s %s failed (%s): %s%s", ctx.job_id, self.stage or self.name, failure.reason,
                  failure.message, "" if recorded else " (the job had already finished)")

    def error(self, ctx: JobContext, exc: Exception) -> None:
        """An exception from the adapter: retry a transient one, else fail the job (re-raising a bug)."""
        reason = error_reason(exc)
        message = f"{type(exc).__name__}: {exc}"
        if reason is None:
            retries = self.request.retries
            if retries < ctx.settings.task_max_retries:
                delay = ctx.settings.retry_delay_s * 2**retries
                log.warning("job %s %s: %s; retry %d in %.1f s", ctx.job_id, self.name, message, retries + 1, delay)
                raise self.retry(countdown=delay, max_retries=ctx.settings.task_max_retries) from exc
            reason = transient_reason(exc)
        self.failed(ctx, JobFailure(reason, message))
        if reason == ErrorReason.worker_error:
            raise exc


def write_job_manifest(store: ObjectStore, job: JobRecord) -> int:
    """`jobs/{id}/manifest.json`: every artifact of the job, written after all of them. Returns the bytes stored
    under the job's prefix, the manifest included."""
    key = job_manifest_key(job.id)
    objects = [info for info in store.list(job_prefix(job.id)) if info.key != key]
    manifest = write_manifest(store, key, objects, {"job_id": job.id, "kind": job.kind.value, "scene_id": job.scene_id})
    return manifest.size + sum(info.size for info in objects)
