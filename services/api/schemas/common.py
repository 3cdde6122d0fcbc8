"""Schema pieces shared by the scene, job and artifact schemas."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path
from pydantic import BaseModel, Field

from services.domain.specs import FiniteFloat, StrictModel

__all__ = ["DEFAULT_PAGE_SIZE", "MAX_OFFSET", "MAX_PAGE_SIZE", "FiniteFloat", "IdPath", "Page", "StrictModel"]

MAX_ID_LENGTH = 64
IdPath = Annotated[str, Path(min_length=1, max_length=MAX_ID_LENGTH, description="A scene or job id.")]
"""An id in a URL path (422 when longer than any id the server makes)."""

DEFAULT_PAGE_SIZE = 50
MAX_PAGE_SIZE = 200
MAX_OFFSET = 1_000_000_000
"""Largest list offset: far past any job store's rows, and within every database's integers (a larger one was a
500 from SQLite)."""


class Page(BaseModel):
    """Offset pagination of a list."""

    total: int = Field(description="Items matching the filters, over all pages.")
    limit: int = Field(description="Page size asked for.")
    offset: int = Field(description="Items skipped before this page.")


BINARY_SCHEMA: dict[str, Any] = {"type": "string", "format": "binary"}
"""OpenAPI schema of a file part or a raw binary body."""


def form_request_body(required: str, properties: dict[str, Any], other_content: dict[str, Any]) -> dict[str, Any]:
    """`openapi_extra` of a route that reads its body itself: a multipart/form-data form of `properties` (OpenAPI
    schemas by part name, `required` among them) beside `other_content` (OpenAPI media objects by media type)."""
    form = {"schema": {"type": "object", "required": [required], "properties": properties}}
    return {"requestBody": {"required": True, "content": {**other_content, "multipart/form-data": form}}}
