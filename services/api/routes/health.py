"""Health probes (no API key): liveness without dependencies, readiness of database, broker and storage; metrics."""

from __future__ import annotations

import time
from collections.abc import Callable

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import BaseModel
from sqlalchemy import func, select

from services.api.deps import ApiKeyDep, ServicesDep
from services.api.errors import ERROR_RESPONSES
from services.api.metrics import CONTENT_TYPE, gauge_lines
from services.db import Job, Scene

router = APIRouter()


class Liveness(BaseModel):
    status: str


class Check(BaseModel):
    ok: bool
    seconds: float
    error: str | None = None


class Readiness(BaseModel):
    status: str
    checks: dict[str, Check]


@router.get("/healthz", response_model=Liveness, tags=["health"])
async def healthz() -> Liveness:
    """Liveness: the process answers. Touches no dependency."""
    return Liveness(status="ok")


def _check(probe: Callable[[], None]) -> Check:
    start = time.perf_counter()
    try:
        probe()
    except Exception as exc:
        return Check(ok=False, seconds=time.perf_counter() - start, error=f"{type(exc).__name__}: {exc}")
    return Check(ok=True, seconds=time.perf_counter() - start)


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}}, tags=["health"])
def readyz(services: ServicesDep) -> JSONResponse:
    """Readiness: the database answers, the broker accepts connections, the store is usable (503 otherwise)."""
    checks = {
        "database": _check(services.db.ping),
        "broker": _check(services.dispatcher.ping),
        "storage": _check(services.store.check),
    }
    ready = all(check.ok for check in checks.values())
    body = Readiness(status="ready" if ready else "unready", checks=checks)
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ready else 503)


def _store_gauges(services: ServicesDep) -> list[str]:
    with services.db.sessions() as session:
        jobs = session.execute(select(Job.kind, Job.state, func.count()).group_by(Job.kind, Job.state)).all()
        scenes = session.execute(select(Scene.validation_status, func.count()).group_by(Scene.validation_status)).all()
    return gauge_lines(
        "lens_jobs", "Jobs in the job store, by kind and state.", [({"kind": k, "state": s}, n) for k, s, n in jobs]
    ) + gauge_lines("lens_scenes", "Scenes, by validation status.", [({"validation": v}, n) for v, n in scenes])


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={401: ERROR_RESPONSES[401]},
    tags=["health"],
)
async def metrics(services: ServicesDep, key: ApiKeyDep) -> PlainTextResponse:
    """Prometheus metrics (needs an API key: configure the scrape job with `authorization: credentials`)."""
    lines = services.metrics.render() + await run_in_threadpool(_store_gauges, services)
    return PlainTextResponse("\n".join(lines) + "\n", media_type=CONTENT_TYPE)
