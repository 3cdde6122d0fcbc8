"""Health probes (no API key): liveness without dependencies, readiness of database, broker and storage; metrics."""

from __future__ import annotations

import time
from collections.abc import Callable

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel

from services.api.deps import PrincipalDep, ServicesDep
from services.api.errors import error_responses
from services.api.metrics import CONTENT_TYPE
from services.prometheus import exposition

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


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses=error_responses(401),
    tags=["health"],
)
async def metrics(services: ServicesDep, principal: PrincipalDep) -> Response:
    """Prometheus metrics (needs an API key: configure the scrape job with `authorization: credentials`): requests
    by route and status, latency histograms, jobs by kind and state, scenes, queue depths. Under several uvicorn
    workers (`lens serve --workers N`) every process's counts are summed, whichever process answers."""
    body = await run_in_threadpool(exposition, services.metrics.registry, services.scrape_collectors)
    return Response(body, media_type=CONTENT_TYPE)
