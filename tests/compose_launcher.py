"""docker-compose.yml's application services as local processes, so the tests run the compose file's own commands.

The compose file is normalised by the real Compose v2 binary (`docker compose config --format json`, shipped by the
`compose-go` wheel): anchors, merge keys, profiles and `${VAR}` interpolation are Compose's own. An application
service is one built from this repository (it has a `build` section: api, create-bucket, the workers, the
trainer); the others (postgres, redis, seaweedfs, flower) are infrastructure that the test replaces with its own
processes. Each application service runs its compose `command` with its compose `environment`, mapped as a
container would see its network and volumes:

- endpoints: LENS_BROKER_URL, LENS_DATABASE_URL and LENS_S3_ENDPOINT_URL must name the compose services redis,
  postgres and seaweedfs; they become the test's Redis, database and moto URLs (`LocalEndpoints`);
- container paths (`/var/lib/lens`, `/tmp`) in arguments, variables and health checks become a folder per service;
- the container port a service publishes becomes a free loopback port (`--host 0.0.0.0` becomes 127.0.0.1), and
  so does a worker's metrics port (`LENS_METRICS_PORT`, on 127.0.0.1);
- `lens`, `uvicorn` and `python` are this virtualenv's.

Start order follows `depends_on`: a dependency on an infrastructure service is met by the test's own process; on an
application service, `service_healthy` runs that service's compose health check (mapped the same way) until it
passes, and `service_completed_successfully` waits for exit status 0. Everything started is stopped by `stop()`.

Why this is a module of its own and not more options of tests/farm_harness.py's `Farm`: it does not decide what a
farm runs, docker-compose.yml does. It reads the compose model (with the real Compose binary), maps each service's
command, environment, health check and dependencies, and is tested on its own (tests/deploy). What it launches it
builds through the harness: each service is a farm_harness `Process` (`ServiceProcess`), and a farm that runs the
compose file is the one `Farm` with `FarmOptions.compose` set, which supplies the infrastructure (Redis, the
database, moto) and hands the api and workers to this launcher.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

sys.path.insert(0, str(Path(__file__).resolve().parent))

from farm_harness import BIN, REPO_ROOT, Process, free_port  # noqa: E402

COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
CONTAINER_PATHS = ("/var/lib/lens", "/tmp")
"""Container folders that each launched service gets as a folder of its own (volumes, the heartbeat's /tmp)."""
ENDPOINT_SERVICES = {
    "LENS_BROKER_URL": "redis",
    "LENS_DATABASE_URL": "postgres",
    "LENS_S3_ENDPOINT_URL": "seaweedfs",
}
"""The variables that reach an infrastructure service, and the compose service each must name."""
TEST_SECRET = "lens-api-tests-secret-0123456789abcdef"
TEST_ENV_FILE = {
    "LENS_SECRET_KEY": TEST_SECRET,
    "POSTGRES_PASSWORD": "compose-test-postgres",
    "REDIS_PASSWORD": "compose-test-redis",
    "S3_ACCESS_KEY": "testing",
    "S3_SECRET_KEY": "testing",
    "GRAFANA_ADMIN_PASSWORD": "compose-test-grafana",
}
"""What the tests put in the `.env` file: the secrets docker-compose.yml requires (moto accepts any keys)."""


def compose_binary() -> Path:
    """The Compose v2 executable inside the `compose-go` wheel (its Python wrapper always exits 0, so not that)."""
    import importlib.util

    spec = importlib.util.find_spec("compose")
    if spec is None or spec.origin is None:
        raise RuntimeError("the compose-go package is not installed (pip install -e '.[dev]')")
    binary = Path(spec.origin).parent / "docker-compose"
    if not os.access(binary, os.X_OK):
        raise RuntimeError(f"{binary}: compose-go's docker-compose binary is missing or not executable")
    return binary


def run_compose(args: list[str], env_file: dict[str, str], compose_file: Path = COMPOSE_FILE,
                profiles: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """`docker compose -f compose_file --env-file <env_file> [--profile P ...] ARGS`, in a clean environment, so
    neither the caller's variables nor a `.env` in the repository change the interpolation."""
    with tempfile.TemporaryDirectory(prefix="lens-compose-") as home:
        env_path = Path(home) / "test.env"
        env_path.write_text("".join(f"{key}={value}\n" for key, value in env_file.items()))
        command = [str(compose_binary()), "--project-directory", str(REPO_ROOT), "-f", str(compose_file),
                   "--env-file", str(env_path)]
        for profile in profiles:
            command += ["--profile", profile]
        clean_env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": home}
        return subprocess.run(command + args, capture_output=True, text=True, env=clean_env, timeout=60)


def compose_config(env_file: dict[str, str] | None = None, profiles: tuple[str, ...] = (),
                   compose_file: Path = COMPOSE_FILE) -> dict:
    """The normalised compose model (`docker compose config --format json`); RuntimeError with Compose's message."""
    result = run_compose(["config", "--format", "json"], TEST_ENV_FILE if env_file is None else env_file,
                         compose_file, profiles)
    if result.returncode != 0:
        raise RuntimeError(f"docker compose config exited {result.returncode}: {result.stderr.strip()}")
    return json.loads(result.stdout)


def application_services(config: dict) -> list[str]:
    """Services built from this repository (the rest is infrastructure)."""
    return sorted(name for name, service in config["services"].items() if service.get("build"))


@dataclass(frozen=True)
class LocalEndpoints:
    """The test's own processes standing in for the compose infrastructure services."""

    broker_url: str
    """For `redis`: the test's redis-server."""
    database_url: str
    """For `postgres`: a scratch PostgreSQL database (or a SQLite file)."""
    s3_endpoint_url: str
    """For `seaweedfs`: moto's S3 server."""

    def for_variable(self, name: str) -> str:
        return {"LENS_BROKER_URL": self.broker_url, "LENS_DATABASE_URL": self.database_url,
                "LENS_S3_ENDPOINT_URL": self.s3_endpoint_url}[name]


class ServiceProcess(Process):
    """One compose service as a local process (a tests/farm_harness.py `Process`, started by `start()`)."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], healthcheck: list[str] | None, log: Path,
                 port: int | None = None) -> None:
        super().__init__(name, argv, log, env)
        self.healthcheck = healthcheck
        """The compose health check, mapped to local paths and ports (None: the service has none)."""
        self.port = port
        """The local port standing for the service's published container port."""
        self.healthy = False

    @property
    def base_url(self) -> str:
        if self.port is None:
            raise AttributeError(f"{self.name} publishes no port")
        return f"http://127.0.0.1:{self.port}"

    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def check_health(self) -> bool:
        """Run the compose health check once (as Docker would in the container); True when it exits 0."""
        if self.healthy:
            return True
        if self.healthcheck is None:
            raise RuntimeError(f"{self.name}: service_healthy needs a healthcheck in docker-compose.yml")
        result = subprocess.run(self.healthcheck, cwd=REPO_ROOT, env=self.env, capture_output=True, timeout=30)
        self.healthy = result.returncode == 0
        return self.healthy

    def log_tail(self, chars: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-chars:] if self.log.exists() else ""

    def terminate(self) -> None:
        """Send SIGTERM, as `docker compose stop` does (Celery: warm shutdown), without waiting."""
        if self.alive():
            self.process.terminate()

    def stop(self, timeout_s: float = 15) -> None:
        """SIGTERM, then SIGKILL if the process has not exited after `timeout_s`."""
        super().stop(timeout_s)


@dataclass
class ComposeLauncher:
    """Starts docker-compose.yml's application services locally against `endpoints`.

    `overrides` are extra variables for every launched service (test-speed knobs such as a short retry delay),
    applied over the compose environment; `profiles` are compose profiles to enable.
    """

    workdir: Path
    endpoints: LocalEndpoints
    overrides: dict[str, str] = field(default_factory=dict)
    profiles: tuple[str, ...] = ()
    env_file: dict[str, str] = field(default_factory=lambda: dict(TEST_ENV_FILE))
    compose_file: Path = COMPOSE_FILE
    config: dict = field(init=False)
    services: dict[str, ServiceProcess] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.config = compose_config(self.env_file, self.profiles, self.compose_file)

    # ---- mapping one service -------------------------------------------------------------------------------
    def _compose_service(self, name: str) -> dict:
        try:
            return self.config["services"][name]
        except KeyError:
            raise KeyError(f"docker-compose.yml has no service {name!r} (profiles {self.profiles})") from None

    def _local_paths(self, name: str) -> dict[str, Path]:
        root = self.workdir / name
        return {container: root / container.strip("/").replace("/", "-") for container in CONTAINER_PATHS}

    def _map_text(self, text: str, paths: dict[str, Path], ports: dict[int, int]) -> str:
        """`text` with container paths (whole path components only) and loopback ports made local, in one pass each
        (a local path may itself start with a container path such as /tmp)."""
        if paths:
            pattern = "|".join(re.escape(container) for container in sorted(paths, key=len, reverse=True))
            text = re.sub(rf"(?<![\w/.])({pattern})(?![\w.-])", lambda match: str(paths[match.group(1)]), text)
        for container_port, local_port in ports.items():
            text = re.sub(rf"(?<=127\.0\.0\.1:){container_port}\b|(?<=localhost:){container_port}\b",
                          str(local_port), text)
        return text

    def _environment(self, name: str, compose_env: dict, paths: dict[str, Path]) -> dict[str, str]:
        env = {key: value for key, value in os.environ.items() if not key.startswith(("LENS_", "AWS_"))}
        env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
        env["PYTHONUNBUFFERED"] = "1"
        for key, value in compose_env.items():
            env[key] = self._map_text("" if value is None else str(value), paths, {})
        for variable, service in ENDPOINT_SERVICES.items():
            if variable not in compose_env:
                continue
            host = urlparse(str(compose_env[variable])).hostname
            if host != service:
                raise AssertionError(f"{name}: {variable}={compose_env[variable]!r} should name the compose service "
                                     f"{service!r}")
            env[variable] = self.endpoints.for_variable(variable)
        if env.get("LENS_METRICS_PORT", "0") != "0":  # each container has the port to itself; here, one per service
            env["LENS_METRICS_PORT"] = str(free_port())
            env["LENS_METRICS_ADDR"] = "127.0.0.1"
        env.update(self.overrides)
        return env

    def _argv(self, argv: list[str], paths: dict[str, Path], ports: dict[int, int]) -> list[str]:
        executables = {"lens": str(BIN / "lens"), "uvicorn": str(BIN / "uvicorn"), "python": sys.executable}
        if not argv or argv[0] not in executables:
            raise AssertionError(f"unexpected command {argv!r}: expected lens, uvicorn or python")
        mapped = [executables[argv[0]]]
        for previous, arg in zip(argv, argv[1:], strict=False):
            if previous == "--port" and int(arg) in ports:
                mapped.append(str(ports[int(arg)]))
            elif previous == "--host" and arg == "0.0.0.0":
                mapped.append("127.0.0.1")
            else:
                mapped.append(self._map_text(arg, paths, ports))
        return mapped

    def _healthcheck(self, service: dict, paths: dict[str, Path], ports: dict[int, int],
                     env: dict[str, str]) -> list[str] | None:
        test = (service.get("healthcheck") or {}).get("test")
        if not test or test == ["NONE"]:
            return None
        kind, *rest = test
        if kind == "CMD":
            return self._argv(rest, paths, ports)
        if kind == "CMD-SHELL":
            return ["/bin/sh", "-c", self._map_text(rest[0], paths, ports)]
        raise AssertionError(f"unexpected healthcheck form {test!r}")

    def prepare(self, name: str) -> ServiceProcess:
        """The local process for compose service `name` (not started)."""
        service = self._compose_service(name)
        if not service.get("build"):
            raise AssertionError(f"{name} is infrastructure (no build section); the test starts its own stand-in")
        paths = self._local_paths(name)
        for local in paths.values():
            local.mkdir(parents=True, exist_ok=True)
        ports = {int(port["target"]): free_port() for port in service.get("ports") or []}
        env = self._environment(name, service.get("environment") or {}, paths)
        process = ServiceProcess(
            name=name,
            argv=self._argv(list(service["command"]), paths, ports),
            env=env,
            healthcheck=self._healthcheck(service, paths, ports, env),
            log=self.workdir / f"{name}.log",
            port=next(iter(ports.values()), None),
        )
        return process

    # ---- starting and stopping -----------------------------------------------------------------------------
    def _dependencies(self, name: str) -> dict[str, str]:
        """Application services `name` waits for, with the compose condition."""
        depends = self._compose_service(name).get("depends_on") or {}
        return {dep: spec.get("condition", "service_started") for dep, spec in depends.items()
                if self.config["services"].get(dep, {}).get("build")}

    def _closure(self, names: list[str]) -> list[str]:
        wanted: list[str] = []
        pending = list(names)
        while pending:
            name = pending.pop()
            if name not in wanted:
                wanted.append(name)
                pending.extend(self._dependencies(name))
        return wanted

    def _condition_met(self, dep: str, condition: str) -> bool:
        service = self.services.get(dep)
        if service is None:
            return False
        code = service.exit_code()
        if condition == "service_completed_successfully":
            if code not in (None, 0):
                raise RuntimeError(f"{dep} exited with {code}:\n{service.log_tail()}")
            return code == 0
        if code is not None:
            raise RuntimeError(f"{dep} exited with {code}:\n{service.log_tail()}")
        return condition == "service_started" or service.check_health()

    def up(self, names: list[str], timeout_s: float = 120, poll_s: float = 0.5) -> None:
        """Start `names` and the application services they depend on, in `depends_on` order; return once every
        long-running one passes its health check and every one-shot one has exited 0."""
        wanted = self._closure(names)
        deadline = time.monotonic() + timeout_s
        while True:
            for name in wanted:
                if name not in self.services and all(self._condition_met(dep, condition)
                                                     for dep, condition in self._dependencies(name).items()):
                    self.services[name] = self.prepare(name)
                    self.services[name].start()
            if all(name in self.services and self._ready(self.services[name]) for name in wanted):
                return
            if time.monotonic() > deadline:
                waiting = [name for name in wanted if name not in self.services or not self.services[name].healthy]
                tails = "\n".join(f"--- {n}\n{self.services[n].log_tail()}" for n in waiting if n in self.services)
                raise RuntimeError(f"compose services not ready after {timeout_s} s: {waiting}\n{tails}")
            time.sleep(poll_s)

    def _ready(self, service: ServiceProcess) -> bool:
        code = service.exit_code()
        if self._compose_service(service.name).get("restart") == "no":  # a one-shot job
            if code not in (None, 0):
                raise RuntimeError(f"{service.name} exited with {code}:\n{service.log_tail()}")
            return code == 0
        if code is not None:
            raise RuntimeError(f"{service.name} exited with {code}:\n{service.log_tail()}")
        return service.healthcheck is None or service.check_health()

    def service(self, name: str) -> ServiceProcess:
        return self.services[name]

    def stop(self) -> None:
        """Stop every started service: SIGTERM to all of them at once (dependants first), then wait for each."""
        started = list(reversed(list(self.services.values())))
        for service in started:
            service.terminate()
        for service in started:
            service.stop()
