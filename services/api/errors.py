"""Typed error responses. Every error is `{"error": {"code", "message", "field"}}`; 422s add FastAPI's `detail`
list (`loc` names the field). Bad input never yields a 500 or a stack trace."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

logger = logging.getLogger("lens.api")

_CODE_OF_STATUS = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "content_too_large",
    415: "unsupported_media_type",
    416: "range_not_satisfiable",
    422: "validation_error",
    429: "quota_exceeded",
    503: "unavailable",
}


class ErrorBody(BaseModel):
    code: str = Field(description="Stable machine-readable error name.", examples=["not_found"])
    message: str = Field(description="What went wrong, for a person.")
    field: str | None = Field(None, description="The request field at fault, e.g. `poses[3].quaternion`.")


class ValidationIssue(BaseModel):
    loc: list[str | int] = Field(description="Where: `body`/`query`/`path`/`header`, then the field path.")
    msg: str
    type: str


class QuotaIssue(BaseModel):
    name: str = Field(description="The owner's quota that was reached: `running_jobs`, `queued_jobs` or "
                      "`stored_bytes`.", examples=["queued_jobs"])
    limit: int = Field(description="The quota (LENS_QUOTA_<NAME>).")
    used: int = Field(description="What the owner has now (jobs, or bytes).")
    setting: str = Field(description="The setting that sets the quota.", examples=["LENS_QUOTA_QUEUED_JOBS"])


class ErrorResponse(BaseModel):
    error: ErrorBody
    detail: list[ValidationIssue] | None = Field(None, description="Every validation problem (422 only).")
    quota: QuotaIssue | None = Field(None, description="The quota that was reached (429 only).")


_WHEN = {
    400: "The request body cannot be parsed (a malformed multipart form).",
    401: "No valid API key: `Authorization: Bearer <key>` missing, malformed, unknown or revoked.",
    404: "No such resource (the error names it).",
    409: "The resource's state forbids this now (the error says which state).",
    413: "The request body exceeds a limit (the error names it).",
    415: "The request's content type is not one this route takes.",
    416: "The byte range starts past the end; `Content-Range: bytes */size`.",
    422: "A field or parameter is invalid: `error.field` names it, `detail` lists every problem.",
    429: "The owner reached a quota (`quota` names it); retry after `Retry-After` seconds.",
    503: "The database, broker or object store does not answer; retry after `Retry-After` seconds when given.",
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` for the error statuses a route can answer, each with the error body's schema; the
    schemathesis suite checks that a route answers no status it does not declare."""
    return {status: {"model": ErrorResponse, "description": _WHEN[status]} for status in statuses}


ERROR_RESPONSES = error_responses(401, 404, 409, 413, 422)
"""The statuses most routes had declared; prefer `error_responses(...)` with the statuses of the route."""


class ApiError(Exception):
    """An error with an HTTP status, a stable code and optionally the field at fault."""

    def __init__(
        self, status: int, code: str, message: str, field: str | None = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers


class FieldError(ApiError):
    """A 422 about one request field, rendered like FastAPI's own validation errors (`detail[].loc`)."""

    def __init__(self, loc: Sequence[str | int], message: str, error_type: str = "value_error") -> None:
        self.issue = ValidationIssue(loc=list(loc), msg=message, type=error_type)
        super().__init__(422, "validation_error", f"{field_path(loc)}: {message}", field_path(loc))


class FieldErrors(ApiError):
    """A 422 about several request fields at once (every bad image of a batch), one `detail` issue each."""

    def __init__(self, issues: Sequence[ValidationIssue]) -> None:
        self.issues = list(issues)
        first = self.issues[0]
        super().__init__(422, "validation_error", f"{field_path(first.loc)}: {first.msg}", field_path(first.loc))


class QuotaExceeded(ApiError):
    """A 429: the request's owner reached one of its quotas (`services.api.quotas`)."""

    def __init__(self, quota: QuotaIssue, message: str, retry_after_s: int) -> None:
        self.quota = quota
        super().__init__(429, "quota_exceeded", message, headers={"Retry-After": str(retry_after_s)})


def not_found(what: str, ident: str) -> ApiError:
    return ApiError(404, "not_found", f"no {what} with id {ident!r}")


def field_path(loc: Sequence[str | int]) -> str:
    """`("body", "poses", 3, "quaternion")` -> `poses[3].quaternion`."""
    parts = list(loc[1:] if loc and loc[0] in ("body", "query", "path", "header", "cookie") else loc)
    text = ""
    for part in parts:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text or (str(loc[0]) if loc else "")


def error_response(
    status: int, code: str, message: str, field: str | None = None, headers: dict[str, str] | None = None, **extra
) -> JSONResponse:
    body = ErrorResponse(error=ErrorBody(code=code, message=message, field=field), **extra)
    return JSONResponse(body.model_dump(mode="json", exclude_none=True), status_code=status, headers=headers)


def _clean_loc(loc: Sequence[Any], body: Any) -> list[str | int]:
    """The error location without a discriminated union's tag (the body's `kind`), as plain strings and ints."""
    parts = [part if isinstance(part, int) else str(part) for part in loc]
    if len(parts) > 1 and parts[0] == "body" and isinstance(body, dict) and parts[1] == body.get("kind"):
        del parts[1]
    return parts


def validation_issues(errors: Sequence[dict[str, Any]], body: Any = None) -> list[ValidationIssue]:
    """Pydantic errors without their `input` and `ctx` (which may hold NaN, large bodies or exceptions)."""
    return [
        ValidationIssue(
            loc=_clean_loc(error.get("loc", ()), body),
            msg=str(error.get("msg", "")).removeprefix("Value error, "),
            type=error["type"],
        )
        for error in errors
    ]


def validation_error_response(issues: list[ValidationIssue]) -> JSONResponse:
    first = issues[0] if issues else ValidationIssue(loc=[], msg="invalid request", type="value_error")
    field = field_path(first.loc) or None
    message = f"{field}: {first.msg}" if field else first.msg
    return error_response(422, "validation_error", message, field, detail=issues)


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    if isinstance(exc, FieldError):
        return validation_error_response([exc.issue])
    if isinstance(exc, FieldErrors):
        return validation_error_response(exc.issues)
    if isinstance(exc, QuotaExceeded):
        return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers, quota=exc.quota)
    return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _CODE_OF_STATUS.get(exc.status_code, "http_error")
    headers = dict(exc.headers) if exc.headers else None
    return error_response(exc.status_code, code, str(exc.detail), None, headers)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return validation_error_response(validation_issues(exc.errors(), exc.body))


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    logger.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal error; the server log has the details")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unexpected)
