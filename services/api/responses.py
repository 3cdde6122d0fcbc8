"""JSON responses straight from pydantic models: pydantic-core writes the bytes, with no `dict` in between and
no second validation of a model the handler has just built."""

from __future__ import annotations

from fastapi.responses import Response
from pydantic import BaseModel


class ModelResponse(Response):
    """`model` as `application/json` (the same bytes as `JSONResponse(model.model_dump(mode="json"))`)."""

    media_type = "application/json"

    def __init__(self, model: BaseModel, status_code: int = 200, headers: dict[str, str] | None = None) -> None:
        super().__init__(model.model_dump_json().encode(), status_code=status_code, headers=headers)
