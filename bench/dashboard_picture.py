"""The README's dashboard picture, from a real demo-sized job: the demo's indoor toy world (40 training and 20
test frames at 80x60) goes through one farm `pipeline` job (NeRF-W, LENS cameras at 5 per real image on the
indoor grid, renders at 80x60, CoordiNet) on a real API and a real worker, and headless Chromium signs in to the
dashboard and photographs the job's page.

    .venv/bin/python -u bench/dashboard_picture.py                    # writes bench/results/dashboard.png
    .venv/bin/python -u bench/dashboard_picture.py --nerf-steps 50    # a quick look (blurry renders)

Writes bench/results/dashboard.png and bench/results/dashboard_picture.json (the job's body, timings and
metrics, the machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests" / "client"))
sys.path.insert(0, str(REPO_ROOT / "tests"))

from farm_harness import Farm  # noqa: E402
from minifarm import MINI_FARM  # noqa: E402

from lens_client.documents import RegressorMetrics  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results"
CHROMIUM = "/usr/bin/chromium"


def pipeline_body(scene_id: str, nerf_steps: int, epochs: int) -> dict:
    """The demo's stages as one farm job (lens_core.pipeline.DemoConfig's sizes)."""
    return {
        "kind": "pipeline",
        "scene_id": scene_id,
        "nerf": {"preset": "small", "steps": nerf_steps},
        # The indoor preset's distances (DESIGN.md) on the demo's r_v = 32 density grid (lens_core.pipeline.DemoConfig).
        "poses": {"parameters": {"grid": "3d", "r_v": 32, "t_sigma": 20.0, "d_max_m": 0.5, "d_sigma_m": 0.2,
                                 "e_max_m": 0.2, "theta_deg": 20.0}, "ratio": 5, "seed": 0},
        "render": {"resolution": {"width": 80, "height": 60}, "chunk_size": 25},
        "regressor": {"backbone": "mobilenet_v3_small", "epochs": epochs, "batch_size": 32},
    }


def photograph(url: str, key: str, job_id: str, path: Path) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(f"{url}/")
            page.fill("#api-key", key)
            page.click("#login button[type=submit]")
            page.goto(f"{url}/#/jobs/{job_id}")
            page.wait_for_selector('#metrics [data-metric="median_translation_m"]', timeout=60_000)
            deadline = time.monotonic() + 60  # page.evaluate polls: wait_for_function's eval is refused by the CSP
            while not page.evaluate("() => [...document.querySelectorAll('#pictures img, #thumbnails img')]"
                                    ".every(i => i.complete && i.naturalWidth > 0)"):
                assert time.monotonic() < deadline, "the job page's pictures did not load"
                time.sleep(0.2)
            page.screenshot(path=str(path), full_page=True)
        finally:
            browser.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nerf-steps", type=int, default=600, help="NeRF-W steps (the demo's budget).")
    parser.add_argument("--epochs", type=int, default=30, help="CoordiNet epochs.")
    parser.add_argument("--timeout-s", type=float, default=7200)
    args = parser.parse_args()

    from lens_core.datasets.toyworld import make_scene, write_scene

    with tempfile.TemporaryDirectory(prefix="lens-dashboard-") as scratch:
        workdir = Path(scratch)
        folder = workdir / "indoor-world"
        write_scene(make_scene("indoor", n_train=40, n_test=20, width=80, height=60), folder, progress=False)
        (workdir / "farm").mkdir()
        # The production limits, not the tests' small ones (60 frames are more archive members than those allow).
        farm = Farm(workdir / "farm", dataclasses.replace(MINI_FARM, api_env={
            "LENS_MAX_ARCHIVE_MEMBERS": "200000", "LENS_MAX_POSES": "100000", "LENS_MAX_UPLOAD_BYTES": str(4 * 1024**3),
            "LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES": str(32 * 1024**3), "LENS_MAX_IMAGE_PIXELS": "50000000",
            "LENS_MAX_RESOLUTION": "4096", "LENS_MAX_REQUEST_BYTES": str(8 * 1024**2)}))
        try:
            with farm.client() as client:
                scene = client.wait_for_scene(client.upload_scene(folder).id, timeout=300)
                body = pipeline_body(scene.id, args.nerf_steps, args.epochs)
                started = time.monotonic()
                job = client.create_job(body)
                print(f"job {job.id} submitted", flush=True)
                job = client.wait_for_job(job.id, timeout=args.timeout_s, poll=5.0,
                                          on_update=lambda j: print(f"  {j.stage} {j.progress.fraction}", flush=True))
                wall_s = time.monotonic() - started
                if job.state != "succeeded":
                    raise SystemExit(f"job {job.id} ended {job.state}: {job.error}\n{farm.logs()}")
                client.download(f"jobs/{job.id}/metrics.json", workdir / "metrics.json")
                metrics = RegressorMetrics.from_json((workdir / "metrics.json").read_bytes())
            photograph(farm.url, farm.key, job.id, RESULTS / "dashboard.png")
        finally:
            farm.stop()
    summary = {
        "machine": f"{platform.platform()}; {platform.processor() or platform.machine()}",
        "command": "python bench/dashboard_picture.py " + " ".join(sys.argv[1:]),
        "rows": [{"job_wall_s": round(wall_s, 1), "median_translation_m": metrics.median_translation_m,
                  "median_rotation_deg": metrics.median_rotation_deg, "frames": metrics.frames}],
        "body": body,
        "job_wall_s": round(wall_s, 1),
    }
    (RESULTS / "dashboard_picture.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"| job wall s | median m | median deg | frames |\n|---|---|---|---|\n| {wall_s:.0f} | "
          f"{metrics.median_translation_m} | {metrics.median_rotation_deg} | {metrics.frames} |")


if __name__ == "__main__":
    main()
