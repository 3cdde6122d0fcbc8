"""Real headless Chromium for the dashboard tests (Debian's /usr/bin/chromium, driven by playwright), and helpers
that poll the page without eval (which the dashboard's Content-Security-Policy forbids)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
WAIT_MS = 30_000


def chromium_page(tmp_path: Path) -> Iterator[tuple[Any, list[str]]]:
    """Headless Chromium (Debian's) driven by playwright, its profile in `tmp_path`; the page and the problems it
    reported (page errors, console errors other than the 401s of a refused key)."""
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: run `bash scripts/ensure_browser.sh` (make test does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1280, "height": 900},
        )
        problems = []
        page = context.pages[0] if context.pages else context.new_page()
        page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
        page.on("console", lambda message: problems.append(f"console {message.type}: {message.text}")
                if message.type == "error" and "401" not in message.text else None)
        try:
            yield page, problems
        finally:
            context.close()


def until(page, script: str, arg=None, timeout_s: float = WAIT_MS / 1000):
    """Poll `script` (a JS function) in the page from here until it returns something truthy. (Playwright's own
    wait_for_function evaluates its predicate with eval, which the dashboard's CSP rightly forbids.)"""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(script, arg)
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {script}"
        time.sleep(0.1)


def loaded_images(page, selector: str) -> int:
    """How many <img> under `selector` have decoded (naturalWidth > 0)."""
    return page.eval_on_selector_all(selector, "imgs => imgs.filter(i => i.complete && i.naturalWidth > 0).length")
