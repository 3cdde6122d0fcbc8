"""Artifacts: a job's outputs with download URLs (presigned for S3, this API's streaming endpoint otherwise)."""

from __future__ import annotations

import mimetypes
import re
from collections.abc import Iterator
from datetime import timedelta, timezone
from email.utils import format_datetime
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from services.api.deps import PrincipalDep, ServicesDep, SessionDep
from services.api.errors import ApiError, FieldError, error_responses, not_found
from services.api.schemas.artifacts import ArtifactList, ArtifactPublic
from services.api.schemas.common import IdPath
from services.api.tenancy import is_visible, owned_store_key
from services.db import Job, utcnow
from services.storage import InvalidKey, ObjectInfo, ObjectNotFound, StorageError, validate_key
from services.storage.keys import JOBS, artifact_kind, job_prefix

router = APIRouter(prefix="/v1", tags=["artifacts"])

DEFAULT_ARTIFACT_PAGE = 1000
MAX_ARTIFACT_PAGE = 10_000


@router.get("/jobs/{job_id}/artifacts", response_model=ArtifactList, responses=error_responses(401, 404, 422, 503))
def list_artifacts(
    job_id: IdPath,
    request: Request,
    services: ServicesDep,
    session: SessionDep,
    principal: PrincipalDep,
    limit: Annotated[int, Query(ge=1, le=MAX_ARTIFACT_PAGE)] = DEFAULT_ARTIFACT_PAGE,
    after: Annotated[str | None, Query(min_length=1, max_length=1024, description="Key to start after.")] = None,
) -> ArtifactList:
    """Checkpoints, pose file, rendered views, dataset manifest, regressor metrics and plots of a job. Download
    URLs (presigned ones included) are issued only for a job of the key's owner."""
    if not is_visible(session, Job, job_id, principal):
        raise not_found("job", job_id)
    session.commit()
    prefix = job_prefix(job_id)
    if after is not None and not after.startswith(prefix):
        raise FieldError(("query", "after"), f"must be a key under {prefix}")
    store, expiry = services.store, services.settings.presign_expiry_s
    try:
        objects = store.list(prefix, start_after=after, limit=limit + 1)
    except StorageError as exc:
        raise ApiError(503, "storage_unavailable", str(exc)) from None
    page, more = objects[:limit], len(objects) > limit
    expires_at = utcnow() + timedelta(seconds=expiry)
    items = []
    for info in page:
        presigned = store.presigned_url(info.key, expiry)
        items.append(
            ArtifactPublic(
                key=info.key,
                name=info.key[len(prefix) :],
                kind=artifact_kind(info.key),
                size=info.size,
                modified=info.modified,
                url=presigned or str(request.url_for("download_artifact", key=info.key)),
                url_expires_at=expires_at if presigned else None,
            )
        )
    return ArtifactList(job_id=job_id, items=items, next_after=page[-1].key if more and page else None)


@router.get(
    "/artifacts/{key:path}",
    response_class=StreamingResponse,
    responses={
        **error_responses(401, 404, 416, 422, 503),
        200: {"content": {"application/octet-stream": {}}},
        206: {"description": "The byte range asked for (`Range: bytes=start-end`).",
              "content": {"application/octet-stream": {}}},
    },
)
def download_artifact(
    key: str,
    services: ServicesDep,
    session: SessionDep,
    principal: PrincipalDep,
    range_header: Annotated[str | None, Header(alias="range", description="`bytes=start-end`, one range.")] = None,
    if_range: Annotated[str | None, Header(description="Serve the range only if the ETag still matches.")] = None,
) -> StreamingResponse:
    """Stream one artifact from the store. Only keys under `jobs/{id}/` of a job of the key's owner are served.

    A single `Range: bytes=...` (start-end, start-, or -suffix) is answered 206 with `Content-Range`, so
    interrupted downloads resume; with `If-Range` the range is served only while the object's ETag (or
    Last-Modified) is unchanged, else the whole object comes back with 200. Other Range forms are ignored.
    """
    try:
        validate_key(key)
    except InvalidKey as exc:
        raise FieldError(("path", "key"), str(exc)) from None
    if not key.startswith(JOBS + "/") or not owned_store_key(session, key, principal):
        raise ApiError(404, "not_found", f"no artifact {key!r}")
    session.commit()  # the ownership read is done: no transaction stays open while the object streams
    try:
        info = services.store.stat(key)
    except ObjectNotFound:
        raise ApiError(404, "not_found", f"no artifact {key!r}") from None
    except StorageError as exc:
        raise ApiError(503, "storage_unavailable", str(exc)) from None
    validators = object_validators(info)
    wanted = parse_range(range_header, info.size)
    if wanted is not None and if_range is not None and if_range.strip() not in validators.values():
        wanted = None  # the object changed since the client's partial copy: send all of it
    headers = {
        "Accept-Ranges": "bytes",
        "Content-Disposition": f'attachment; filename="{key.rsplit("/", 1)[-1]}"',
        **validators,
    }
    if wanted is UNSATISFIABLE:
        raise ApiError(416, "range_not_satisfiable",
                       f"range {_shown(range_header)}: the artifact has {info.size} bytes", "range",
                       headers={"Content-Range": f"bytes */{info.size}"})
    try:
        chunks = services.store.iter_chunks(key)
    except ObjectNotFound:
        raise ApiError(404, "not_found", f"no artifact {key!r}") from None
    except StorageError as exc:
        raise ApiError(503, "storage_unavailable", str(exc)) from None
    media_type = mimetypes.guess_type(key)[0] or "application/octet-stream"
    if wanted is None:
        headers["Content-Length"] = str(info.size)
        return StreamingResponse(chunks, media_type=media_type, headers=headers)
    start, end = wanted
    headers["Content-Length"] = str(end - start + 1)
    headers["Content-Range"] = f"bytes {start}-{end}/{info.size}"
    return StreamingResponse(byte_range(chunks, start, end - start + 1), status_code=206, media_type=media_type,
                             headers=headers)


UNSATISFIABLE = (-1, -1)
"""`parse_range`'s answer for a range that starts at or past the end of the object."""
_BYTE_RANGE = re.compile(r"bytes=(\d*)-(\d*)")


_HUGE_POSITION = 10**18
"""Byte positions longer than 18 digits are read as this (past any object), not parsed: Python refuses to turn a
string of over 4,300 digits into an int."""


def _shown(header: str | None, limit: int = 64) -> str:
    """The header as an error message quotes it: at most `limit` characters."""
    text = repr(header)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _position(digits: str) -> int:
    return int(digits) if len(digits) <= 18 else _HUGE_POSITION


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The inclusive byte span (start, end) of a single-range `Range` header, UNSATISFIABLE, or None to send
    the whole object (no header, a malformed one, or several ranges, which RFC 9110 lets a server ignore)."""
    if header is None:
        return None
    match = _BYTE_RANGE.fullmatch(header.strip().replace(" ", ""))
    if match is None or (not match.group(1) and not match.group(2)):
        return None
    first, last = match.group(1), match.group(2)
    if not first:  # bytes=-N: the last N bytes
        suffix = _position(last)
        if suffix == 0:
            return UNSATISFIABLE
        return (max(0, size - suffix), size - 1) if size else UNSATISFIABLE
    start = _position(first)
    end = min(_position(last), size - 1) if last else size - 1
    if last and _position(last) < start:
        return None  # an invalid range is ignored
    if start >= size:
        return UNSATISFIABLE
    return start, end


def object_validators(info: ObjectInfo) -> dict[str, str]:
    """ETag (size and modification time, which change whenever the object is rewritten) and Last-Modified."""
    if info.modified is None:
        return {}
    stamp = info.modified.astimezone(timezone.utc)
    micros = int(stamp.timestamp() * 1_000_000)
    return {"ETag": f'"{info.size:x}-{micros:x}"', "Last-Modified": format_datetime(stamp, usegmt=True)}


def byte_range(chunks: Iterator[bytes], start: int, length: int) -> Iterator[bytes]:
    """Bytes [start, start + length) of a chunk stream: the chunks before `start` are read and dropped (the
    store interface streams from the beginning), then the stream is closed as soon as `length` bytes went out."""
    position = 0
    try:
        for chunk in chunks:
            chunk_start, position = position, position + len(chunk)
            if position <= start:
                continue
            piece = chunk[max(0, start - chunk_start):]
            if len(piece) >= length:
                yield piece[:length]
                return
            length -= len(piece)
            start = position
            yield piece
    finally:
        close = getattr(chunks, "close", None)
        if close is not None:
            close()
