"""The web dashboard: one static page (`/`) and its script and style sheet, over the JSON API.

The page holds no data. It asks for an API key, keeps it in the tab's sessionStorage, and sends it as
`Authorization: Bearer` on every fetch of the JSON API and of artifact images (shown as blob URLs; presigned
S3 URLs load directly). Nothing is authorised by a cookie, so the API stays immune to cross-site request
forgery; the Content-Security-Policy allows only this origin's script, which renders every value as text.
"""

from __future__ import annotations

from importlib.resources import files
from urllib.parse import urlsplit

from fastapi import APIRouter
from fastapi.responses import Response

from services.api.deps import SettingsDep
from services.api.errors import ApiError
from services.settings import Settings

router = APIRouter(include_in_schema=False)

ASSET_TYPES = {
    "dashboard.js": "text/javascript; charset=utf-8",
    "dashboard.css": "text/css; charset=utf-8",
}
"""The files under /dashboard/ and their media types; nothing else is served from the static folder."""
AWS_S3_ORIGINS = "https://*.amazonaws.com"


def _static(name: str) -> bytes:
    return files("services.api").joinpath("static", name).read_bytes()


def image_sources(settings: Settings) -> str:
    """CSP img-src: this origin, blob URLs of fetched artifacts, and the object store for presigned URLs."""
    sources = ["'self'", "blob:", "data:"]
    if settings.resolved_storage_url.startswith("s3://"):
        if settings.s3_endpoint_url:
            parts = urlsplit(settings.s3_endpoint_url)
            sources.append(f"{parts.scheme}://{parts.netloc}")
        else:
            sources.append(AWS_S3_ORIGINS)
    return " ".join(sources)


def security_headers(settings: Settings) -> dict[str, str]:
    policy = "; ".join((
        "default-src 'none'",
        "script-src 'self'",
        "style-src 'self'",
        f"img-src {image_sources(settings)}",
        "connect-src 'self'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    ))
    return {
        "Content-Security-Policy": policy,
        "X-Content-Type-Options": "nosniff",
        "Referrer-Policy": "no-referrer",
        "X-Frame-Options": "DENY",
        "Cache-Control": "no-cache",
    }


@router.get("/")
def dashboard(settings: SettingsDep) -> Response:
    """The dashboard page (public: a shell that shows nothing until it is given an API key)."""
    return Response(_static("index.html"), media_type="text/html; charset=utf-8", headers=security_headers(settings))


@router.get("/dashboard/{name}")
def dashboard_asset(name: str, settings: SettingsDep) -> Response:
    """The dashboard's script and style sheet."""
    media_type = ASSET_TYPES.get(name)
    if media_type is None:
        raise ApiError(404, "not_found", f"no dashboard file {name!r}")
    return Response(_static(name), media_type=media_type, headers=security_headers(settings))
