"""Scenes: upload an archive (multipart) or register one already in the store (JSON); list, read, delete.

The upload is streamed to a temporary file (the body limit is enforced while it streams: 413), every member is
checked and the format detected from member names, then the archive and its manifest (last) go to the store
and a `validate_scene` job is queued. The worker fills the summary (frames, splits, bounds) later.
"""

from __future__ import annotations

import tempfile
from pathlib import PurePosixPath
from typing import Annotated, BinaryIO

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session
from starlette.datastructures import UploadFile

from services.api import quotas
from services.api.deps import PrincipalDep, ServicesDep, SessionDep
from services.api.errors import (
    ApiError,
    FieldError,
    error_responses,
    not_found,
    validation_error_response,
    validation_issues,
)
from services.api.limits import media_type, read_body
from services.api.schemas.common import (
    BINARY_SCHEMA,
    DEFAULT_PAGE_SIZE,
    MAX_OFFSET,
    MAX_PAGE_SIZE,
    IdPath,
    form_request_body,
)
from services.api.schemas.scenes import (
    Bounds,
    SceneArchive,
    SceneFromUri,
    SceneList,
    ScenePublic,
    SceneValidation,
)
from services.api.tenancy import Principal, owned, owned_store_key, scoped
from services.archives import ArchiveError, ArchiveLimits, ArchiveSummary, inspect_archive
from services.contracts import ValidateScenePayload
from services.db import Job, JobStage, Scene, new_id, utcnow
from services.dispatch import DispatchError
from services.domain import states
from services.domain.stages import TaskName, stages_of
from services.domain.text import CONTROL_CHARACTERS, control_character
from services.domain.vocabulary import TERMINAL_STATES, ErrorReason, JobKind, ValidationStatus
from services.storage import ObjectNotFound, StorageError
from services.storage.keys import scene_archive_key, scene_manifest_key, scene_prefix
from services.storage.manifest import write_manifest

router = APIRouter(prefix="/v1", tags=["scenes"])

_MAX_FORM_FIELDS = 4
_MAX_FORM_TEXT_BYTES = 4096
_COPY_CHUNK = 1024 * 1024

_UPLOAD_OPENAPI = form_request_body(
    "archive",
    {"archive": {**BINARY_SCHEMA, "description": "zip or tar(.gz|.bz2|.xz)"},
     "name": {"type": "string", "maxLength": 200}},
    {"application/json": {"schema": {"$ref": "#/components/schemas/SceneFromUri"}}},
)


def scene_public(scene: Scene) -> ScenePublic:
    bounds = Bounds(min=scene.bounds["min"], max=scene.bounds["max"]) if scene.bounds else None
    return ScenePublic(
        id=scene.id,
        name=scene.name,
        format=scene.format,
        root=scene.root,
        archive=SceneArchive(
            key=scene.archive_key, kind=scene.archive_kind, bytes=scene.archive_bytes, members=scene.archive_members
        ),
        source_uri=scene.source_uri,
        frames=scene.frames,
        split_sizes=scene.split_sizes,
        bounds=bounds,
        metric_scale=scene.metric_scale,
        validation=SceneValidation(
            status=ValidationStatus(scene.validation_status),
            error=scene.validation_error,
            job_id=scene.validation_job_id,
            validated_at=scene.validated_at,
        ),
        created_at=scene.created_at,
    )


def _inspect(fileobj: BinaryIO, limits: ArchiveLimits, field: str) -> ArchiveSummary:
    fileobj.seek(0)
    try:
        return inspect_archive(fileobj, limits)
    except ArchiveError as exc:
        raise ApiError(413 if exc.too_large else 422, exc.code, str(exc), field) from None


def _check_room(services: ServicesDep, principal: Principal, size: int) -> None:
    """429 when `size` more bytes would take the owner past its stored-bytes quota."""
    with services.db.sessions() as session:
        quotas.check_new_bytes(session, principal, services.settings, size)


def register_archive(
    services: ServicesDep, fileobj: BinaryIO, name: str, principal: Principal, field: str,
    source_uri: str | None = None,
) -> Scene:
    """Check the archive and the owner's room for it, store it and its manifest, record the scene and queue its
    validation."""
    summary = _inspect(fileobj, services.settings.archive_limits, field)
    fileobj.seek(0, 2)
    _check_room(services, principal, fileobj.tell())
    scene_id, store = new_id(), services.store
    fileobj.seek(0)
    try:
        archive = store.put_file(scene_archive_key(scene_id, summary.kind), fileobj)
        write_manifest(
            store,
            scene_manifest_key(scene_id),
            [archive],
            {
                "scene_id": scene_id,
                "format": summary.scene_format,
                "root": summary.scene_root,
                "archive_kind": summary.kind,
                "members": summary.member_count,
                "uncompressed_bytes": summary.uncompressed_bytes,
                "source_uri": source_uri,
            },
        )
    except StorageError as exc:
        store.delete_prefix(scene_prefix(scene_id))
        raise ApiError(503, "storage_unavailable", str(exc)) from None
    scene = Scene(
        id=scene_id,
        name=name,
        format=summary.scene_format,
        root=summary.scene_root,
        archive_key=archive.key,
        archive_kind=summary.kind,
        archive_bytes=archive.size,
        archive_members=summary.member_count,
        source_uri=source_uri,
        api_key_id=principal.key_id,
        owner=principal.owner,
    )
    job = Job(
        kind=JobKind.validate_scene.value,
        scene_id=scene_id,
        priority=5,
        request={"scene_id": scene_id},
        request_hash="",
        api_key_id=principal.key_id,
        owner=principal.owner,
        dispatched_at=utcnow(),
        stages=[JobStage(position=i, name=name) for i, name in enumerate(stages_of(JobKind.validate_scene))],
    )
    with services.db.session() as session:
        session.add(scene)
        session.flush()
        session.add(job)
        session.flush()
        scene.validation_job_id = job.id
    try:
        payload = ValidateScenePayload(job_id=job.id, scene_id=scene_id)
        services.dispatcher.send(TaskName.validate_scene, payload, job.id)
    except DispatchError as exc:
        with services.db.session() as session:
            session.delete(session.get(Scene, scene_id))
            session.execute(update(Job).where(Job.id == job.id).values(scene_id=None))
            states.fail_job(session, job.id, None, ErrorReason.dispatch_failed, str(exc), utcnow())
        store.delete_prefix(scene_prefix(scene_id))
        raise ApiError(503, "broker_unavailable", str(exc), headers={"Retry-After": "5"}) from None
    return scene


def _name_from(filename: str | None, given: str | None) -> str:
    """The scene's name: `given` (422 when it holds a control character), else the upload's file name without
    its archive suffix, control characters replaced by `_`."""
    if given:
        found = control_character(given)
        if found:
            raise FieldError(("body", "name"), f"the name holds the control character {found}", "control_character")
        return given
    stem = PurePosixPath(CONTROL_CHARACTERS.sub("_", filename or "scene").replace("\\", "/")).name
    for suffix in (".tar.gz", ".tar.bz2", ".tar.xz", ".tgz", ".zip", ".tar"):
        stem = stem.removesuffix(suffix)
    return (stem or "scene")[:200]


async def _from_upload(request: Request, services: ServicesDep, principal: Principal) -> Scene:
    form = await request.form(max_files=1, max_fields=_MAX_FORM_FIELDS, max_part_size=_MAX_FORM_TEXT_BYTES)
    try:
        upload, name = form.get("archive"), form.get("name")
        if not isinstance(upload, UploadFile):
            raise ApiError(422, "validation_error", "archive: a file part named `archive` is required", "archive")
        if name is not None and (not isinstance(name, str) or not 1 <= len(name) <= 200):
            raise ApiError(422, "validation_error", "name: 1 to 200 characters", "name")
        return await run_in_threadpool(
            register_archive, services, upload.file, _name_from(upload.filename, name), principal, "archive"
        )
    finally:
        await form.close()


def _from_uri(services: ServicesDep, body: SceneFromUri, principal: Principal) -> Scene:
    store = services.store
    key = store.key_from_uri(body.uri)
    if key is None:
        raise ApiError(422, "validation_error", f"uri: {body.uri!r} is not inside the farm's store {store.url}", "uri")
    with services.db.sessions() as session:
        readable = owned_store_key(session, key, principal)
    if not readable:  # another owner's scene or job: answered as if nothing were there
        raise ApiError(422, "validation_error", f"uri: no object at {body.uri!r}", "uri")
    try:
        size = store.stat(key).size
        if size > services.settings.max_upload_bytes:
            raise ApiError(
                413, "content_too_large", f"uri: {size} bytes, limit {services.settings.max_upload_bytes}", "uri"
            )
        with tempfile.TemporaryFile() as local:
            for chunk in store.iter_chunks(key, _COPY_CHUNK):
                local.write(chunk)
            return register_archive(services, local, _name_from(key, body.name), principal, "uri",
                                    source_uri=body.uri)
    except ObjectNotFound:
        raise ApiError(422, "validation_error", f"uri: no object at {body.uri!r}", "uri") from None


@router.post(
    "/scenes",
    status_code=201,
    response_model=ScenePublic,
    responses=error_responses(400, 401, 413, 415, 422, 429, 503),
    openapi_extra=_UPLOAD_OPENAPI,
)
async def create_scene(request: Request, services: ServicesDep, principal: PrincipalDep) -> JSONResponse:
    """Upload a scene archive (multipart field `archive`) or name one in the object store (JSON `uri`); 429 when
    the archive would take the key's owner past its stored-bytes quota."""
    content_type = media_type(request)
    if content_type == "multipart/form-data":
        scene = await _from_upload(request, services, principal)
    elif content_type == "application/json":
        limit = services.settings.max_request_bytes  # this route's own limit is the much larger upload one
        raw = await read_body(request, limit, lambda: ApiError(413, "content_too_large",
                                                              f"a JSON body is limited to {limit} bytes"))
        try:
            body = SceneFromUri.model_validate_json(raw)
        except ValidationError as exc:
            errors = [{**error, "loc": ("body", *error["loc"])} for error in exc.errors()]
            return validation_error_response(validation_issues(errors))
        scene = await run_in_threadpool(_from_uri, services, body, principal)
    else:
        raise ApiError(415, "unsupported_media_type", "send multipart/form-data (field `archive`) or JSON (`uri`)")
    public = scene_public(scene)
    return JSONResponse(public.model_dump(mode="json"), status_code=201, headers={"Location": f"/v1/scenes/{scene.id}"})


@router.get("/scenes", response_model=SceneList, responses=error_responses(401, 422))
def list_scenes(
    session: SessionDep,
    principal: PrincipalDep,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE)] = DEFAULT_PAGE_SIZE,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    validation: ValidationStatus | None = None,
) -> SceneList:
    """The owner's scenes (an admin key: every owner's), newest first."""
    query = scoped(select(Scene), Scene, principal)
    if validation is not None:
        query = query.where(Scene.validation_status == validation.value)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    rows = session.scalars(query.order_by(Scene.created_at.desc(), Scene.id).limit(limit).offset(offset)).all()
    return SceneList(items=[scene_public(row) for row in rows], total=total, limit=limit, offset=offset)


@router.get("/scenes/{scene_id}", response_model=ScenePublic, responses=error_responses(401, 404, 422))
def get_scene(scene_id: IdPath, session: SessionDep, principal: PrincipalDep) -> ScenePublic:
    """A scene: format, frames, split sizes, bounds and validation status."""
    scene = owned(session, Scene, scene_id, principal)
    if scene is None:
        raise not_found("scene", scene_id)
    return scene_public(scene)


def _active_jobs_using(session: Session, scene: Scene, principal: Principal) -> tuple[int, list[str]]:
    """How many queued or running jobs use the scene (an admin's jobs on a user's scene too), and the ids of at
    most 10 of them that the principal may see."""
    query = select(Job.id).where(
        Job.scene_id == scene.id,
        Job.kind != JobKind.validate_scene.value,
        Job.state.not_in([state.value for state in TERMINAL_STATES]),
    )
    count = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    return count, list(session.scalars(scoped(query, Job, principal).limit(10))) if count else []


@router.delete("/scenes/{scene_id}", status_code=204, responses=error_responses(401, 404, 409, 422))
def delete_scene(scene_id: IdPath, services: ServicesDep, session: SessionDep, principal: PrincipalDep) -> Response:
    """Delete a scene and its stored archive; 409 while a queued or running job uses it."""
    scene = owned(session, Scene, scene_id, principal)
    if scene is None:
        raise not_found("scene", scene_id)
    count, shown = _active_jobs_using(session, scene, principal)
    if count:
        raise ApiError(409, "scene_in_use", f"scene {scene_id} is used by {count} active jobs"
                       + (f": {', '.join(shown)}" if shown else ""))
    now = utcnow()
    validations = session.scalars(
        select(Job.id).where(
            Job.scene_id == scene_id,
            Job.kind == JobKind.validate_scene.value,
            Job.state.not_in([state.value for state in TERMINAL_STATES]),
        )
    ).all()
    for job_id in validations:
        states.cancel_job(session, job_id, now, ErrorReason.scene_deleted)
    session.delete(scene)
    session.commit()
    try:
        services.store.delete_prefix(scene_prefix(scene_id))
    except StorageError:
        pass  # the record is gone; leftover objects under scenes/{id}/ are unreachable and harmless
    return Response(status_code=204)
