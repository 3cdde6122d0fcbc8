"""The FastAPI app factory: `uvicorn --factory services.api.main:create_app`. Imports no torch and no workers."""

from __future__ import annotations

import gc
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.routing import APIRoute
from pydantic import BaseModel

from lens_core import __version__
from services.api.deps import AppServices
from services.api.edge import ControlCharacterMiddleware
from services.api.errors import install_error_handlers
from services.api.limits import BodyLimitMiddleware, RouteLimit
from services.api.metrics import MetricsMiddleware
from services.api.routes import artifacts, dashboard, docs, events, health, jobs, regressors, scenes
from services.api.schemas.scenes import SceneFromUri
from services.db.session import check_current
from services.settings import Settings, load_settings


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API for `settings` (default: from the `LENS_` environment). The schema is migrated at start-up, or
    only checked to be current with `LENS_MIGRATE_ON_START=false`."""
    settings = settings or load_settings()
    services = AppServices.open(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Few threads serve the blocking handlers: with the GIL, more only adds switching and unfair queueing.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.api_threads
        sys.setswitchinterval(settings.api_switch_interval_ms / 1000)
        if settings.migrate_on_start:
            await run_in_threadpool(services.db.migrate)
        else:
            await run_in_threadpool(check_current, services.db.engine)
        # Everything alive now (modules, routes, schemas, settings) lives as long as the process: move it out of
        # the collector's generations, so that a full collection under load walks only what requests made
        # (on the localize bench, one full collection of the unfrozen heap took 214 ms on a busy machine).
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            services.close()

    app = FastAPI(
        title="LENS farm API",
        version=__version__,
        description="Scenes and jobs of the LENS rendering farm. Every route but the health probes needs "
        "`Authorization: Bearer <api key>` (create one with `lens admin create-key`). The dashboard is at `/`.",
        lifespan=lifespan,
        docs_url=None,  # served by routes/docs.py from this process, not from a CDN
        redoc_url=None,
        generate_unique_id_function=operation_id,
    )
    app.state.services = services
    install_error_handlers(app)
    app.add_middleware(
        BodyLimitMiddleware,
        default_bytes=settings.max_request_bytes,
        routes=(
            RouteLimit("POST", "/v1/scenes", settings.max_upload_bytes),
            RouteLimit("POST", regressors.LOCALIZE_PATH, settings.localize_max_request_bytes),
        ),
    )
    app.add_middleware(ControlCharacterMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=services.metrics)
    # Routes match in order: the localize route, the hot path, is tried first (its prefix overlaps no other's).
    app.include_router(regressors.router)
    app.include_router(health.router)
    app.include_router(scenes.router)
    app.include_router(jobs.router)
    app.include_router(events.router)
    app.include_router(artifacts.router)
    app.include_router(dashboard.router)
    app.include_router(docs.router)
    _document_schemas(app, (SceneFromUri,))
    return app


ERROR_SCHEMA_REF = "#/components/schemas/ErrorResponse"


def operation_id(route: APIRoute) -> str:
    """OpenAPI operationId = the handler's name (`create_job`, `get_scene`, ...): stable across FastAPI versions and
    what generated clients name their methods; tests/api/test_api_openapi.py keeps the list."""
    return route.name


def _document_schemas(app: FastAPI, models: tuple[type[BaseModel], ...]) -> None:
    """Add schemas that routes reference only through `openapi_extra` (the JSON form of POST /v1/scenes), and
    document error bodies as JSON on routes whose success is another media type (FastAPI files them under the
    route's own type, e.g. text/plain for /metrics)."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            spec = generate()
            schemas = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                schemas.update(schema.pop("$defs", {}))
                schemas[model.__name__] = schema
            for operation in (op for ops in spec["paths"].values() for op in ops.values()):
                for status, response in operation.get("responses", {}).items():
                    if status[0] in "45":
                        _error_body_as_json(response)
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi


def _error_body_as_json(response: dict[str, Any]) -> None:
    content = response.get("content", {})
    for media_type in [m for m in content if m != "application/json"]:
        if content[media_type].get("schema") == {"$ref": ERROR_SCHEMA_REF}:
            content.setdefault("application/json", content.pop(media_type))
