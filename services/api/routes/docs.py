"""The API's own documentation pages, Swagger UI at `/docs` and ReDoc at `/redoc`, with their scripts, styles and
icon served from this process (`/docs/assets/...`), so that they work on a farm with no way out to a CDN.

The assets are the Swagger UI (Apache-2.0) and ReDoc (MIT) builds that the `fastapi-offline` wheel ships; only
its static folder is used. `persistAuthorization` keeps the key given to Swagger's Authorize button across
reloads. A Content-Security-Policy keeps the browser from loading anything from elsewhere (ReDoc's footer logo
would come from its CDN, so the footer link is hidden).
"""

from __future__ import annotations

import json
import secrets
from importlib.resources import files

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from services.api.errors import ApiError

router = APIRouter(include_in_schema=False)

ASSETS_PATH = "/docs/assets"
ASSET_TYPES = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}
"""The files under /docs/assets/ and their media types; nothing else is served."""
TITLE = "LENS farm API"
SWAGGER_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title} - Swagger UI</title>
<link rel="icon" href="{assets}/favicon.png"><link rel="stylesheet" href="{assets}/swagger-ui.css"></head>
<body><div id="swagger-ui"></div><script src="{assets}/swagger-ui-bundle.js"></script>
<script nonce="{nonce}">SwaggerUIBundle({{url: {spec}, dom_id: "#swagger-ui", deepLinking: true,
persistAuthorization: true, displayOperationId: true, presets: [SwaggerUIBundle.presets.apis]}});</script>
</body></html>"""
REDOC_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title} - ReDoc</title>
<link rel="icon" href="{assets}/favicon.png">
<style nonce="{nonce}">body {{ margin: 0; }} a[href*="redocly.com"] {{ display: none; }}</style></head>
<body><redoc spec-url={spec} hide-loading></redoc><script src="{assets}/redoc.standalone.js"></script>
</body></html>"""


def _page(request: Request, template: str) -> HTMLResponse:
    """A documentation page under a Content-Security-Policy that lets the browser load nothing from elsewhere
    (the pages' own inline script and style carry a fresh nonce)."""
    nonce = secrets.token_urlsafe(16)
    spec = json.dumps(request.scope.get("root_path", "") + request.app.openapi_url)
    html = template.format(title=TITLE, assets=ASSETS_PATH, nonce=nonce, spec=spec)
    policy = "; ".join((
        "default-src 'none'",
        f"script-src 'self' 'nonce-{nonce}'",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data:",
        "font-src 'self' data:",
        "connect-src 'self'",
        "worker-src 'self' blob:",
        "base-uri 'none'",
        "frame-ancestors 'none'",
    ))
    return HTMLResponse(html, headers={"Content-Security-Policy": policy, "X-Content-Type-Options": "nosniff"})


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI over /openapi.json; the Authorize button takes an API key (Bearer)."""
    return _page(request, SWAGGER_PAGE)


@router.get("/redoc")
def redoc(request: Request) -> HTMLResponse:
    """ReDoc over /openapi.json."""
    return _page(request, REDOC_PAGE)


@router.get(ASSETS_PATH + "/{name}")
def docs_asset(name: str) -> Response:
    """A script, style sheet or icon of the documentation pages (cached for a day: they change with the wheel)."""
    media_type = ASSET_TYPES.get(name)
    if media_type is None:
        raise ApiError(404, "not_found", f"no documentation asset {name!r}")
    body = files("fastapi_offline").joinpath("static", name).read_bytes()
    return Response(body, media_type=media_type, headers={"Cache-Control": "public, max-age=86400"})
