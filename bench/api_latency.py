"""Latency of POST /v1/jobs with 50 concurrent clients, against a real uvicorn process.

For each job store (SQLite file, or a scratch PostgreSQL database) and each number of uvicorn worker processes
(`--server-workers`, repeatable) it starts the API (Redis db 13 under a unique key prefix), uploads one scene,
opens C clients (one keep-alive connection each), warms them up, then times `nerf_train` submissions in two modes:

- closed: every client sends its next request as soon as the last one is answered (the server saturates, so
  latency is queueing: by Little's law about C / throughput);
- paced: requests arrive at random (Poisson) at a fixed total rate below saturation; latency is counted from
  the scheduled send time, so a client held up by a slow answer still pays for it.

The clients are `raw` by default: a minimal HTTP/1.1 client on asyncio streams that sends prebuilt request bytes
and reads the status line, headers and Content-Length body (about a tenth of httpx's CPU per request; on a 2-core
machine the load generator's CPU is taken from the server it measures). `--client httpx` uses httpx.AsyncClient.

Prints a table and writes bench/results/api_latency.json (machine, command, rows; headline p50_ms and p99_ms
from the closed-loop SQLite row with the lowest p99, the default deployment).

    .venv/bin/python bench/api_latency.py --requests 1000 --paced-rate 100 --server-workers 1 --server-workers 2
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import io
import json
import os
import platform
import random
import sys
import tempfile
import time
import zipfile
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests" / "api"))

from farm_servers import ApiServer, ScratchPostgres  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results" / "api_latency.json"
GOAL_P99_MS = 50.0


@dataclass
class Row:
    backend: str
    mode: str
    server_workers: int
    client: str
    clients: int
    offered_rps: float | None
    requests: int
    errors: int
    throughput_rps: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile: the smallest value with at least q% of the values at or below it."""
    rank = max(1, -(-len(sorted_values) * q // 100))  # ceil(n q / 100)
    return sorted_values[int(rank) - 1]


def scene_archive() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("bench/transforms.json", "{}")
    return buffer.getvalue()


class RawClient:
    """One keep-alive HTTP/1.1 connection that POSTs one prebuilt request and reads the answer's status and body."""

    def __init__(self, base_url: str, path: str, key: str, body: dict) -> None:
        url = httpx.URL(base_url)
        self.host, self.port = url.host, url.port
        payload = json.dumps(body).encode()
        self.request = (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAuthorization: Bearer {key}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(payload)}\r\n\r\n"
        ).encode() + payload
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> RawClient:
        await self._connect()
        return self

    async def __aexit__(self, *exc_info) -> None:
        if self.writer is not None:
            self.writer.close()

    async def _connect(self) -> None:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)

    async def post(self) -> tuple[int, bytes]:
        """(status, body) of one request; reconnects when the server closed the connection."""
        self.writer.write(self.request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length, close = 0, False
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"connection" and value.strip().lower() == b"close":
                close = True
        body = await self.reader.readexactly(length)
        if close:
            self.writer.close()
            await self._connect()
        return status, body


class HttpxClient:
    """The same requests through httpx.AsyncClient (one connection)."""

    def __init__(self, base_url: str, path: str, key: str, body: dict) -> None:
        self.http = httpx.AsyncClient(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=60)
        self.path, self.body = path, body

    async def __aenter__(self) -> HttpxClient:
        return self

    async def __aexit__(self, *exc_info) -> None:
        await self.http.aclose()

    async def post(self) -> tuple[int, bytes]:
        response = await self.http.post(self.path, json=self.body)
        return response.status_code, response.content


CLIENTS = {"raw": RawClient, "httpx": HttpxClient}


async def start_line(open_client: Callable[[], Any], shares: Sequence[Any], warmup: int,
                     timed: Callable[[Any, Any, float], Awaitable[None]]) -> float:
    """One client per share: each opens its HTTP client (`open_client()`), sends `warmup` untimed requests and waits
    for the others; then all start together and run `timed(http, share, start)`. The seconds from that start to the
    last client's end."""
    warmed = 0
    start = 0.0
    all_warm, go = asyncio.Event(), asyncio.Event()  # every client warmed up; then they start together

    async def client(share: Any) -> None:
        nonlocal warmed
        async with open_client() as http:
            for _ in range(warmup):
                await http.post()
            warmed += 1
            if warmed == len(shares):
                all_warm.set()
            await go.wait()
            await timed(http, share, start)

    tasks = [asyncio.create_task(client(share)) for share in shares]
    await all_warm.wait()
    start = time.perf_counter()
    go.set()
    await asyncio.gather(*tasks)
    return time.perf_counter() - start


async def drive(
    base_url: str, key: str, body: dict, args: argparse.Namespace, rate: float | None
) -> tuple[list[float], int, float]:
    """(latencies in ms, error count, timed seconds) of `args.requests` submissions spread over `args.clients`."""
    clients, requests = args.clients, args.requests
    latencies: list[float] = []
    errors = 0
    # Paced: one Poisson arrival process at `rate` for the whole run, dealt to the clients in turn.
    rng = random.Random(0)
    arrivals, t = [], 0.0
    for _ in range(requests):
        t += rng.expovariate(rate) if rate is not None else 0.0
        arrivals.append(t)
    shares = [arrivals[i::clients] for i in range(clients)]

    async def timed(http, offsets: list[float], start: float) -> None:
        nonlocal errors
        for offset in offsets:
            if rate is not None:
                await asyncio.sleep(max(0.0, start + offset - time.perf_counter()))
            sent = start + offset if rate is not None else time.perf_counter()
            status, _ = await http.post()
            latencies.append((time.perf_counter() - sent) * 1000)
            errors += status != 202

    elapsed = await start_line(lambda: CLIENTS[args.client](base_url, "/v1/jobs", key, body), shares, args.warmup,
                               timed)
    return latencies, errors, elapsed


def measure(backend: str, server_workers: int, args: argparse.Namespace, workdir: Path) -> list[Row]:
    database = ScratchPostgres() if backend == "postgresql" else None
    folder = workdir / f"{backend}-{server_workers}"
    folder.mkdir()
    url = database.url if database else f"sqlite:///{folder / 'lens.db'}"
    env = {"LENS_MAX_UPLOAD_BYTES": str(1024**2), "LENS_MAX_POSES": "100000"}
    server = ApiServer(folder, url, env, workers=server_workers)
    rows = []
    try:
        key = server.create_key("bench")
        scene = httpx.post(
            f"{server.base_url}/v1/scenes",
            files={"archive": ("bench.zip", scene_archive())},
            headers={"Authorization": f"Bearer {key}"},
        )
        scene.raise_for_status()
        body = {"kind": "nerf_train", "scene_id": scene.json()["id"], "preset": "small"}
        for mode, rate in (("closed", None), ("paced", args.paced_rate)):
            latencies, errors, seconds = asyncio.run(drive(server.base_url, key, body, args, rate))
            ordered = sorted(latencies)
            rows.append(
                Row(
                    backend=backend,
                    mode=mode,
                    server_workers=server_workers,
                    client=args.client,
                    clients=args.clients,
                    offered_rps=rate,
                    requests=len(ordered),
                    errors=errors,
                    throughput_rps=round(len(ordered) / seconds, 1),
                    p50_ms=round(percentile(ordered, 50), 2),
                    p90_ms=round(percentile(ordered, 90), 2),
                    p99_ms=round(percentile(ordered, 99), 2),
                    max_ms=round(ordered[-1], 2),
                )
            )
    finally:
        server.stop()
        server.clear_broker()
        if database:
            database.drop()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=["sqlite", "postgresql"], action="append", help="default: both")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--requests", type=int, default=1000, help="timed requests per mode")
    parser.add_argument("--warmup", type=int, default=2, help="untimed requests per client first")
    parser.add_argument("--paced-rate", type=float, default=100.0, help="total offered rate of the paced mode")
    parser.add_argument(
        "--server-workers", type=int, action="append", help="uvicorn worker processes (repeatable; default: 1)"
    )
    parser.add_argument("--client", choices=sorted(CLIENTS), default="raw", help="load generator's HTTP client")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    rows: list[Row] = []
    print(
        f"{'backend':<11}{'mode':<8}{'workers':>8}{'offered':>9}{'n':>6}{'err':>5}{'req/s':>8}{'p50 ms':>9}"
        f"{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}"
    )
    with tempfile.TemporaryDirectory(prefix="lens-bench-") as workdir:
        for backend in args.backend or ["sqlite", "postgresql"]:
            for server_workers in args.server_workers or [1]:
                for row in measure(backend, server_workers, args, Path(workdir)):
                    rows.append(row)
                    offered = f"{row.offered_rps:.0f}/s" if row.offered_rps else "-"
                    print(
                        f"{row.backend:<11}{row.mode:<8}{row.server_workers:>8}{offered:>9}{row.requests:>6}"
                        f"{row.errors:>5}{row.throughput_rps:>8.1f}{row.p50_ms:>9.2f}{row.p90_ms:>9.2f}"
                        f"{row.p99_ms:>9.2f}{row.max_ms:>9.2f}",
                        flush=True,
                    )
    closed = [r for r in rows if r.mode == "closed"]
    headline = min((r for r in closed if r.backend == "sqlite"), key=lambda r: r.p99_ms, default=closed[0])
    paced = next(
        (
            r
            for r in rows
            if r.backend == headline.backend and r.server_workers == headline.server_workers and r.mode == "paced"
        ),
        None,
    )
    result = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average_1m_before": round(load_before, 2),
            "load_average_1m_after": round(os.getloadavg()[0], 2),
            "note": "server, load generator, Redis and PostgreSQL share the machine's cores; the load averages "
            "say how busy it was with other work",
            "uvicorn_http": "httptools" if importlib.util.find_spec("httptools") else "h11",
            "uvicorn_loop": "uvloop" if importlib.util.find_spec("uvloop") else "asyncio",
        },
        "command": " ".join(["python", *sys.argv]),
        "rows": [asdict(row) for row in rows],
        "p50_ms": headline.p50_ms,
        "p99_ms": headline.p99_ms,
        "p99_ms_paced": paced.p99_ms if paced else None,
        "paced_rate_rps": args.paced_rate,
        "p99_goal_ms": GOAL_P99_MS,
        "headline": f"{headline.backend}, {headline.mode} loop, {headline.clients} clients, "
        f"{headline.server_workers} server worker(s), {headline.client} client",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
