"""`GET /v1/jobs/{id}/events`: a job's state, stages, progress and artifacts as server-sent events.

Each event is `id: <snapshot>`, `event: <type>`, `data: <the event as JSON>` (`lens_core.events` has the shape).
The stream reads the job's rows every `LENS_EVENTS_POLL_S` and sends what changed (services/api/events.py says
why it derives events rather than logging them), a `: keep-alive` comment after `LENS_EVENTS_HEARTBEAT_S` of
silence, and ends after the terminal `state` event. A client that reconnects with `Last-Event-ID` gets exactly
the events after that one; an id this stream never sent is a 422 naming the header.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Header
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import select

from services.api.deps import AppServices, PrincipalDep, ServicesDep
from services.api.errors import FieldError, error_responses, not_found
from services.api.events import (
    MAX_TOKEN_LENGTH,
    BadEventId,
    Snapshot,
    artifact_listing,
    diff_events,
    is_final,
)
from services.api.schemas.common import IdPath
from services.api.tenancy import Principal, scoped
from services.db import Job, JobStage
from services.storage import StorageError
from services.storage.keys import ArtifactKind, artifact_kind, job_prefix

router = APIRouter(prefix="/v1", tags=["jobs"])

RETRY_MS = 2000
"""The reconnection delay the stream asks browsers' EventSource for."""
STREAM_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no", "Connection": "keep-alive"}
"""No caching, and no buffering by nginx (X-Accel-Buffering) between the stream and the client."""


def _rows(services: AppServices, job_id: str, principal: Principal) -> tuple[Any, list[Any]] | None:
    """The job's row, then its stages' (in this order: see services/api/events.py); None when the principal has no
    such job."""
    with services.db.sessions() as session:
        job = session.execute(scoped(select(Job.__table__).where(Job.id == job_id), Job, principal)).first()
        if job is None:
            return None
        stages = session.execute(
            select(JobStage.__table__).where(JobStage.job_id == job_id).order_by(JobStage.position)
        ).all()
        session.commit()
        return job, list(stages)


def _artifacts(services: AppServices, job_id: str) -> dict[str, Any]:
    """The job's outputs now: every one but the rendered views listed, the views counted."""
    prefix = job_prefix(job_id)
    try:
        objects = services.store.list(prefix)
    except StorageError as exc:
        return artifact_listing([], 0, 0, error=f"storage unavailable: {exc}")
    items, views, size = [], 0, 0
    for info in objects:
        kind = artifact_kind(info.key)
        size += info.size
        if kind == ArtifactKind.view:
            views += 1
        else:
            items.append({"key": info.key, "name": info.key[len(prefix):], "kind": kind.value, "size": info.size})
    return artifact_listing(items, views, size)


def sse(event: dict[str, Any]) -> bytes:
    """One event in the text/event-stream format."""
    return f"id: {event['id']}\nevent: {event['type']}\ndata: {json.dumps(event, separators=(',', ':'))}\n\n".encode()


async def _stream(services: AppServices, job_id: str, principal: Principal, snapshot: Snapshot,
                  first: tuple[Any, list[Any]]) -> AsyncIterator[bytes]:
    settings = services.settings
    yield f"retry: {RETRY_MS}\n\n".encode()
    rows: tuple[Any, list[Any]] | None = first
    silent_s = 0.0
    while True:
        if rows is None:
            return  # the job was deleted while followed
        job, stages = rows
        events, snapshot = await run_in_threadpool(
            diff_events, job, stages, snapshot, lambda: _artifacts(services, job_id))
        for event in events:
            yield sse(event)
        if is_final(snapshot):
            return
        if events:
            silent_s = 0.0
        elif silent_s >= settings.events_heartbeat_s:
            yield b": keep-alive\n\n"
            silent_s = 0.0
        await anyio.sleep(settings.events_poll_s)
        silent_s += settings.events_poll_s
        rows = await run_in_threadpool(_rows, services, job_id, principal)


@router.get(
    "/jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses={
        **error_responses(401, 404, 422),
        200: {"description": "Server-sent events until the job ends (`state` succeeded, failed or cancelled).",
              "content": {"text/event-stream": {}}},
    },
)
async def job_events(
    job_id: IdPath,
    services: ServicesDep,
    principal: PrincipalDep,
    last_event_id: Annotated[str | None, Header(max_length=MAX_TOKEN_LENGTH,
                                                description="Resume after this event (reconnecting clients).")] = None,
) -> StreamingResponse:
    """Follow a job: `state`, `stage`, `progress` and `artifacts` events as they happen, then the stream ends.

    `curl -N -H "Authorization: Bearer $KEY" $URL/v1/jobs/$JOB/events`; reconnect with `Last-Event-ID: <id>` to
    get only what came after it."""
    rows = await run_in_threadpool(_rows, services, job_id, principal)
    if rows is None:
        raise not_found("job", job_id)
    count = len(rows[1])
    try:
        snapshot = Snapshot.start(count) if not last_event_id else Snapshot.parse(last_event_id, count)
    except BadEventId as exc:
        raise FieldError(("header", "Last-Event-ID"), str(exc)) from None
    return StreamingResponse(_stream(services, job_id, principal, snapshot, rows), media_type="text/event-stream",
                             headers=STREAM_HEADERS)
