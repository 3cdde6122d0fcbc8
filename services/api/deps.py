"""FastAPI dependencies (Annotated): settings, database session, object store, dispatcher, regressor cache,
and the `Principal` a request acts for (its API key's owner and role; services/api/tenancy.py scopes queries to
it)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated

import redis
from fastapi import Depends, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from services.api.auth import find_key, hash_key
from services.api.errors import ApiError
from services.api.keycache import ApiKeyCache
from services.api.localizer import RegressorCache
from services.api.metrics import HttpMetrics, JobStoreCollector
from services.api.tenancy import Principal
from services.db import Database
from services.dispatch import Dispatcher
from services.prometheus import QueueDepthCollector
from services.settings import Settings
from services.storage import ObjectStore, open_store


@dataclass
class AppServices:
    """Everything a request handler may use; one per app, made by `create_app`."""

    settings: Settings
    db: Database
    store: ObjectStore
    dispatcher: Dispatcher
    metrics: HttpMetrics
    key_cache: ApiKeyCache
    scrape_collectors: tuple
    """What `/metrics` reads at scrape time: the job store's counts and the broker's queues."""
    broker_redis: redis.Redis
    """A Redis client on the broker, for queue depths (short timeouts: a scrape never hangs on it)."""
    regressors: RegressorCache
    """The exported regressors' ONNX Runtime sessions, LRU by job id (the localize route)."""

    @classmethod
    def open(cls, settings: Settings) -> AppServices:
        db = Database(settings.resolved_database_url)
        broker_redis = redis.Redis.from_url(settings.broker_url, socket_timeout=settings.broker_timeout_s,
                                            socket_connect_timeout=settings.broker_timeout_s)
        return cls(
            settings=settings,
            db=db,
            store=open_store(settings.resolved_storage_url, settings.s3_endpoint_url, settings.s3_region),
            dispatcher=Dispatcher(settings.broker_url, settings.broker_timeout_s, settings.broker_key_prefix),
            metrics=HttpMetrics(),
            key_cache=ApiKeyCache(settings.api_key_cache_s),
            scrape_collectors=(JobStoreCollector(db),
                               QueueDepthCollector(broker_redis, settings.broker_key_prefix)),
            broker_redis=broker_redis,
            regressors=RegressorCache(settings.localize_model_cache),
        )

    def close(self) -> None:
        self.broker_redis.close()
        self.dispatcher.close()
        self.db.dispose()


async def get_services(request: Request) -> AppServices:
    return request.app.state.services


ServicesDep = Annotated[AppServices, Depends(get_services)]


async def get_settings(services: ServicesDep) -> Settings:
    return services.settings


async def get_store(services: ServicesDep) -> ObjectStore:
    return services.store


async def get_dispatcher(services: ServicesDep) -> Dispatcher:
    return services.dispatcher


async def get_regressors(services: ServicesDep) -> RegressorCache:
    return services.regressors


async def get_session(services: ServicesDep) -> AsyncIterator[Session]:
    """A session for the request. It connects on first use (in the handler's thread); handlers commit."""
    with services.db.sessions() as session:
        yield session


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[ObjectStore, Depends(get_store)]
DispatcherDep = Annotated[Dispatcher, Depends(get_dispatcher)]
SessionDep = Annotated[Session, Depends(get_session)]
RegressorsDep = Annotated[RegressorCache, Depends(get_regressors)]

_UNAUTHORIZED_HEADERS = {"WWW-Authenticate": "Bearer"}
BEARER = HTTPBearer(
    auto_error=False, scheme_name="bearerAuth", description="An API key (`lens admin create-key`), sent as "
    "`Authorization: Bearer <key>`.",
)
"""The OpenAPI security scheme of every route that needs a key (Swagger's Authorize button, generated clients);
`current_principal` checks the header itself, with the farm's own error bodies."""


def _lookup_key(services: AppServices, token: str) -> Principal | None:
    with services.db.sessions() as session:
        row = find_key(session, services.settings.secret_key.get_secret_value(), token)
        return None if row is None else Principal(key_id=row.id, key_name=row.name, owner=row.owner, role=row.role)


async def current_principal(
    request: Request,
    services: ServicesDep,
    _documented: Annotated[HTTPAuthorizationCredentials | None, Security(BEARER)] = None,
) -> Principal:
    """Who the request acts for: the owner and role of the API key of `Authorization: Bearer <key>`; 401 when the
    key is missing, malformed, unknown or revoked.

    A key the job store confirmed less than `LENS_API_KEY_CACHE_S` ago is taken from the app's `ApiKeyCache`
    (no session, no thread); anything else is looked up."""
    header = request.headers.get("authorization")
    if not header:
        raise ApiError(401, "unauthorized", "missing Authorization: Bearer <api key>", headers=_UNAUTHORIZED_HEADERS)
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise ApiError(401, "unauthorized", "expected Authorization: Bearer <api key>", headers=_UNAUTHORIZED_HEADERS)
    digest = hash_key(services.settings.secret_key.get_secret_value(), token)
    key = services.key_cache.get(digest)
    if key is None:
        key = await run_in_threadpool(_lookup_key, services, token)
        if key is None:
            raise ApiError(401, "unauthorized", "invalid or revoked API key", headers=_UNAUTHORIZED_HEADERS)
        services.key_cache.put(digest, key)
    return key


PrincipalDep = Annotated[Principal, Depends(current_principal)]
"""The request's principal; every route that reads or writes scenes and jobs scopes them with it
(`services.api.tenancy.scoped` / `owned`)."""
