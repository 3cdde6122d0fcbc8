"""Typed exceptions of the client. An `ApiError` carries the API's error body (`code`, `message`, `field`,
and for 422 every validation issue); the subclass says which HTTP status it was."""

from __future__ import annotations

import httpx
from pydantic import ValidationError

from lens_client.models import ErrorResponse, Job, QuotaIssue, ValidationIssue

MAX_TEXT_IN_MESSAGE = 500


class LensClientError(Exception):
    """Base of every error the client raises."""


class TransportError(LensClientError):
    """The API could not be reached or the connection broke (after the retries)."""

    def __init__(self, method: str, url: str, cause: Exception) -> None:
        self.method = method
        self.url = url
        self.cause = cause
        super().__init__(f"{method} {url}: cannot reach the API ({type(cause).__name__}: {cause})")


class ApiError(LensClientError):
    """The API answered with an error status."""

    status: int = 0

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: str | None = None,
        detail: list[ValidationIssue] | None = None,
        body: str = "",
        headers: dict[str, str] | None = None,
    ) -> None:
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.detail = detail or []
        self.body = body
        self.headers = headers or {}
        super().__init__(f"{status} {code}: {message}")


class BadRequest(ApiError):
    """400."""


class Unauthorized(ApiError):
    """401: no, a malformed, an unknown or a revoked API key."""


class Forbidden(ApiError):
    """403."""


class NotFound(ApiError):
    """404: no such scene, job or artifact."""


class Conflict(ApiError):
    """409: e.g. cancelling a finished job, deleting a scene in use."""


class PayloadTooLarge(ApiError):
    """413: a body or an archive over the server's limits."""


class UnsupportedMediaType(ApiError):
    """415."""


class RangeNotSatisfiable(ApiError):
    """416: a download resumed past the end of the artifact."""


class InvalidRequest(ApiError):
    """422: the body, a query parameter or a path named a bad value; `field` and `detail` say where."""


class QuotaExceeded(ApiError):
    """429: the key's owner reached a quota (`quota` names it; `headers["retry-after"]` says when to try again)."""

    quota: QuotaIssue | None = None


class ServiceUnavailable(ApiError):
    """503: the broker or the store is down (retried with backoff before this is raised)."""


class ServerError(ApiError):
    """Any other 5xx."""


_ERROR_OF_STATUS: dict[int, type[ApiError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    416: RangeNotSatisfiable,
    422: InvalidRequest,
    429: QuotaExceeded,
    503: ServiceUnavailable,
}


def error_for(response: httpx.Response) -> ApiError:
    """The typed error of an error response; its JSON error body when it has one, else the start of its text."""
    status = response.status_code
    cls = _ERROR_OF_STATUS.get(status, ServerError if status >= 500 else ApiError)
    text = response.text  # a streamed response must be read first
    headers = dict(response.headers)
    try:
        parsed = ErrorResponse.model_validate_json(response.content)
    except (ValidationError, ValueError):
        snippet = text[:MAX_TEXT_IN_MESSAGE].strip() or response.reason_phrase or "error"
        return cls(status, "http_error", snippet, body=text, headers=headers)
    error = parsed.error
    typed = cls(status, error.code, error.message, error.field, parsed.detail, text, headers)
    if isinstance(typed, QuotaExceeded):
        typed.quota = parsed.quota
    return typed


class WaitTimeout(LensClientError):
    """A job (or scene) did not finish within the time given; `last` is what was seen last."""

    def __init__(self, what: str, timeout_s: float, last: object) -> None:
        self.what = what
        self.timeout_s = timeout_s
        self.last = last
        super().__init__(f"{what} did not finish within {timeout_s:g} s")


class JobFailed(LensClientError):
    """A job that was waited for with `raise_on_failure` ended failed or cancelled."""

    def __init__(self, job: Job) -> None:
        self.job = job
        reason = f": {job.error.reason}: {job.error.message}" if job.error else ""
        super().__init__(f"job {job.id} {job.state.value}{reason}")


class DownloadError(LensClientError):
    """A download ended with the wrong size, or the server's answer made no sense for a resume."""
