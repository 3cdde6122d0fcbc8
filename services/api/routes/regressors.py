"""Localize: images in, camera poses with their covariance out, from a job's exported CoordiNet regressor.

`POST /v1/regressors/{job_id}/localize` takes one image as the request body (`Content-Type: image/png`, ...) or
up to LENS_LOCALIZE_MAX_IMAGES as the file parts of a multipart form. The model is the job's
`regressor/regressor.onnx`, run by ONNX Runtime (no torch) and kept in the app's `RegressorCache`. Every bad
image of a request is named in one 422 (`detail[]`, one issue per image); nothing is run until all decode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import bindparam, select
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from lens_core.localizer import MODEL_FORMAT_VERSION
from services.api.deps import ApiKeyDep, RegressorsDep, ServicesDep
from services.api.errors import (
    ApiError,
    ErrorResponse,
    FieldError,
    FieldErrors,
    ValidationIssue,
    error_responses,
)
from services.api.images import ImageLimits, ImageRejected, decode_image, model_input
from services.api.limits import media_type, read_body
from services.api.localizer import MODEL_FILE, ModelUnusable, Poses, Regressor, RegressorCache, camera_to_world
from services.api.responses import ModelResponse
from services.api.schemas.common import BINARY_SCHEMA, IdPath, form_request_body
from services.api.schemas.regressors import LocalizedImage, LocalizeResult, RegressorModel
from services.contracts import JobKind
from services.db import Job
from services.settings import Settings
from services.storage import ObjectNotFound, StorageError
from services.storage.keys import regressor_key

router = APIRouter(prefix="/v1", tags=["regressors"])

LOCALIZE_PATH = "/v1/regressors/{job_id}/localize"
REGRESSOR_KINDS = (JobKind.train_regressor.value, JobKind.pipeline.value)
IMAGE_MEDIA_TYPES = ("image/png", "image/jpeg", "image/webp", "image/bmp", "application/octet-stream")
RUN_BATCH = 16
"""Images per ONNX Runtime run (bounds the input tensor of a 64-image request)."""
MAX_NAME_LENGTH = 255
_MAX_FORM_FIELDS = 8
_MAX_FORM_TEXT_BYTES = 1024
_LOCALIZE_OPENAPI = form_request_body(
    "images",
    {"images": {"type": "array", "items": BINARY_SCHEMA,
                "description": "Up to LENS_LOCALIZE_MAX_IMAGES (64) images; every file part counts, whatever its "
                "field name."}},
    {media_type: {"schema": BINARY_SCHEMA} for media_type in IMAGE_MEDIA_TYPES},
)


@dataclass(frozen=True)
class _Upload:
    name: str
    data: bytes
    loc: tuple[str | int, ...]


@dataclass(frozen=True, eq=False)
class _Prepared:
    name: str
    width: int
    height: int
    pixels: np.ndarray  # (3, H, W) float32 in [0, 1]
    warnings: list[str]
    seconds: float


_JOB_KIND_AND_STATE = select(Job.kind, Job.state).where(Job.id == bindparam("job_id"))
"""Built once: the hot path binds the id instead of building and cache-keying a new statement per request."""


def image_limits(settings: Settings) -> ImageLimits:
    return ImageLimits(max_bytes=settings.localize_max_image_bytes, max_pixels=settings.localize_max_image_pixels)


def _load_regressor(services: ServicesDep, regressors: RegressorCache, job_id: str) -> tuple[Regressor, str]:
    """The job's regressor (from the cache, else from the store); 404 for an unknown job or one with no model.
    The job is read as two columns on a pooled connection, not as an ORM `Job` (whose stages load eagerly): on
    the hot path that ORM load cost about as much CPU as a third of the model's forward pass."""
    with services.db.engine.connect() as connection:
        row = connection.execute(_JOB_KIND_AND_STATE, {"job_id": job_id}).first()
    kind, state = (row.kind, row.state) if row is not None else (None, None)
    if kind is None:
        raise ApiError(404, "not_found", f"no job with id {job_id!r}")
    if kind not in REGRESSOR_KINDS:
        raise ApiError(404, "not_found", f"job {job_id} is a {kind} job: only train_regressor and pipeline jobs "
                       "have a regressor")
    key = regressor_key(job_id, MODEL_FILE)

    def load() -> Regressor:
        try:
            model = services.store.get_bytes(key)
        except ObjectNotFound:
            raise ApiError(404, "not_found", f"job {job_id} ({state}) has no exported regressor at {key}") from None
        except StorageError as exc:
            raise ApiError(503, "storage_unavailable", str(exc), headers={"Retry-After": "5"}) from None
        try:
            return Regressor(model, services.settings.localize_threads)
        except ModelUnusable as exc:
            raise ApiError(409, "regressor_unusable", f"{key}: {exc}") from None

    return regressors.get(job_id, load), key


def _name(given: str | None, fallback: str) -> str:
    return (given or fallback).replace("\\", "/").rsplit("/", 1)[-1][:MAX_NAME_LENGTH] or fallback


async def _multipart_images(request: Request, settings: Settings) -> list[_Upload]:
    limit = settings.localize_max_images
    try:
        form = await request.form(max_files=limit, max_fields=_MAX_FORM_FIELDS, max_part_size=_MAX_FORM_TEXT_BYTES)
    except StarletteHTTPException as exc:
        if "too many files" in str(exc.detail).lower():
            raise FieldError(("body", "images"), f"more than {limit} images in one request; send at most {limit}",
                             "too_many_files") from None
        raise
    try:
        uploads: list[_Upload] = []
        for field, value in form.multi_items():
            if not isinstance(value, UploadFile):
                raise FieldError(("body", field), "unexpected text field: send the images as file parts",
                                 "unexpected_field")
            index = len(uploads)
            name = _name(value.filename, f"{field}-{index}")
            uploads.append(_Upload(name, await value.read(), ("body", "images", index)))
        if not uploads:
            raise FieldError(("body", "images"), "no image: send one or more file parts", "missing")
        return uploads
    finally:
        await form.close()


async def _raw_image(request: Request, settings: Settings, name: str | None) -> _Upload:
    """The request body as one image; 422 as soon as it grows past the per-image limit."""
    limit = settings.localize_max_image_bytes
    name = _name(name, "image")
    data = await read_body(request, limit, lambda: FieldError(
        ("body",), f"{name}: more than {limit} bytes; the limit is {limit} per image", "image_too_large"))
    return _Upload(name, data, ("body",))


def _prepare(upload: _Upload, limits: ImageLimits, height: int, width: int) -> _Prepared:
    started = time.perf_counter()
    image = decode_image(upload.data, limits)
    pixels, resize_warnings = model_input(image, height, width)
    return _Prepared(upload.name, image.width, image.height, pixels, [*image.warnings, *resize_warnings],
                     time.perf_counter() - started)


def _localize(regressor: Regressor, uploads: list[_Upload], limits: ImageLimits) -> list[LocalizedImage]:
    """Decode and resize every image (422 naming each bad one), then run the model in batches of RUN_BATCH."""
    info = regressor.info
    prepared, issues = [], []
    for upload in uploads:
        try:
            prepared.append(_prepare(upload, limits, info.input_height, info.input_width))
        except ImageRejected as exc:
            issues.append(ValidationIssue(loc=list(upload.loc), msg=f"{upload.name}: {exc.message}", type=exc.code))
    if issues:
        raise FieldErrors(issues)
    answers: list[LocalizedImage] = []
    for start in range(0, len(prepared), RUN_BATCH):
        part = prepared[start : start + RUN_BATCH]
        began = time.perf_counter()
        try:
            poses = regressor.run(np.stack([item.pixels for item in part]))  # (n, 3, H, W) in
        except ModelUnusable as exc:
            raise ApiError(409, "regressor_unusable", str(exc)) from None
        share = (time.perf_counter() - began) / len(part)
        answers += _answers(part, poses, share, uploads[start : start + len(part)])
    return answers


def _find_and_localize(services: ServicesDep, regressors: RegressorCache, job_id: str,
                       uploads: list[_Upload]) -> tuple[Regressor, str, list[LocalizedImage]]:
    """The job's regressor and its answers for `uploads`: one trip to the thread pool per request (the body has
    been read; a job with no model still answers 404 before any image is decoded)."""
    regressor, key = _load_regressor(services, regressors, job_id)
    return regressor, key, _localize(regressor, uploads, image_limits(services.settings))


def _answers(part: list[_Prepared], poses: Poses, share: float, uploads: list[_Upload]) -> list[LocalizedImage]:
    """The answers of one model run: the n poses converted to matrices in one batched call, each array turned into
    Python floats once (`tolist`), and the models built without re-validating the floats this function made."""
    finite = (np.isfinite(poses.position).all(axis=1) & np.isfinite(poses.quaternion).all(axis=1)
              & np.isfinite(poses.covariance).all(axis=(1, 2)))  # (n,)
    for item, upload, ok in zip(part, uploads, finite.tolist(), strict=True):
        if not ok:
            raise FieldError(upload.loc, f"{item.name}: the regressor's output for this image is not finite",
                             "no_pose")
    matrices = camera_to_world(poses.position, poses.quaternion).tolist()  # (n, 4, 4)
    answers = []
    for item, position, quaternion, matrix, covariance in zip(
            part, poses.position.tolist(), poses.quaternion.tolist(), matrices, poses.covariance.tolist(),
            strict=True):
        w, x, y, z = quaternion
        answers.append(LocalizedImage.model_construct(
            name=item.name, width=item.width, height=item.height, position=tuple(position),
            quaternion_wxyz=(w, x, y, z), quaternion_xyzw=(x, y, z, w), camera_to_world=matrix,
            covariance=covariance, seconds=round(item.seconds + share, 6), warnings=item.warnings))
    return answers


@router.post(
    "/regressors/{job_id}/localize",
    response_model=LocalizeResult,
    responses={
        **error_responses(400, 401, 404, 413, 422, 503),
        409: {"model": ErrorResponse, "description": "the job's stored model is not one this API can run"},
        415: {"model": ErrorResponse, "description": "neither an image media type nor multipart/form-data"},
    },
    openapi_extra=_LOCALIZE_OPENAPI,
)
async def localize(
    job_id: IdPath,
    request: Request,
    services: ServicesDep,
    regressors: RegressorsDep,
    api_key: ApiKeyDep,
    name: Annotated[str | None, Query(min_length=1, max_length=MAX_NAME_LENGTH,
                                      description="Name echoed for a raw-body image (default `image`).")] = None,
) -> ModelResponse:
    """Camera poses of images from the job's exported regressor (train_regressor or pipeline jobs).

    Send one image as the body (`Content-Type: image/png`, `image/jpeg`, `image/webp`, `image/bmp` or
    `application/octet-stream`), or several as file parts of `multipart/form-data`. Each is converted to RGB,
    resized to the model's input size as in training, and answered with its camera-to-world pose (scene frame,
    metres, OpenCV axes) and the 6x6 covariance (x, y, z, rot x, rot y, rot z). A request with a bad image
    (not an image, over the size limits, truncated, CMYK, 16-bit, transparent) is refused whole with a 422 whose
    `detail` names every bad file.
    """
    started = time.perf_counter()
    settings = services.settings
    content_type = media_type(request)
    if content_type == "multipart/form-data":
        uploads = await _multipart_images(request, settings)
    elif content_type in IMAGE_MEDIA_TYPES:
        uploads = [await _raw_image(request, settings, name)]
    else:
        raise ApiError(415, "unsupported_media_type",
                       f"send an image ({', '.join(IMAGE_MEDIA_TYPES)}) or multipart/form-data with image files; "
                       f"got {content_type or 'no Content-Type'}")
    regressor, key, images = await run_in_threadpool(_find_and_localize, services, regressors, job_id, uploads)
    info = regressor.info
    model = RegressorModel(key=key, input_width=info.input_width, input_height=info.input_height,
                           format_version=MODEL_FORMAT_VERSION, position_unit=info.position_unit,
                           scene_id=info.scene_id, backbone=info.backbone, lens_version=info.lens_version)
    return ModelResponse(LocalizeResult(job_id=job_id, model=model, images=images,
                                        seconds=round(time.perf_counter() - started, 6)))
