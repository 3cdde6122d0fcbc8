"""A real Prometheus server for the monitoring tests: Debian's `/usr/bin/prometheus` (installed by
scripts/ensure_prometheus.sh, which `make test` runs), started by the test on a free loopback port with a generated
config and a temporary storage folder, queried over its HTTP API, stopped by `stop()`."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import httpx
import yaml

PROMETHEUS = "/usr/bin/prometheus"
PROMTOOL = "/usr/bin/promtool"


def prometheus_binary() -> str:
    """The server binary, or a clear error naming the install step."""
    if shutil.which(PROMETHEUS) is None:
        raise RuntimeError(f"{PROMETHEUS} is missing: run `bash scripts/ensure_prometheus.sh` (or `make test`, "
                           "which runs it), i.e. apt-get install prometheus")
    return PROMETHEUS


class PrometheusServer:
    """Prometheus scraping `scrape_configs` every `interval_s` seconds."""

    def __init__(self, workdir: Path, port: int, scrape_configs: list[dict], interval_s: float = 1.0) -> None:
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        self.config = workdir / "prometheus.yml"
        interval = f"{int(interval_s * 1000)}ms"
        self.config.write_text(yaml.safe_dump({
            "global": {"scrape_interval": interval, "evaluation_interval": interval, "scrape_timeout": interval},
            "scrape_configs": scrape_configs,
        }))
        self.log = workdir / "prometheus.log"
        command = [prometheus_binary(), f"--config.file={self.config}", f"--storage.tsdb.path={workdir / 'tsdb'}",
                   f"--web.listen-address=127.0.0.1:{port}", "--storage.tsdb.retention.time=1h"]
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        self.client = httpx.Client(base_url=self.url, timeout=10)
        self._wait_ready(60)

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"prometheus exited with {self.process.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if self.client.get("/-/ready").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"prometheus not ready after {timeout_s} s:\n{self.log.read_text()[-3000:]}")

    def query(self, promql: str) -> list[dict]:
        """The result vector of an instant query (`/api/v1/query`); AssertionError with Prometheus' message when it
        refuses the expression."""
        response = self.client.get("/api/v1/query", params={"query": promql})
        body = response.json()
        assert response.status_code == 200 and body["status"] == "success", f"{promql}: {body}"
        return body["data"]["result"]

    def value(self, promql: str) -> float | None:
        """The single value of an instant query, None when it has no sample."""
        result = self.query(promql)
        assert len(result) <= 1, f"{promql}: expected at most one series, got {result}"
        return float(result[0]["value"][1]) if result else None

    def wait_for(self, promql: str, predicate, timeout_s: float, what: str) -> float:
        """Poll `promql` until `predicate(value)` holds; the value."""
        deadline = time.monotonic() + timeout_s
        value = None
        while time.monotonic() < deadline:
            value = self.value(promql)
            if value is not None and predicate(value):
                return value
            time.sleep(0.25)
        targets = self.client.get("/api/v1/targets").json()["data"]["activeTargets"]
        health = [(t["labels"].get("job"), t["health"], t.get("lastError")) for t in targets]
        raise AssertionError(f"{what}: {promql} = {value} after {timeout_s} s; targets {health}")

    def stop(self) -> None:
        self.client.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
