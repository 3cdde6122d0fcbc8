"""The app's own route table, read as `create_app` builds it, so a test over "every route" covers a route the day
it is added."""

from __future__ import annotations

import re

from fastapi.routing import iter_route_contexts
from starlette.routing import Mount

from services.api.main import create_app
from services.settings import Settings

HEALTH = {"/healthz", "/readyz"}
STATIC = {"/", "/dashboard/{name}"}
"""The web dashboard's page, script and style sheet: static files holding no data; the page asks for a key and
sends it with every API call it makes (services/api/routes/dashboard.py)."""


def app_and_routes(tmp_path) -> tuple[object, list[tuple[str, str]]]:
    """The app as `create_app` builds it, and every (method, path template) it serves, included routers too."""
    app = create_app(Settings(data_dir=tmp_path, broker_url="redis://127.0.0.1:1/0"))
    routes = []
    for context in iter_route_contexts(app.routes):
        route = context.original_route
        if isinstance(route, Mount):
            routes.append(("GET", context.path.rstrip("/") + "/index.html"))
        else:
            routes.extend((method, context.path) for method in sorted(set(route.methods) - {"HEAD"}))
    return app, routes


def documentation(app) -> set[str]:
    """The API's own description: the OpenAPI document and the pages that render it, Swagger UI and ReDoc with
    their assets served by the API itself (services/api/routes/docs.py; public, like its README)."""
    from services.api.routes.docs import ASSETS_PATH

    return {app.openapi_url, "/docs", "/redoc", f"{ASSETS_PATH}/{{name}}"}


def public_paths(app) -> set[str]:
    """What answers without a key: the health probes, the documentation and the dashboard's static files."""
    return HEALTH | documentation(app) | STATIC


def path_parameters(path: str) -> list[str]:
    """The parameter names of a path template (`{key:path}` gives `key`)."""
    return re.findall(r"\{(\w+)(?::path)?\}", path)


def concrete(path: str, values: dict[str, str]) -> str:
    """A path template with its parameters filled from `values` ("x" for any other)."""
    return re.sub(r"\{(\w+)(?::path)?\}", lambda match: values.get(match.group(1), "x"), path)
