"""Latency of POST /v1/regressors/{job_id}/localize through a real uvicorn, with 1 and 8 concurrent clients.

The model is the CPU preset's CoordiNet (60x80 input), trained for one epoch on 8 toy-world frames (the weights do
not change the cost of a forward pass) and exported by lens_core.regress.export. The API (SQLite, local store)
runs it with ONNX Runtime, LENS_LOCALIZE_THREADS=1 intra-op thread per run, in three configurations, each run
`--repeats` times (a fresh server each, the configurations interleaved): `lens serve`'s default (one uvicorn
process, LENS_API_SWITCH_INTERVAL_MS's default), the same process at Python's own 5 ms switch interval (and at any
`--switch-ms`), and two processes (`lens serve --workers 2`: one per core, so that the Python half of each
request, which holds the GIL, runs on both cores). Each client holds one keep-alive connection and sends one PNG
as the raw body, as soon as its last answer came back (closed loop): with 8 clients on a 2-core machine the
latency includes queueing behind the others. The first requests of each client (the model load and warm-up) are
not timed. Two images: a toy-world frame at the model's input size (80x60 PNG: the route and the model), and a
real 640x480 7-Scenes test frame (../shared/data; adds decoding and the antialiased resize to 80x60 on the server).

Prints a table and writes the `http` section of bench/results/localize_latency.json (the rest of that file is
bench/localize_latency.py's): machine, command, rows, and per configuration the median over the repeats of the
p99 with 1 and 8 clients, against the 50 ms goal.

    .venv/bin/python bench/localize_http.py --requests 1000 --repeats 3
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests" / "api"))
sys.path.insert(0, str(REPO_ROOT / "bench"))

from api_latency import RawClient, percentile, start_line  # noqa: E402
from farm_servers import ApiServer  # noqa: E402

from services.settings import Settings  # noqa: E402
from services.storage import LocalStore  # noqa: E402
from services.storage.keys import regressor_key  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results" / "localize_latency.json"
GOAL_P99_MS = 50.0
CLIENT_COUNTS = (1, 8)
API_WORKERS = (1, 2)
PYTHON_SWITCH_MS = 5.0
"""Python's own thread switch interval (sys.getswitchinterval() at start-up), milliseconds."""
LENS_SWITCH_MS = Settings.model_fields["api_switch_interval_ms"].default
"""The API's (LENS_API_SWITCH_INTERVAL_MS)."""


def configurations(extra_switch_ms: list[float]) -> list[tuple[int, float]]:
    """(uvicorn processes, switch interval ms) to time: `lens serve`'s default, the same process at Python's own
    switch interval (when the two differ) and at `extra_switch_ms`, and one process per core."""
    found = [(1, LENS_SWITCH_MS), (1, PYTHON_SWITCH_MS), *((1, ms) for ms in extra_switch_ms),
             (API_WORKERS[-1], LENS_SWITCH_MS)]
    return list(dict.fromkeys(found))


@dataclass
class Row:
    repeat: int
    api_workers: int
    switch_interval_ms: float
    image: str
    clients: int
    requests: int
    errors: int
    throughput_rps: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float


class ImageClient(RawClient):
    """RawClient (bench/api_latency.py) sending a PNG as the raw body instead of JSON."""

    def __init__(self, base_url: str, path: str, key: str, png: bytes) -> None:
        super().__init__(base_url, path, key, {})
        self.request = (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAuthorization: Bearer {key}\r\n"
            f"Content-Type: image/png\r\nContent-Length: {len(png)}\r\n\r\n"
        ).encode() + png


SEVEN_SCENES_FRAME = REPO_ROOT.parent / "shared" / "data" / "7scenes-redkitchen-subset" / "seq-02" / \
    "frame-000000.color.png"


def cpu_preset_model(folder: Path) -> tuple[Path, bytes, tuple[int, int]]:
    """(ONNX file, a PNG at the input size, (height, width)) of the CPU preset's CoordiNet."""
    import torch
    from PIL import Image

    from lens_core.datasets.toyworld import make_scene
    from lens_core.regress import TrainConfig, regress_preset, train_regressor
    from lens_core.regress.export import export_onnx

    torch.set_num_threads(1)
    preset = regress_preset("cpu")
    height, width = preset.model.image_size
    config = type(preset)(model=preset.model, train=TrainConfig(epochs=1, batch_size=8), preset=preset.preset)
    scene = make_scene("outdoor", n_train=8, n_test=2, width=width, height=height)
    result = train_regressor(scene, [], config, folder / "checkpoint", progress=False)
    path = export_onnx(result.folder, folder / "regressor.onnx")
    frame = np.asarray(scene.image(0))
    if frame.dtype != np.uint8:
        frame = np.round(np.clip(frame, 0, 1) * 255).astype(np.uint8)
    png = io.BytesIO()
    Image.fromarray(frame).save(png, "PNG")
    return path, png.getvalue(), (height, width)


async def drive(base_url: str, path: str, key: str, png: bytes, clients: int, requests: int,
                warmup: int) -> tuple[list[float], int, float]:
    latencies: list[float] = []
    errors = 0
    shares = [requests // clients + (i < requests % clients) for i in range(clients)]

    async def timed(http, count: int, start: float) -> None:
        nonlocal errors
        for _ in range(count):
            sent = time.perf_counter()
            status, _ = await http.post()
            latencies.append((time.perf_counter() - sent) * 1000)
            errors += status != 200

    elapsed = await start_line(lambda: ImageClient(base_url, path, key, png), shares, warmup, timed)
    return latencies, errors, elapsed


def serve_and_drive(work: Path, model: Path, png: bytes, size: tuple[int, int], workers: int, switch_ms: float,
                    repeat: int, args: argparse.Namespace) -> list[Row]:
    """Start an API with `workers` uvicorn processes holding the model and Python's switch interval at `switch_ms`,
    and time both images with 1 and 8 clients."""
    rows: list[Row] = []
    api_folder = work / f"api-{workers}-{switch_ms:g}-{repeat}"
    api_folder.mkdir()
    env = {"LENS_LOCALIZE_THREADS": "1", "LENS_API_SWITCH_INTERVAL_MS": str(switch_ms)}
    if workers > 1:  # as `lens serve --workers N` runs them: the processes share their metrics through files
        (api_folder / "prometheus").mkdir()
        env["PROMETHEUS_MULTIPROC_DIR"] = str(api_folder / "prometheus")
    server = ApiServer(api_folder, f"sqlite:///{api_folder / 'lens.db'}", env, workers=workers)
    try:
        key = server.create_key("bench")
        auth = {"Authorization": f"Bearer {key}"}
        archive = io.BytesIO()
        with zipfile.ZipFile(archive, "w") as zipped:
            zipped.writestr("bench/transforms.json", "{}")
        scene = httpx.post(f"{server.base_url}/v1/scenes", files={"archive": ("b.zip", archive.getvalue())},
                           headers=auth)
        scene.raise_for_status()
        job = httpx.post(f"{server.base_url}/v1/jobs", headers=auth,
                         json={"kind": "train_regressor", "scene_id": scene.json()["id"], "epochs": 1})
        job.raise_for_status()
        job_id = job.json()["id"]
        LocalStore(api_folder / "storage").put_bytes(regressor_key(job_id, "regressor.onnx"), model.read_bytes())
        path = f"/v1/regressors/{job_id}/localize"
        images = {f"input size {size[1]}x{size[0]}": png, "7-Scenes 640x480": SEVEN_SCENES_FRAME.read_bytes()}
        for (image, data), clients in ((item, c) for item in images.items() for c in CLIENT_COUNTS):
            latencies, errors, seconds = asyncio.run(
                drive(server.base_url, path, key, data, clients, args.requests, args.warmup))
            ordered = sorted(latencies)
            row = Row(repeat=repeat, api_workers=workers, switch_interval_ms=switch_ms, image=image, clients=clients,
                      requests=len(ordered), errors=errors,
                      throughput_rps=round(len(ordered) / seconds, 1),
                      p50_ms=round(percentile(ordered, 50), 2), p90_ms=round(percentile(ordered, 90), 2),
                      p99_ms=round(percentile(ordered, 99), 2), max_ms=round(ordered[-1], 2))
            rows.append(row)
            print(f"{row.repeat:>6} {row.api_workers:>7} {row.switch_interval_ms:>9g} {row.image:<20}{row.clients:>8}"
                  f"{row.requests:>6}{row.errors:>5}"
                  f"{row.throughput_rps:>8.1f}{row.p50_ms:>9.2f}{row.p90_ms:>9.2f}{row.p99_ms:>9.2f}"
                  f"{row.max_ms:>9.2f}", flush=True)
    finally:
        server.stop()
        server.clear_broker()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=400, help="timed requests per client count")
    parser.add_argument("--warmup", type=int, default=5, help="untimed requests per client first")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of every configuration (a fresh server each); the headline is the median")
    parser.add_argument("--switch-ms", type=float, nargs="*", default=[],
                        help="further switch intervals (ms) to time one process at")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="lens-bench-localize-") as workdir:
        work = Path(workdir)
        model, png, size = cpu_preset_model(work)
        load_before = os.getloadavg()[0]
        print(f"{'repeat':>6} {'workers':>7} {'switch ms':>9} {'image':<20}{'clients':>8}{'n':>6}{'err':>5}{'img/s':>8}"
              f"{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}")
        for repeat in range(args.repeats):  # configurations interleaved: a change of load meets each of them
            for workers, switch_ms in configurations(args.switch_ms):
                rows += serve_and_drive(work, model, png, size, workers, switch_ms, repeat, args)
    from lens_core.regress import regress_preset

    def headline(workers: int, switch_ms: float) -> dict[str, object]:
        """The median over the repeats of each row's p99 (and throughput), with every repeat's p99 beside it."""
        mine = [row for row in rows if row.api_workers == workers and row.switch_interval_ms == switch_ms]

        def p99s(image: str, clients: int) -> list[float]:
            return [row.p99_ms for row in mine if row.image.startswith(image) and row.clients == clients]

        at_size_8 = p99s("input", 8)
        throughput = [row.throughput_rps for row in mine if row.image.startswith("input") and row.clients == 8]
        return {"api_workers": workers, "switch_interval_ms": switch_ms,
                "p99_ms_1_client": statistics.median(p99s("input", 1)),
                "p99_ms_8_clients": statistics.median(at_size_8), "p99_ms_8_clients_repeats": at_size_8,
                "p99_ms_1_client_640x480": statistics.median(p99s("7-Scenes", 1)),
                "p99_ms_8_clients_640x480": statistics.median(p99s("7-Scenes", 8)),
                "throughput_rps_8_clients": statistics.median(throughput),
                "goal_met": statistics.median(at_size_8) < GOAL_P99_MS,
                "goal_met_every_repeat": max(at_size_8) < GOAL_P99_MS,
                "ratio_p99_8_over_1": round(statistics.median(at_size_8) / statistics.median(p99s("input", 1)), 2)}

    by_configuration = {f"{workers} process(es), switch {switch_ms:g} ms": headline(workers, switch_ms)
                        for workers, switch_ms in configurations(args.switch_ms)}
    default = headline(1, LENS_SWITCH_MS)
    python_default = headline(1, PYTHON_SWITCH_MS)
    per_core = headline(API_WORKERS[-1], LENS_SWITCH_MS)
    section = {
        "machine": {
            "platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_average_1m_before": round(load_before, 2), "load_average_1m_after": round(os.getloadavg()[0], 2),
            "note": "server and load generator share the machine's cores; the load averages say how busy it was "
                    "with other work",
        },
        "command": " ".join(["python", *sys.argv]),
        "model": {"preset": "cpu", "backbone": regress_preset("cpu").model.backbone, "input_size": list(size),
                  "localize_threads": 1},
        "image": "one PNG per request as the raw body: a toy-world frame at the input size, and a 640x480 "
                 "7-Scenes test frame (seq-02/frame-000000) that the server decodes and resizes",
        "rows": [asdict(row) for row in rows],
        "by_configuration": by_configuration,
        "note": "`lens serve`'s default is one uvicorn process with LENS_API_SWITCH_INTERVAL_MS's default; the same "
                "process at Python's own 5 ms switch interval, and one process per core of this machine "
                "(`lens serve --workers 2`), are reported beside it",
        "p99_ms_1_client": default["p99_ms_1_client"],
        "p99_ms_8_clients": default["p99_ms_8_clients"],
        "p99_ms_8_clients_python_switch_interval": python_default["p99_ms_8_clients"],
        "p99_ms_8_clients_one_process_per_core": per_core["p99_ms_8_clients"],
        "p99_goal_ms": GOAL_P99_MS,
        "goal_met": default["goal_met"],
        "goal_met_every_repeat": default["goal_met_every_repeat"],
        "goal_met_python_switch_interval": python_default["goal_met"],
        "goal_met_one_process_per_core": per_core["goal_met"],
    }
    p99_8 = section["p99_ms_8_clients"]
    document = json.loads(args.out.read_text()) if args.out.is_file() else {}
    document["http"] = section
    # bench/localize_latency.py copies the HTTP headline to the top level; keep those copies current.
    document["http_p99_ms_1_client"] = section["p99_ms_1_client"]
    document["http_p99_ms_8_clients"] = p99_8
    document["http_p99_ms_8_clients_one_process_per_core"] = section["p99_ms_8_clients_one_process_per_core"]
    if isinstance(document.get("goals_met"), dict):
        document["goals_met"]["http_p99_8_clients"] = section["goal_met"]
        document["goals_met"]["http_p99_8_clients_one_process_per_core"] = section["goal_met_one_process_per_core"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")
    for name, figures in by_configuration.items():
        verdict = "met" if figures["goal_met"] else "MISSED"
        print(f"{name}: p99 with 8 clients {figures['p99_ms_8_clients']} ms at the input size, "
              f"{figures['p99_ms_8_clients_640x480']} ms for 640x480 frames (goal < {GOAL_P99_MS} ms at the input "
              f"size: {verdict})")
    print(f"wrote the http section of {args.out}")


if __name__ == "__main__":
    main()
