"""The events of a job, derived from its row and its stage rows (`GET /v1/jobs/{id}/events`).

Why derived, not logged: the job store already holds everything an event says (job state, each stage's state,
progress and timestamps, written by the workers and the API in their conditional UPDATEs), and every API process
can read it. Diffing those rows costs the write path nothing (no event table to fill on every progress update,
no second store to keep in step) and needs no coordination between API processes: the stream's `id:` is the
snapshot of what the client has been told (`Snapshot.token`), so any process resumes any client from its
`Last-Event-ID` by diffing that snapshot against the rows it reads now.

A job's events always come in the same order, whenever the client connects: `state queued`, `state running`,
then for each stage that ran `stage running`, `progress` (as it changes: samples, not every update),
`stage succeeded|failed|cancelled` and, after a success, `artifacts`; last the terminal `state`. A client that
connects late or resumes gets the transitions it has not seen, each once; progress skips to the current value.

The job row is read before its stages: a job's terminal UPDATE commits with (or after) its stages', so a job
seen finished has every stage event to show.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any

from lens_core.events import (
    artifacts_fields,
    job_event,
    progress_fields,
    stage_fields,
    state_fields,
)
from services.contracts import JobState

CODES = {
    JobState.queued: "q",
    JobState.running: "r",
    JobState.succeeded: "s",
    JobState.failed: "f",
    JobState.cancelled: "c",
}
"""One letter per state in a snapshot token."""
ANNOUNCED = "a"
"""Stage code: succeeded, and its artifacts event sent."""
UNSEEN = "-"
"""Job code: nothing told yet."""
MAX_TOKEN_LENGTH = 200
_TOKEN = re.compile(r"^([-qrsfc])([qrsfca]{1,32})\.(-1|\d{1,4})\.(\d{1,15})\.(\d{1,15})$")
_STARTED = {JobState.running, JobState.succeeded, JobState.failed}


class BadEventId(ValueError):
    """A Last-Event-ID this job's stream never sent."""


@dataclass(frozen=True)
class Snapshot:
    """What a client has been told about a job: the job's state, each stage's, and the last progress."""

    job: str
    """Job code (CODES, or UNSEEN)."""
    stages: str
    """One code per stage, in order (CODES, or ANNOUNCED)."""
    position: int = -1
    """The stage whose progress was told last (-1: none)."""
    done: int = 0
    total: int = 0

    @classmethod
    def start(cls, stage_count: int) -> Snapshot:
        return cls(UNSEEN, "q" * stage_count)

    @property
    def token(self) -> str:
        """The SSE id: `<job><stages>.<position>.<done>.<total>`, e.g. `rsr.1.3.8`."""
        return f"{self.job}{self.stages}.{self.position}.{self.done}.{self.total}"

    @classmethod
    def parse(cls, token: str, stage_count: int) -> Snapshot:
        match = _TOKEN.match(token.strip())
        if match is None:
            raise BadEventId(f"{token[:60]!r} is not an event id of this stream")
        job, stages, position, done, total = match.groups()
        if len(stages) != stage_count or int(position) >= stage_count:
            raise BadEventId(f"{token[:60]!r} is an event id of a job with other stages")
        return cls(job, stages, int(position), int(done), int(total))

    def with_stage(self, index: int, code: str) -> Snapshot:
        return replace(self, stages=self.stages[:index] + code + self.stages[index + 1 :])


ArtifactLister = Callable[[], dict[str, Any]]
"""Lists the job's outputs now: `artifacts_fields` without the stage."""


class _Diff:
    """Events from `snapshot` to the rows, each with the snapshot after it."""

    def __init__(self, job: Any, snapshot: Snapshot) -> None:
        self.job = job
        self.snapshot = snapshot
        self.events: list[dict[str, Any]] = []

    def emit(self, after: Snapshot, kind: str, at: datetime | None, **fields: Any) -> None:
        self.snapshot = after
        when = at or self.job.updated_at or self.job.created_at
        self.events.append(job_event(after.token, kind, self.job.id, when, **fields))


def diff_events(job: Any, stages: Sequence[Any], snapshot: Snapshot, list_artifacts: ArtifactLister) -> tuple[
        list[dict[str, Any]], Snapshot]:
    """The events a client told `snapshot` has not seen, and the snapshot after them.

    `job` and `stages` are rows (or ORM records) of `jobs` and `job_stages`, stages in position order;
    `list_artifacts` is called once at most, when a stage's success is announced."""
    diff = _Diff(job, snapshot)
    state = JobState(job.state)
    if diff.snapshot.job == UNSEEN:
        diff.emit(replace(diff.snapshot, job="q"), "state", job.created_at, **state_fields("queued"))
    if diff.snapshot.job == "q" and state != JobState.queued and job.started_at is not None:
        diff.emit(replace(diff.snapshot, job="r"), "state", job.started_at, **state_fields("running"))
    listing: dict[str, Any] | None = None
    for index, stage in enumerate(stages):
        listing = _stage_events(diff, index, stage, listing, list_artifacts)
    code = CODES[state]
    if state in (JobState.succeeded, JobState.failed, JobState.cancelled) and diff.snapshot.job != code:
        error = {"reason": job.error_reason, "message": job.error_message or ""} if job.error_reason else None
        diff.emit(replace(diff.snapshot, job=code), "state", job.finished_at, **state_fields(state.value, error))
    return diff.events, diff.snapshot


def _stage_events(diff: _Diff, index: int, stage: Any, listing: dict[str, Any] | None,
                  list_artifacts: ArtifactLister) -> dict[str, Any] | None:
    state = JobState(stage.state)
    code = diff.snapshot.stages[index]
    if code == "q" and (stage.started_at is not None and state in _STARTED or state == JobState.running):
        after = replace(diff.snapshot.with_stage(index, "r"), position=index, done=0, total=0)
        diff.emit(after, "stage", stage.started_at, **stage_fields(stage.name, index, "running"))
        code = "r"
    if code == "r":
        told = (diff.snapshot.done, diff.snapshot.total) if diff.snapshot.position == index else (0, 0)
        now = (stage.progress_done, stage.progress_total)
        if now != told:
            after = replace(diff.snapshot, position=index, done=now[0], total=now[1])
            # The stage's end for a finished stage's last count; else the job row's last update.
            at = stage.finished_at if state != JobState.running else None
            diff.emit(after, "progress", at, **progress_fields(stage.name, *now))
    ended = state in (JobState.succeeded, JobState.failed, JobState.cancelled)
    if ended and (code == "r" or (code == "q" and state == JobState.failed)):
        code = CODES[state]
        diff.emit(diff.snapshot.with_stage(index, code), "stage", stage.finished_at,
                  **stage_fields(stage.name, index, state.value, stage.error_message))
    if code == "s":
        listing = listing if listing is not None else list_artifacts()
        diff.emit(diff.snapshot.with_stage(index, ANNOUNCED), "artifacts", stage.finished_at,
                  stage=stage.name, **listing)
    return listing


def is_final(snapshot: Snapshot) -> bool:
    """The terminal state event has been sent: the stream ends."""
    return snapshot.job in ("s", "f", "c")


def artifact_listing(items: list[dict[str, Any]], views: int, size: int, error: str | None = None) -> dict[str, Any]:
    """`artifacts_fields` without the stage (filled in per event)."""
    fields = artifacts_fields("", items, views, size, error)
    fields.pop("stage")
    return fields
