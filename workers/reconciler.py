"""The reconciler: sends again the work whose broker message was lost, from the state in the job store.

Job state lives in the database; Redis only carries messages. A Redis without persistence forgets every queued
and unacknowledged message when it restarts, and a killed worker's message waits in Redis's unacked set until
the visibility timeout (hours). Each pass (`Reconciler.run_once`) reads the active work from the job store and
the task ids present in the broker (waiting in a queue, or delivered and not yet acknowledged), then:

0. every dispatch outbox record still unsent whose next attempt has come (the API could not reach the broker,
   or died between its commit and its send) is sent, backing off after each failure (`LENS_DISPATCH_RETRY_S`,
   doubled up to `LENS_DISPATCH_RETRY_MAX_S`); a record whose job has ended is closed unsent
   (`services.domain.outbox`);
1. a running render chunk whose lease expired (no heartbeat for `LENS_CHUNK_LEASE_S`) lost its worker: it goes
   back to queued with that reason and is sent again, or, once it was started `LENS_CHUNK_MAX_ATTEMPTS` times,
   fails its job naming the chunk (a chunk that kills every worker it meets); in a job that already ended it
   is marked cancelled;
2. a queued render chunk of a running job with no message, last sent more than `LENS_RECONCILE_GRACE_S` ago,
   is sent again;
3. a queued job (dispatched, never started) whose entry task is missing is sent again;
4. a running job whose current stage is queued (a pipeline's next stage, or a stage requeued by 7.) and whose stage
   task is missing gets it;
5. a running render stage whose plan is missing (no ledger yet) or whose finaliser is missing (every chunk
   succeeded) gets that task again;
6. every `LENS_GC_INTERVAL_S`, garbage: objects under `scenes/{id}/` whose scene has no row (a failed upload, an
   API killed between the store and the job store) and `.tmp-*` partial writes of killed writers, both last
   modified more than `LENS_GC_GRACE_S` ago, are removed from the object store; cached scenes of this machine
   whose rows are gone are dropped (`workers.files`);
7. a running stage other than rendering (NeRF-W training, the poses plan, CoordiNet training, a scene's
   validation) whose lease lapsed (no heartbeat for `LENS_STAGE_LEASE_S`: its worker was killed or lost) goes back
   to queued and its task is sent again, where NeRF-W and CoordiNet training resume from their last checkpoint
   (`workers.resume`); once the stage was started `LENS_CHUNK_MAX_ATTEMPTS` times it fails its job instead
   (`worker_lost`, naming the stage and the cap). The render stage is leased chunk by chunk (1.);
8. a running stage past its wall-time limit (`LENS_STAGE_WALL_TIME_S`, `LENS_STAGE_WALL_TIME_LIMITS`) by more than
   a lease fails its job with `wall_time_exceeded` (its worker stops by itself at the limit when it can; this
   catches one that cannot, and a render stage, whose chunks do not check the limit).

Each re-send is claimed first by a conditional UPDATE (the row still stale), so several reconcilers (one in
every worker consuming `cpu`) send a lost message once; a duplicate that slips through is harmless, because
tasks are idempotent and a chunk has one owner at a time (`services.domain.states.claim_chunk`).

A running stage whose worker is alive but which has no message (a broker restart) is not re-sent: its lease is
renewed, and the worker finishes it.

Runs inside every `lens worker` that consumes `cpu` (`ReconcilerStep`, every `LENS_RECONCILE_INTERVAL_S`), or
alone: `python -m workers.reconciler [--once] [--interval S]`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta

import redis
from celery import bootsteps
from pydantic import BaseModel
from sqlalchemy import case, func, select, update
from sqlalchemy.orm import Session

from services.contracts import BROKER_TRANSPORT_OPTIONS, JobPayload, RenderChunkPayload, ValidateScenePayload
from services.db import Database, Job, JobStage, RenderChunk, utcnow
from services.dispatch import Dispatcher, DispatchError
from services.domain import outbox, states
from services.domain.stages import ENTRY_TASKS, STAGE_TASKS, Queue, TaskName, stage_task_id
from services.domain.vocabulary import ErrorReason, JobKind, JobState, Stage
from services.storage import open_store
from services.storage.keys import SCENES, scene_prefix
from workers.files import LocalFiles
from workers.runtime import existing_scenes
from workers.settings import WorkerSettings, load_worker_settings
from workers.tasks.render import RENDER_STAGE, chunk_cap_message, chunk_task_id, finalize_task_id

log = logging.getLogger("lens.reconciler")

UNACKED_KEY = "unacked"
"""Kombu's Redis hash of delivered, unacknowledged messages (delivery tag -> [message, exchange, routing key])."""
UNACKED_INDEX_KEY = "unacked_index"
"""Kombu's Redis sorted set of the same delivery tags, scored by delivery time (Unix seconds)."""
_LIST_PAGE = 1000


def queue_keys(queue: str) -> list[str]:
    """Redis list keys of a queue, one per priority step (kombu: the name for priority 0, `name<sep>N` above)."""
    sep = BROKER_TRANSPORT_OPTIONS["sep"]
    return [queue if step == 0 else f"{queue}{sep}{step}" for step in BROKER_TRANSPORT_OPTIONS["priority_steps"]]


def _message_id(raw: bytes | str) -> str | None:
    try:
        message = json.loads(raw)
    except ValueError:
        return None
    if isinstance(message, list):  # an unacked entry: [message, exchange, routing key]
        message = message[0] if message else {}
    headers = message.get("headers") if isinstance(message, dict) else None
    return headers.get("id") if isinstance(headers, dict) else None


def broker_task_ids(client: redis.Redis, key_prefix: str = "", queues: Iterable[str] = tuple(Queue),
                    unacked_max_age_s: float | None = None, now: float | None = None) -> set[str]:
    """Ids of every task in the broker: waiting in one of `queues` (any priority) or delivered and unacked.

    unacked_max_age_s: leave out messages delivered longer ago than this (Kombu's `unacked_index` holds each
    delivery's time). A SIGKILLed worker's message stays unacked until the visibility timeout (hours) while
    nobody works on it, so counting it as present would hide lost work; the callers only ask about short
    tasks (render plans, finalisers, stage openers, queued chunks), which a live worker acknowledges or
    starts (and records in the job store) within seconds, and a re-send of one is harmless (idempotent).
    """
    ids: set[str] = set()
    for queue in queues:
        for key in queue_keys(str(queue)):
            start = 0
            while page := client.lrange(key_prefix + key, start, start + _LIST_PAGE - 1):
                ids.update(filter(None, map(_message_id, page)))
                start += _LIST_PAGE
    too_old: set[bytes] = set()
    if unacked_max_age_s is not None:
        cutoff = (time.time() if now is None else now) - unacked_max_age_s
        too_old = set(client.zrangebyscore(key_prefix + UNACKED_INDEX_KEY, "-inf", cutoff))
    for tag, raw in client.hscan_iter(key_prefix + UNACKED_KEY):
        if tag not in too_old:
            ids.update(filter(None, [_message_id(raw)]))
    return ids


@dataclass
class ReconcileReport:
    """What one pass did; each list names the task ids sent (or the chunks marked)."""

    lost_chunks: list[str] = field(default_factory=list)
    """Running chunks whose lease expired, sent again."""
    failed_chunks: list[str] = field(default_factory=list)
    """Running chunks whose lease expired at the attempt cap: their job failed."""
    orphaned_chunks: list[str] = field(default_factory=list)
    """Running chunks with an expired lease in a job that had ended: marked cancelled."""
    resent_chunks: list[str] = field(default_factory=list)
    """Queued chunks whose message was missing."""
    resent_jobs: list[str] = field(default_factory=list)
    """Queued jobs whose entry task was missing."""
    resent_stages: list[str] = field(default_factory=list)
    """Stage openers, render plans and finalisers that were missing."""
    lost_stages: list[str] = field(default_factory=list)
    """Running stages whose lease lapsed, sent again (`{job id}:{stage}`)."""
    failed_stages: list[str] = field(default_factory=list)
    """Running stages whose lease lapsed at the attempt cap: their job failed (`worker_lost`)."""
    overdue_stages: list[str] = field(default_factory=list)
    """Running stages past their wall-time limit: their job failed (`wall_time_exceeded`)."""
    outbox_sent: list[str] = field(default_factory=list)
    """Task ids of dispatch outbox records sent."""
    outbox_failed: list[str] = field(default_factory=list)
    """Task ids of dispatch outbox records whose send failed again (tried after the backoff)."""
    orphaned_scenes: list[str] = field(default_factory=list)
    """Scene ids whose stored objects had no scene row: removed."""
    stale_temp_files: list[str] = field(default_factory=list)
    """Partial writes removed from the object store."""
    dropped_cached_scenes: list[str] = field(default_factory=list)
    """Deleted scenes whose extracted files this machine's cache dropped."""

    @property
    def sent(self) -> int:
        return (len(self.lost_chunks) + len(self.resent_chunks) + len(self.resent_jobs) + len(self.resent_stages)
                + len(self.lost_stages) + len(self.outbox_sent))

    @property
    def failed(self) -> int:
        return len(self.failed_chunks) + len(self.failed_stages) + len(self.overdue_stages)


@dataclass(frozen=True)
class _Chunk:
    job_id: str
    index: int
    first_pose: int
    pose_count: int
    attempts: int
    worker: str | None
    heartbeat_at: datetime | None
    job_state: str
    priority: int


@dataclass(frozen=True)
class _Stage:
    job_id: str
    kind: str
    scene_id: str | None
    name: str
    worker: str | None
    heartbeat_at: datetime | None
    started_at: datetime | None
    attempts: int
    """Starts of the job's current stage (`jobs.attempts`)."""
    priority: int


class Reconciler:
    """One job store and one broker; `run_once` is a pass (see the module docstring)."""

    def __init__(self, settings: WorkerSettings) -> None:
        self.settings = settings
        self.last_gc: datetime | None = None
        """When this reconciler last collected garbage (`collect_garbage`)."""
        self.db = Database(settings.resolved_database_url)
        self.dispatcher = Dispatcher(settings.broker_url, settings.broker_timeout_s, settings.broker_key_prefix)
        self.redis = redis.Redis.from_url(settings.broker_url, socket_timeout=settings.broker_timeout_s * 5,
                                          socket_connect_timeout=settings.broker_timeout_s)

    def close(self) -> None:
        self.redis.close()
        self.dispatcher.close()
        self.db.dispose()

    def run_once(self, now: datetime | None = None) -> ReconcileReport:
        """One pass. The job store is read before the broker, so work that starts in between is seen as running
        (or as present in the broker), never as lost."""
        now = now or utcnow()
        report = ReconcileReport()
        self._send_outbox(now, report)
        lease_cutoff = now - timedelta(seconds=self.settings.chunk_lease_s)
        grace_cutoff = now - timedelta(seconds=self.settings.reconcile_grace_s)
        with self.db.session() as session:
            stale_running = self._chunks(session, JobState.running, lease_cutoff)
            stale_queued = self._chunks(session, JobState.queued, grace_cutoff)
            queued_jobs = session.execute(
                select(Job.id, Job.kind, Job.scene_id, Job.priority)
                .where(Job.state == JobState.queued.value, Job.dispatched_at.is_not(None),
                       Job.dispatched_at < grace_cutoff)
            ).all()
            waiting_in_outbox = outbox.unsent_jobs(session, [row.id for row in queued_jobs])
            stale_running_jobs = session.execute(
                select(Job.id, Job.kind, Job.stage, Job.priority)
                .where(Job.state == JobState.running.value, Job.updated_at < grace_cutoff)
            ).all()
            stage_states = self._stage_states(session, [row.id for row in stale_running_jobs])
            running_stages = self._running_stages(session)
        present = broker_task_ids(self.redis, self.settings.broker_key_prefix,
                                  unacked_max_age_s=self.settings.reconcile_grace_s, now=now.timestamp())
        for chunk in stale_running:
            self._lost_chunk(chunk, now, lease_cutoff, report)
        for chunk in stale_queued:
            if chunk.job_state == JobState.running.value and chunk_task_id(chunk.job_id, chunk.index) not in present:
                self._resend_queued_chunk(chunk, now, grace_cutoff, report)
        for job in queued_jobs:
            if job.id not in present and job.id not in waiting_in_outbox:
                self._resend_entry(job, now, grace_cutoff, report)
        for job in stale_running_jobs:
            self._resend_stage(job, stage_states.get(job.id, {}), present, now, grace_cutoff, report)
        stage_cutoff = now - timedelta(seconds=self.settings.stage_lease_s)
        for stage in running_stages:
            if not self._overdue_stage(stage, now, report) and stage.name != RENDER_STAGE \
                    and stage.heartbeat_at is not None and stage.heartbeat_at < stage_cutoff:
                self._lost_stage(stage, now, stage_cutoff, report)
        interval = self.settings.gc_interval_s
        if interval > 0 and (self.last_gc is None or (now - self.last_gc).total_seconds() >= interval):
            self.collect_garbage(now, report)
        return report

    # ---- garbage ---------------------------------------------------------------------------------------------------
    def collect_garbage(self, now: datetime, report: ReconcileReport | None = None) -> ReconcileReport:
        """Step 6: orphaned uploads and stale partial writes in the object store, deleted scenes in this machine's
        scene cache."""
        report = report or ReconcileReport()
        cutoff = now - timedelta(seconds=self.settings.gc_grace_s)
        store = open_store(self.settings.resolved_storage_url, self.settings.s3_endpoint_url, self.settings.s3_region)
        newest: dict[str, datetime | None] = {}
        for info in store.list(f"{SCENES}/"):
            parts = info.key.split("/")
            if len(parts) < 3:
                continue
            seen = newest.get(parts[1])
            newest[parts[1]] = info.modified if seen is None or (info.modified and info.modified > seen) else seen
        candidates = [scene_id for scene_id, modified in newest.items() if modified is not None and modified < cutoff]
        live = existing_scenes(self.db, candidates) if candidates else set()
        for scene_id in candidates:
            if scene_id not in live:
                store.delete_prefix(scene_prefix(scene_id))
                log.warning("reconciler: removed the stored objects of scene %s, which has no row", scene_id)
                report.orphaned_scenes.append(scene_id)
        report.stale_temp_files.extend(store.remove_stale_temp_files(cutoff))
        files = LocalFiles(store, self.settings.resolved_cache_dir, self.settings.archive_limits)
        report.dropped_cached_scenes.extend(files.drop_deleted_scenes(lambda ids: existing_scenes(self.db, ids)))
        self.last_gc = now
        return report

    def _send_outbox(self, now: datetime, report: ReconcileReport) -> None:
        """Step 0: send the due dispatch outbox records, each claimed first (one reconciler of several sends it)."""
        delay = self.settings.dispatch_retry_delay_s
        with self.db.session() as session:
            records = outbox.due(session, now)
        for record in records:
            with self.db.session() as session:
                if not outbox.claim(session, record, now, delay):
                    continue
                if not outbox.needs_send(record):
                    outbox.close_without_send(session, record, now)
                    continue
            try:
                self.dispatcher.send(record.task, record.payload, record.task_id, record.priority)
            except DispatchError as exc:
                with self.db.session() as session:
                    outbox.mark_failed(session, record.job_id, str(exc), now, delay, record.id)
                log.warning("reconciler: outbox %s (job %s): send %d failed: %s", record.task_id, record.job_id,
                            record.attempts + 1, exc)
                report.outbox_failed.append(record.task_id)
                break  # the broker is down: the other records wait for the next pass, not a timeout each
            with self.db.session() as session:
                outbox.mark_sent(session, record.job_id, utcnow(), record.id)
            log.warning("reconciler: outbox %s (job %s) sent after %d failed sends", record.task_id, record.job_id,
                        record.attempts)
            report.outbox_sent.append(record.task_id)

    # ---- reading ---------------------------------------------------------------------------------------------------
    def _chunks(self, session: Session, state: JobState, cutoff: datetime) -> list[_Chunk]:
        rows = session.execute(
            select(RenderChunk.job_id, RenderChunk.index, RenderChunk.first_pose, RenderChunk.pose_count,
                   RenderChunk.attempts, RenderChunk.worker, RenderChunk.heartbeat_at, Job.state, Job.priority)
            .join(Job, Job.id == RenderChunk.job_id)
            .where(RenderChunk.state == state.value, states.stale(RenderChunk.heartbeat_at, cutoff))
            .order_by(RenderChunk.job_id, RenderChunk.index)
        ).all()
        return [_Chunk(*row) for row in rows]

    def _running_stages(self, session: Session) -> list[_Stage]:
        """Every running stage of a running job."""
        rows = session.execute(
            select(JobStage.job_id, Job.kind, Job.scene_id, JobStage.name, JobStage.worker, JobStage.heartbeat_at,
                   JobStage.started_at, Job.attempts, Job.priority)
            .join(Job, Job.id == JobStage.job_id)
            .where(JobStage.state == JobState.running.value, Job.state == JobState.running.value)
            .order_by(JobStage.job_id, JobStage.position)
        ).all()
        return [_Stage(*row) for row in rows]

    def _stage_states(self, session: Session, job_ids: list[str]) -> dict[str, dict[str, tuple[str, int, int]]]:
        """Per job: stage name -> (state, ledger rows, unfinished ledger rows)."""
        if not job_ids:
            return {}
        stages = session.execute(
            select(JobStage.job_id, JobStage.name, JobStage.state).where(JobStage.job_id.in_(job_ids))
        ).all()
        ledger = {
            row.job_id: (row.total, row.unfinished)
            for row in session.execute(
                select(RenderChunk.job_id, func.count().label("total"),
                       func.sum(case((RenderChunk.state != JobState.succeeded.value, 1), else_=0)).label("unfinished"))
                .where(RenderChunk.job_id.in_(job_ids))
                .group_by(RenderChunk.job_id)
            )
        }
        by_job: dict[str, dict[str, tuple[str, int, int]]] = {}
        for row in stages:
            total, unfinished = ledger.get(row.job_id, (0, 0))
            by_job.setdefault(row.job_id, {})[row.name] = (row.state, int(total), int(unfinished or 0))
        return by_job

    # ---- acting ------------------------------------------------------------------------------------------------------
    def _end_lost_chunk(self, chunk: _Chunk, state: JobState, cutoff: datetime, now: datetime, error: str) -> bool:
        """Move a running chunk still stale (so one reconciler of several acts on it) to `state`."""
        with self.db.session() as session:
            return states.end_lost_chunk(session, chunk.job_id, chunk.index, state, cutoff, now, error)

    def _lost_chunk(self, chunk: _Chunk, now: datetime, cutoff: datetime, report: ReconcileReport) -> None:
        task_id = chunk_task_id(chunk.job_id, chunk.index)
        silent = "no heartbeat" if chunk.heartbeat_at is None else \
            f"no heartbeat for {(now - chunk.heartbeat_at).total_seconds():.1f} s"
        reason = f"worker {chunk.worker} lost: {silent} (lease {self.settings.chunk_lease_s:g} s)"
        if chunk.job_state != JobState.running.value:
            if self._end_lost_chunk(chunk, JobState.cancelled, cutoff, now, reason):
                report.orphaned_chunks.append(task_id)
            return
        cap = self.settings.chunk_max_attempts
        if chunk.attempts >= cap:
            message = chunk_cap_message(chunk.index, chunk.first_pose, chunk.pose_count, cap, reason)
            if self._end_lost_chunk(chunk, JobState.failed, cutoff, now, reason):
                with self.db.session() as session:
                    states.fail_job(session, chunk.job_id, RENDER_STAGE, ErrorReason.chunk_failed, message, now)
                log.error("reconciler: job %s failed: %s", chunk.job_id, message)
                report.failed_chunks.append(task_id)
            return
        if self._end_lost_chunk(chunk, JobState.queued, cutoff, now, reason):
            log.warning("reconciler: %s: %s; sent again", task_id, reason)
            self._send(TaskName.render_chunk, RenderChunkPayload(job_id=chunk.job_id, chunk_index=chunk.index),
                       task_id, chunk.priority)
            report.lost_chunks.append(task_id)

    def _overdue_stage(self, stage: _Stage, now: datetime, report: ReconcileReport) -> bool:
        """Fail the job of a stage running a lease past its wall-time limit; whether it did."""
        limit = self.settings.wall_time_s(stage.name)
        started_before = now - timedelta(seconds=limit + self.settings.stage_lease_s)
        if stage.started_at is None or stage.started_at >= started_before:
            return False
        ran = (now - stage.started_at).total_seconds()
        message = (f"stage {stage.name} ran past its wall-time limit of {limit:g} s (LENS_STAGE_WALL_TIME_S, "
                   f"LENS_STAGE_WALL_TIME_LIMITS): running for {ran:.0f} s")
        with self.db.session() as session:
            failed = states.fail_overdue_stage(session, stage.job_id, stage.name, started_before, message, now)
        if failed:
            log.error("reconciler: job %s failed: %s", stage.job_id, message)
            report.overdue_stages.append(f"{stage.job_id}:{stage.name}")
        return failed

    def _lost_stage(self, stage: _Stage, now: datetime, cutoff: datetime, report: ReconcileReport) -> None:
        """A running stage whose lease lapsed: back to queued and sent again, or past the cap its job fails."""
        silent = (now - stage.heartbeat_at).total_seconds()
        reason = (f"worker {stage.worker} lost: no heartbeat for {silent:.1f} s "
                  f"(stage lease {self.settings.stage_lease_s:g} s)")
        name = f"{stage.job_id}:{stage.name}"
        cap = self.settings.chunk_max_attempts
        if stage.attempts >= cap:
            message = (f"stage {stage.name} was started {stage.attempts} times and lost its worker each time "
                       f"(cap LENS_CHUNK_MAX_ATTEMPTS = {cap}); last: {reason}")
            with self.db.session() as session:
                if states.end_lost_stage(session, stage.job_id, stage.name, JobState.failed, cutoff, now, reason):
                    states.fail_job(session, stage.job_id, stage.name, ErrorReason.worker_lost, message, now)
                    report.failed_stages.append(name)
                    log.error("reconciler: job %s failed: %s", stage.job_id, message)
            return
        with self.db.session() as session:
            requeued = states.end_lost_stage(session, stage.job_id, stage.name, JobState.queued, cutoff, now, reason)
        if not requeued:
            return
        kind = JobKind(stage.kind)
        task_id = stage_task_id(stage.job_id, stage.name) if kind == JobKind.pipeline else stage.job_id
        payload: BaseModel = (ValidateScenePayload(job_id=stage.job_id, scene_id=stage.scene_id)
                              if stage.name == Stage.validate_scene and stage.scene_id else
                              JobPayload(job_id=stage.job_id))
        log.warning("reconciler: job %s stage %s: %s; sent again", stage.job_id, stage.name, reason)
        self._send(STAGE_TASKS[stage.name], payload, task_id, stage.priority)
        report.lost_stages.append(name)

    def _resend_queued_chunk(self, chunk: _Chunk, now: datetime, cutoff: datetime, report: ReconcileReport) -> None:
        task_id = chunk_task_id(chunk.job_id, chunk.index)
        with self.db.session() as session:
            claimed = states.touch_stale_queued_chunk(session, chunk.job_id, chunk.index, cutoff, now)
        if claimed:
            log.warning("reconciler: %s is queued but not in the broker; sent again", task_id)
            self._send(TaskName.render_chunk, RenderChunkPayload(job_id=chunk.job_id, chunk_index=chunk.index),
                       task_id, chunk.priority)
            report.resent_chunks.append(task_id)

    def _resend_entry(self, job, now: datetime, cutoff: datetime, report: ReconcileReport) -> None:
        kind = JobKind(job.kind)
        with self.db.session() as session:
            claimed = session.execute(
                update(Job)
                .where(Job.id == job.id, Job.state == JobState.queued.value, Job.dispatched_at < cutoff)
                .values(dispatched_at=now)
            ).rowcount == 1
        if not claimed:
            return
        payload: BaseModel = (ValidateScenePayload(job_id=job.id, scene_id=job.scene_id)
                              if kind == JobKind.validate_scene and job.scene_id else JobPayload(job_id=job.id))
        log.warning("reconciler: job %s is queued but its %s task is not in the broker; sent again", job.id,
                    ENTRY_TASKS[kind].value)
        self._send(ENTRY_TASKS[kind], payload, job.id, job.priority)
        report.resent_jobs.append(job.id)

    def _resend_stage(self, job, stages: dict[str, tuple[str, int, int]], present: set[str], now: datetime,
                      cutoff: datetime, report: ReconcileReport) -> None:
        """A running job idle for longer than the grace: send what should be in the broker and is not."""
        stage = job.stage
        if stage is None or stage not in stages:
            return
        state, chunks, unfinished = stages[stage]
        pipeline = job.kind == JobKind.pipeline.value
        opener_id = stage_task_id(job.id, stage) if pipeline else job.id
        task: TaskName | None = None
        task_id = opener_id
        if state == JobState.queued.value and stage != Stage.validate_scene:  # a pipeline's next stage, or a stage
            # requeued after its lease lapsed (a validation's needs its scene id: 6. sends it)
            task = STAGE_TASKS[stage]
        elif state == JobState.running.value and stage == RENDER_STAGE:
            if chunks == 0:
                task = TaskName.plan_render
            elif unfinished == 0:
                task, task_id = TaskName.finalize_render, finalize_task_id(job.id)
        if task is None or task_id in present:
            return
        with self.db.session() as session:
            claimed = session.execute(
                update(Job)
                .where(Job.id == job.id, Job.state == JobState.running.value, Job.updated_at < cutoff)
                .values(updated_at=now)
            ).rowcount == 1
        if claimed:
            log.warning("reconciler: job %s stage %s: %s is not in the broker; sent again", job.id, stage, task.value)
            self._send(task, JobPayload(job_id=job.id), task_id, job.priority)
            report.resent_stages.append(task_id)

    def _send(self, task: TaskName, payload: BaseModel, task_id: str, priority: int) -> None:
        self.dispatcher.send(task, payload, task_id, priority)


class ReconcilerLoop:
    """Runs `Reconciler.run_once` every `interval_s` in a daemon thread until stopped; a failed pass (broker or
    database down) is logged and tried again at the next tick."""

    def __init__(self, settings: WorkerSettings, interval_s: float | None = None) -> None:
        self.settings = settings
        self.interval_s = interval_s if interval_s is not None else settings.reconcile_interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        reconciler = Reconciler(self.settings)
        try:
            while not self._stop.wait(self.interval_s):
                try:
                    report = reconciler.run_once()
                except Exception as exc:  # the broker or the database is down: next tick
                    log.warning("reconciler: pass failed: %s: %s", type(exc).__name__, exc)
                    continue
                if (report.sent or report.failed or report.orphaned_chunks or report.outbox_failed
                        or report.orphaned_scenes or report.stale_temp_files or report.dropped_cached_scenes):
                    log.info("reconciler: %s", json.dumps(asdict(report)))
        finally:
            reconciler.close()

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="lens-reconciler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.interval_s + 10)
            self._thread = None


class ReconcilerStep(bootsteps.StartStopStep):
    """Worker bootstep: a worker that consumes `cpu` runs the reconciler (unless the interval is 0) as a child
    process, `python -m workers.reconciler --parent-pid PID`.

    Not a thread: a prefork worker forks pool children at any time (at start, and again whenever one dies), and
    a fork taken while a thread of the parent holds a lock (the import lock while SQLAlchemy loads a dialect,
    a logging handler's lock, a connection pool's) leaves the child blocked on that lock for ever. The child
    process shares nothing with the pool; it stops with the worker, and exits by itself when the worker dies.
    """

    def __init__(self, parent, **kwargs) -> None:
        super().__init__(parent, **kwargs)
        self.process: subprocess.Popen | None = None
        settings: WorkerSettings = parent.app.lens_services.settings
        consumed = set(parent.app.amqp.queues.consume_from or ())
        self.enabled = Queue.cpu.value in consumed and settings.reconcile_interval_s > 0

    def start(self, parent) -> None:
        if self.enabled and self.process is None:
            command = [sys.executable, "-m", "workers.reconciler", "--parent-pid", str(os.getpid())]
            self.process = subprocess.Popen(command)

    def stop(self, parent) -> None:
        if self.process is not None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process = None

    shutdown = stop


def wait_while_alive(parent_pid: int | None, stop: threading.Event) -> None:
    """Block until `stop` is set or, with a parent pid, until that process is gone (this one is re-parented)."""
    while not stop.wait(1.0):
        if parent_pid is not None and os.getppid() != parent_pid:
            return


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m workers.reconciler", description=__doc__.splitlines()[0])
    parser.add_argument("--once", action="store_true", help="one pass, print its report as JSON, exit")
    parser.add_argument("--parent-pid", type=int, default=None, help="exit when this process (the worker that "
                        "started this reconciler) is gone")
    parser.add_argument("--interval", type=float, default=None, help="seconds between passes "
                        "[default: LENS_RECONCILE_INTERVAL_S]")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = load_worker_settings()
    if args.once:
        reconciler = Reconciler(settings)
        try:
            print(json.dumps(asdict(reconciler.run_once())))
        finally:
            reconciler.close()
        return 0
    loop = ReconcilerLoop(settings, args.interval if args.interval is not None else settings.reconcile_interval_s or 30)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    loop.start()
    try:
        wait_while_alive(args.parent_pid, stop)
    except KeyboardInterrupt:
        pass
    finally:
        loop.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
