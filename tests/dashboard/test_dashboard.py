"""The dashboard at `/`: the page itself over HTTP, then in real headless Chromium (Debian's /usr/bin/chromium,
driven by playwright) against the mini farm's API with a finished pipeline job: sign in, the job list with the
job at 100 % and a new job appearing and finishing live, the job page with stages, the pose plot, thumbnails
and metrics, the scene page. A screenshot of the job page goes to the test's temp folder."""

from __future__ import annotations

import json

import httpx
import pytest
from browser import WAIT_MS, loaded_images, until

pytestmark = pytest.mark.slow

def test_the_page_is_public_but_holds_no_data(farm, pipeline_job):
    page = httpx.get(f"{farm.url}/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert pipeline_job.id not in page.text and 'id="login"' in page.text
    policy = page.headers["content-security-policy"]
    assert "script-src 'self'" in policy and "default-src 'none'" in policy and "frame-ancestors 'none'" in policy
    script = httpx.get(f"{farm.url}/dashboard/dashboard.js")
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    assert "Authorization" in script.text and "innerHTML" not in script.text
    missing = httpx.get(f"{farm.url}/dashboard/secrets.txt")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert httpx.get(f"{farm.url}/v1/jobs").status_code == 401  # the data needs the key
    spec = httpx.get(f"{farm.url}/openapi.json").json()
    assert "/" not in spec["paths"] and "/v1/jobs" in spec["paths"]


def test_dashboard_in_headless_chromium(farm, pipeline_job, browser_page, tmp_path):
    page, problems = browser_page
    job_id = pipeline_job.id
    page.goto(f"{farm.url}/")
    page.wait_for_selector("#login:not([hidden])")
    assert page.locator("#view").inner_text() == ""

    # A wrong key is refused on the form; the right one opens the job list.
    page.fill("#api-key", "lens_not-a-key")
    page.click("#login button[type=submit]")
    page.locator("#login-error", has_text="refused").wait_for(timeout=WAIT_MS)
    page.fill("#api-key", farm.key)
    page.click("#login button[type=submit]")
    row = page.locator(f'tr[data-job-id="{job_id}"]')
    row.wait_for(timeout=WAIT_MS)
    assert row.locator(".pct").inner_text() == "100%"
    assert row.locator("progress").evaluate("bar => bar.value") == 100
    assert row.get_attribute("data-state") == "succeeded"
    assert page.evaluate("sessionStorage.getItem('lens.apiKey')") == farm.key

    # A job submitted now shows up and runs to 100 % on the open page, which only polls the JSON API.
    with farm.client() as client:
        render = client.create_job({"kind": "render", "checkpoint": {"job_id": job_id}, "poses_job_id": job_id,
                                    "resolution": {"width": 16, "height": 12}, "chunk_size": 1})
    live = page.locator(f'tr[data-job-id="{render.id}"][data-state="succeeded"]')
    live.wait_for(timeout=WAIT_MS)
    assert live.locator(".pct").inner_text() == "100%"

    # The job page: four stages, the pose plot and the other pictures, 8 thumbnails, the regressor metrics.
    row.locator("a").click()
    page.wait_for_url(f"**/#/jobs/{job_id}")
    until(page, "n => document.querySelectorAll('#thumbnails img').length === n", 8)
    until(page, "() => [...document.querySelectorAll('#thumbnails img, #pictures img')]"
                ".every(i => i.complete && i.naturalWidth > 0)")
    assert loaded_images(page, "#pose-plot img") == 1
    assert loaded_images(page, "#contact-sheet img") == 1 and loaded_images(page, "#error-cdf img") == 1
    assert loaded_images(page, "#thumbnails img") == 8
    size = page.eval_on_selector("#thumbnails img", "i => [i.naturalWidth, i.naturalHeight]")
    assert size == [24, 18]  # minifarm.VIEW_SIZE
    stages = page.locator("#stages tbody tr")
    assert stages.count() == 4
    assert [stages.nth(i).get_attribute("data-stage") for i in range(4)] == [
        "nerf_train", "poses", "render", "train_regressor"]
    assert page.locator("#stages .state-succeeded").count() == 4
    with farm.client() as client:
        metrics = json.loads(client.read_artifact(f"jobs/{job_id}/metrics.json"))
    page.wait_for_selector('#metrics [data-metric="median_translation_m"]')
    assert page.inner_text('#metrics [data-metric="frames"]') == str(metrics["frames"]) == "4"
    shown_m = page.inner_text('#metrics [data-metric="median_translation_m"]')
    assert shown_m.endswith(" m") and float(shown_m[:-2]) == pytest.approx(metrics["median_translation_m"], rel=1e-2)
    assert page.inner_text('#metrics [data-metric="synthetic_frames"]') == "8"
    screenshot = tmp_path / "dashboard.png"
    page.screenshot(path=str(screenshot), full_page=True)
    assert screenshot.stat().st_size > 20_000

    # The scene page: its record and the jobs on it.
    page.click(f'#summary a[href="#/scenes/{pipeline_job.scene_id}"]')
    page.locator(f'#scene-jobs tr[data-job-id="{job_id}"]').wait_for(timeout=WAIT_MS)
    facts = page.inner_text("#scene")
    assert "micro-toyworld" in facts and "train 8, test 4" in facts and "valid" in facts

    # Signing out forgets the key.
    page.click("#sign-out")
    page.wait_for_selector("#login:not([hidden])")
    assert page.evaluate("sessionStorage.getItem('lens.apiKey')") is None
    assert problems == []


def test_the_job_page_follows_the_event_stream(idle, browser_page):
    # On the API with no worker the job stays queued, so the page is surely following it when it is cancelled.
    page, problems = browser_page
    requests = []
    page.on("request", lambda request: requests.append(request.url))
    job_id = idle.queued_job()
    page.goto(f"{idle.url}/")
    page.fill("#api-key", idle.key)
    page.click("#login button[type=submit]")
    page.goto(f"{idle.url}/#/jobs/{job_id}")
    page.wait_for_selector('#summary[data-live="events"]', timeout=WAIT_MS)
    assert page.locator("#summary .state-queued").count() >= 1
    reads = sum(url.endswith(f"/v1/jobs/{job_id}") for url in requests)
    with idle.client() as client:
        client.cancel_job(job_id)
    # The stream's `state cancelled` event refreshes the page (no timer runs while the stream is open) and ends it.
    page.wait_for_selector('#summary[data-live="done"]', timeout=WAIT_MS)
    assert page.locator("#summary .state-cancelled").count() >= 1
    assert sum(url.endswith(f"/v1/jobs/{job_id}/events") for url in requests) == 1
    # One read before the stream, then one per event (the cancel: stage cancelled is not sent for a stage that
    # never ran, so `state cancelled` only) and the last one: far fewer than 1 s polls would make over the wait.
    assert sum(url.endswith(f"/v1/jobs/{job_id}") for url in requests) - reads <= 3
    assert not problems, problems
