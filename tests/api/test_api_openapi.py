"""The OpenAPI document as tools read it: a Bearer security scheme on every route that needs a key, stable
operation ids, per-route error responses with the error body, and Swagger UI and ReDoc served by the API itself
(checked in real headless Chromium: the pages render and not one request leaves the API's origin)."""

from __future__ import annotations

from pathlib import Path

import pytest

OPERATIONS = {
    ("get", "/healthz"): "healthz",
    ("get", "/readyz"): "readyz",
    ("get", "/metrics"): "metrics",
    ("post", "/v1/scenes"): "create_scene",
    ("get", "/v1/scenes"): "list_scenes",
    ("get", "/v1/scenes/{scene_id}"): "get_scene",
    ("delete", "/v1/scenes/{scene_id}"): "delete_scene",
    ("post", "/v1/jobs"): "create_job",
    ("get", "/v1/jobs"): "list_jobs",
    ("get", "/v1/jobs/{job_id}"): "get_job",
    ("post", "/v1/jobs/{job_id}/cancel"): "cancel_job",
    ("get", "/v1/jobs/{job_id}/artifacts"): "list_artifacts",
    ("get", "/v1/artifacts/{key}"): "download_artifact",
    ("get", "/v1/jobs/{job_id}/events"): "job_events",
    ("post", "/v1/regressors/{job_id}/localize"): "localize",
}
"""operationId of each operation: what generated clients name their methods, so a rename breaks users."""
PUBLIC = {("get", "/healthz"), ("get", "/readyz")}
CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def spec(sqlite_api) -> dict:
    return sqlite_api.anonymous.get("/openapi.json").json()


def operations(spec: dict) -> dict[tuple[str, str], dict]:
    return {(method, path): op for path, ops in spec["paths"].items() for method, op in ops.items()}


def test_operation_ids_are_the_handler_names(spec):
    found = {key: op["operationId"] for key, op in operations(spec).items() if key in OPERATIONS}
    assert found == OPERATIONS
    ids = [op["operationId"] for op in operations(spec).values()]
    assert len(ids) == len(set(ids))


def test_every_route_but_the_probes_declares_the_bearer_scheme(spec):
    assert spec["components"]["securitySchemes"]["bearerAuth"]["type"] == "http"
    assert spec["components"]["securitySchemes"]["bearerAuth"]["scheme"] == "bearer"
    for key, op in operations(spec).items():
        if key in PUBLIC:
            assert "security" not in op, key
        else:
            assert op["security"] == [{"bearerAuth": []}], key
            assert op["responses"]["401"]["content"]["application/json"]["schema"] == {
                "$ref": "#/components/schemas/ErrorResponse"}, key


def test_error_responses_are_per_route(spec):
    ops = operations(spec)
    # A read of one resource can miss it; a list cannot; only the routes that upload or dispatch can find the
    # broker or store down; only uploads can meet an unsupported content type.
    assert sorted(ops[("get", "/v1/jobs/{job_id}")]["responses"]) == ["200", "401", "404", "422"]
    assert sorted(ops[("get", "/v1/jobs")]["responses"]) == ["200", "401", "422"]
    assert sorted(ops[("post", "/v1/jobs")]["responses"]) == ["202", "400", "401", "409", "413", "422"]
    assert sorted(ops[("post", "/v1/scenes")]["responses"]) == ["201", "400", "401", "413", "415", "422", "503"]
    assert sorted(ops[("delete", "/v1/scenes/{scene_id}")]["responses"]) == ["204", "401", "404", "409", "422"]
    assert "416" in ops[("get", "/v1/artifacts/{key}")]["responses"]


def test_docs_pages_and_assets_come_from_the_api(sqlite_api):
    for page, asset in (("/docs", "/docs/assets/swagger-ui-bundle.js"), ("/redoc", "/docs/assets/redoc.standalone.js")):
        html = sqlite_api.anonymous.get(page)
        assert html.status_code == 200 and asset in html.text
        assert "cdn." not in html.text and "fonts.googleapis" not in html.text and "https://" not in html.text
    script = sqlite_api.anonymous.get("/docs/assets/swagger-ui-bundle.js")
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    assert len(script.content) > 500_000  # the whole bundle, not a stub
    css = sqlite_api.anonymous.get("/docs/assets/swagger-ui.css")
    assert css.headers["content-type"].startswith("text/css")
    missing = sqlite_api.anonymous.get("/docs/assets/../../settings.py")
    assert missing.status_code == 404
    assert sqlite_api.anonymous.get("/docs/assets/index.js").json()["error"]["code"] == "not_found"


@pytest.mark.slow
def test_swagger_and_redoc_render_offline_in_chromium(sqlite_api, tmp_path):
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: run `bash scripts/ensure_browser.sh` (make test does)")
    from playwright.sync_api import sync_playwright

    base = sqlite_api.server.base_url
    outside: list[str] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                             args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        try:
            page = browser.new_page()
            # A request for another origin is either never sent (the page's CSP blocks it) or a leak.
            page.on("requestfinished", lambda request: None if request.url.startswith((base, "data:", "blob:"))
                    else outside.append(request.url))
            page.on("requestfailed", lambda request: None if request.url.startswith((base, "data:", "blob:"))
                    or "csp" in (request.failure or "").lower() else outside.append(request.url))
            page.goto(f"{base}/docs")
            page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
            assert "LENS farm API" in page.inner_text(".swagger-ui .info .title")
            page.click(".btn.authorize")  # the Authorize dialog offers the bearer scheme
            page.wait_for_selector(".auth-container", timeout=10_000)
            assert "bearerAuth" in page.inner_text(".auth-container")
            assert page.locator(".opblock-summary-operation-id", has_text="create_job").count() == 1
            page.goto(f"{base}/redoc")
            page.wait_for_selector("h1", timeout=30_000)
            assert "LENS farm API" in page.inner_text("h1")
        finally:
            browser.close()
    assert outside == []
