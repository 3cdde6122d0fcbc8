"""The dashboard's localize panel in real headless Chromium: on the mini farm's finished pipeline job, images are
dropped on the panel (a real `drop` event carrying files), the page posts them to the localize route and draws each
pose with its 95 % uncertainty ellipse on the top-down plot; the numbers drawn are the API's, and the ellipse is the
one worked out here from the covariance. A bad file shows the API's 422 message. The screenshot goes to a temp
folder only."""

from __future__ import annotations

import base64
import math

import numpy as np
import pytest
from browser import WAIT_MS, until

pytestmark = pytest.mark.slow

DROP_FILES = """([selector, files]) => {
  const transfer = new DataTransfer();
  for (const [name, type, b64] of files) {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    transfer.items.add(new File([bytes], name, { type }));
  }
  const zone = document.querySelector(selector);
  zone.dispatchEvent(new DragEvent("dragover", { dataTransfer: transfer, bubbles: true, cancelable: true }));
  zone.dispatchEvent(new DragEvent("drop", { dataTransfer: transfer, bubbles: true, cancelable: true }));
}"""
CHI2_95 = -2 * math.log(0.05)
"""The 95 % quantile of the chi-square distribution with 2 degrees of freedom (5.991)."""


def drop(page, files: list[tuple[str, str, bytes]]) -> None:
    page.evaluate(DROP_FILES, ["#localize-drop", [[name, kind, base64.b64encode(data).decode()]
                                                  for name, kind, data in files]])


def sign_in_to_job(page, farm, job_id: str) -> None:
    page.goto(f"{farm.url}/")
    page.wait_for_selector("#login:not([hidden])")
    page.fill("#api-key", farm.key)
    page.click("#login button[type=submit]")
    page.locator(f'tr[data-job-id="{job_id}"]').wait_for(timeout=WAIT_MS)
    page.goto(f"{farm.url}/#/jobs/{job_id}")
    page.wait_for_selector("#localize-drop", timeout=WAIT_MS)


def test_dropped_images_are_localized_on_the_top_down_plot(farm, pipeline_job, browser_page, tmp_path):
    page, problems = browser_page
    job_id = pipeline_job.id
    with farm.client() as client:
        names = {artifact.name for artifact in client.iter_artifacts(job_id)}
        assert "regressor/regressor.onnx" in names  # the farm's trainer exported it next to the checkpoint
        view = client.read_artifact(f"jobs/{job_id}/views/000003.png")
        frame = client.read_artifact(f"jobs/{job_id}/views/000005.png")
        expected = client.localize(job_id, ("view3.png", view), ("view5.png", frame))
    sign_in_to_job(page, farm, job_id)
    drop(page, [("view3.png", "image/png", view), ("view5.png", "image/png", frame)])
    until(page, "() => document.querySelectorAll('#localize-plot g.localized').length === 2")

    drawn = page.eval_on_selector_all("#localize-plot g.localized", """groups => groups.map(g => ({
        name: g.dataset.name, x: +g.dataset.x, y: +g.dataset.y, major: +g.dataset.major, minor: +g.dataset.minor,
        angle: +g.dataset.angle, ellipses: g.querySelectorAll('ellipse').length}))""")
    assert [d["name"] for d in drawn] == ["view3.png", "view5.png"]
    for shown, answer in zip(drawn, expected.images, strict=True):
        assert (shown["x"], shown["y"]) == pytest.approx(answer.position[:2], rel=1e-12, abs=1e-12)
        assert shown["ellipses"] == 1
        # The 95 % ellipse of the x-y block: semi-axes sqrt(5.991 lambda) for its eigenvalues lambda.
        block = np.asarray(answer.covariance)[:2, :2]
        small, large = np.linalg.eigvalsh(block)
        assert shown["major"] == pytest.approx(math.sqrt(CHI2_95 * large), rel=1e-9)
        assert shown["minor"] == pytest.approx(math.sqrt(CHI2_95 * small), rel=1e-9)
        if large - small > 1e-12 * large:  # a circle has no direction
            direction = np.linalg.eigh(block)[1][:, 1]
            assert abs(math.sin(shown["angle"] - math.atan2(direction[1], direction[0]))) < 1e-6
    rows = page.locator("#localize-result tbody tr")
    assert rows.count() == 2
    first = expected.images[0].position
    assert rows.nth(0).locator("td.pose").inner_text() == ", ".join(f"{v:.3f}" for v in first)
    status = page.inner_text("#localize-status")
    assert f"2 localized by jobs/{job_id}/regressor/regressor.onnx" in status and "95 %" in status
    # The pipeline's virtual cameras are drawn under the poses (minifarm.VIRTUAL_VIEWS = 8).
    assert page.locator("#localize-plot circle.virtual").count() == 8

    # A file that is not an image: the API's 422, naming it, on the panel; the poses drawn so far stay.
    drop(page, [("notes.txt", "text/plain", b"not pixels")])
    page.locator("#localize-status.error", has_text="notes.txt").wait_for(timeout=WAIT_MS)
    assert "422 validation_error: images[0]: notes.txt: not a PNG, JPEG, WebP or BMP image" in page.inner_text(
        "#localize-status")
    assert page.locator("#localize-plot g.localized").count() == 2

    shot = tmp_path / "dashboard-localize.png"
    page.locator("#localize").screenshot(path=str(shot))
    assert shot.stat().st_size > 5_000
    assert [p for p in problems if "status of 422" not in p] == []
