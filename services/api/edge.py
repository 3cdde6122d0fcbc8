"""Checks at the edge of the API, before any route runs: no control characters in the URL.

Ids, names and query parameters are printable text. A NUL byte (`%00`) or another C0 control character (or DEL)
in the decoded path or in a query parameter is answered 422 here, naming where it is, instead of reaching
PostgreSQL (which refuses NUL in text and would turn the request into a 500) or a log line. Request bodies
follow the same rule through `services.domain.text.PrintableStr` in their schemas.
"""

from __future__ import annotations

from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Receive, Scope, Send

from services.api.errors import ValidationIssue, validation_error_response
from services.domain.text import CONTROL_CHARACTERS, control_character


def url_issues(path: str, query_string: bytes) -> list[ValidationIssue]:
    """One issue per path or query parameter (name or value) that holds a control character."""
    issues: list[ValidationIssue] = []
    found = control_character(path)
    if found:
        issues.append(ValidationIssue(loc=["path"], msg=f"the URL path holds the control character {found}; ids "
                                      "and names are printable text", type="control_character"))
    query = query_string.decode("latin-1")
    for name, value in parse_qsl(query, keep_blank_values=True, errors="replace"):
        found = control_character(name) or control_character(value)
        if found:
            shown = CONTROL_CHARACTERS.sub("?", name)[:64]
            issues.append(ValidationIssue(loc=["query", shown], msg=f"the query parameter holds the control "
                                          f"character {found}", type="control_character"))
    return issues


class ControlCharacterMiddleware:
    """422 for a request whose decoded path or query parameters hold a control character."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            issues = url_issues(scope["path"], scope.get("query_string", b""))
            if issues:
                await validation_error_response(issues)(scope, receive, send)
                return
        await self.app(scope, receive, send)
