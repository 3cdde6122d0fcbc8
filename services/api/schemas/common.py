"""Schema pieces shared by the scene, job and artifact schemas."""

from __future__ import annotations

from typing import Annotated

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
