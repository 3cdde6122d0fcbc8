"""Artifacts: a job's outputs with download URLs (presigned for S3, this API's streaming endpoint otherwise)."""

from __future__ import annotations

import mimetypes
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from services.api.deps import ApiKeyDep, ServicesDep, SessionDep
from services.api.errors import ERROR_RESPONSES, ApiError, FieldError, not_found
from services.api.schemas.artifacts import ArtifactList, ArtifactPublic
from services.api.schemas.common import IdPath
from services.db import Job, utcnow
from services.storage import InvalidKey, ObjectNotFound, StorageError, validate_key
from services.storage.keys import JOBS, artifact_kind, job_prefix

router = APIRouter(prefix="/v1", tags=["artifacts"], responses={401: ERROR_RESPONSES[401]})

DEFAULT_ARTIFACT_PAGE = 1000
MAX_ARTIFACT_PAGE = 10_000


@router.get("/jobs/{job_id}/artifacts", response_model=ArtifactList, responses=ERROR_RESPONSES)
def list_artifacts(
    job_id: IdPath,
    request: Request,
    services: ServicesDep,
    session: SessionDep,
    api_key: ApiKeyDep,
    limit: Annotated[int, Query(ge=1, le=MAX_ARTIFACT_PAGE)] = DEFAULT_ARTIFACT_PAGE,
    after: Annotated[str | None, Query(min_length=1, max_length=1024, description="Key to start after.")] = None,
) -> ArtifactList:
    """Checkpoints, pose file, rendered views, dataset manifest, regressor metrics and plots of a job."""
    if session.get(Job, job_id) is None:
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
    responses={**ERROR_RESPONSES, 200: {"content": {"application/octet-stream": {}}}},
)
def download_artifact(key: str, services: ServicesDep, api_key: ApiKeyDep) -> StreamingResponse:
    """Stream one artifact from the store. Only keys under `jobs/` that the server built are served."""
    try:
        validate_key(key)
    except InvalidKey as exc:
        raise FieldError(("path", "key"), str(exc)) from None
    if not key.startswith(JOBS + "/"):
        raise ApiError(404, "not_found", f"no artifact {key!r}")
    try:
        info = services.store.stat(key)
        chunks = services.store.iter_chunks(key)
    except ObjectNotFound:
        raise ApiError(404, "not_found", f"no artifact {key!r}") from None
    except StorageError as exc:
        raise ApiError(503, "storage_unavailable", str(exc)) from None
    media_type = mimetypes.guess_type(key)[0] or "application/octet-stream"
    filename = key.rsplit("/", 1)[-1]
    headers = {"Content-Length": str(info.size), "Content-Disposition": f'attachment; filename="{filename}"'}
    return StreamingResponse(chunks, media_type=media_type, headers=headers)
