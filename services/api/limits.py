"""Request body limits, enforced while the body streams in: 413 as a typed error, before or during the read.

A declared Content-Length over the limit is refused before the app runs. A body without one (chunked) is
counted as it arrives; the read that crosses the limit raises `BodyTooLarge`, which the error handlers render.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.api.errors import error_response


def media_type(request: Request) -> str:
    """The request's media type in lower case, parameters dropped (`multipart/form-data`); empty when none."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def read_body(request: Request, limit: int, too_large: Callable[[], Exception]) -> bytes:
    """The whole body of `request`, read as it streams; `too_large()` is raised as soon as it passes `limit` bytes
    (a route's own limit, below the one the middleware enforces)."""
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise too_large()
        chunks.append(chunk)
    return b"".join(chunks)


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(status_code=413, detail=f"request body exceeds {limit} bytes")


@dataclass(frozen=True)
class RouteLimit:
    """A body limit for requests whose method and path match."""

    method: str
    path: str
    """The route's path; a `{name}` segment matches any one segment (`/v1/regressors/{job_id}/localize`)."""
    max_bytes: int

    def matches(self, method: str, path: str) -> bool:
        if method != self.method:
            return False
        wanted, given = self.path.split("/"), path.rstrip("/").split("/")
        return len(wanted) == len(given) and all(
            (part.startswith("{") and part.endswith("}") and bool(segment)) or part == segment
            for part, segment in zip(wanted, given, strict=True)
        )


class BodyLimitMiddleware:
    """`default_bytes` for every request, or the first matching `RouteLimit`."""

    def __init__(self, app: ASGIApp, default_bytes: int, routes: tuple[RouteLimit, ...] = ()) -> None:
        self.app = app
        self.default_bytes = default_bytes
        self.routes = routes

    def limit_for(self, method: str, path: str) -> int:
        for route in self.routes:
            if route.matches(method, path):
                return route.max_bytes
        return self.default_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["method"], scope["path"])
        declared = _content_length(scope)
        if declared is not None and declared > limit:
            await _too_large(limit)(scope, receive, send)
            return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge:
            if started:
                raise
            await _too_large(limit)(scope, receive, send)


def _too_large(limit: int):
    message = f"request body exceeds {limit} bytes"
    return error_response(413, "content_too_large", message, headers={"Connection": "close"})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
