"""The deployment files name only real things: every LENS_* variable in docker-compose.yml, .env.example,
deploy/ and docs/deploy.md is a field of the settings classes, every command is a real entry point, the images are
multi-stage and run as a non-root user, and the API installs and imports without torch."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    import tomli as tomllib

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compose_launcher import COMPOSE_FILE, application_services, compose_config  # noqa: E402
from deploy_files import (  # noqa: E402
    DOCKERFILES,
    K8S_DIR,
    REPO_ROOT,
    by_kind,
    check_command,
    containers,
    dockerfile_stages,
    exec_form,
    healthcheck_argv,
    image_files,
)

from services.settings import Settings  # noqa: E402
from workers.settings import WorkerSettings  # noqa: E402

LENS_VARIABLE = re.compile(r"\bLENS_[A-Z0-9_]*[A-Z0-9]\b")
API_SETTINGS = {f"LENS_{name.upper()}" for name in Settings.model_fields}
WORKER_SETTINGS = {f"LENS_{name.upper()}" for name in WorkerSettings.model_fields}
DEPLOY_TEXT_FILES = [COMPOSE_FILE, REPO_ROOT / ".env.example", REPO_ROOT / "docs" / "deploy.md",
                     *sorted(K8S_DIR.glob("*.yaml")), *DOCKERFILES.values(), REPO_ROOT / "deploy" / "create_bucket.py"]
API_IMAGE_SERVICES = ("api", "create-bucket", "migrate")


@pytest.fixture(scope="module")
def config() -> dict:
    return compose_config(profiles=("multi-gpu", "monitoring"))


def test_every_lens_variable_in_the_deployment_files_is_a_setting():
    # Settings and WorkerSettings read `LENS_<FIELD>` (env_prefix="LENS_"); a misspelt name would be ignored
    # silently (extra="ignore"), so each one written in these files must be a field.
    found = {}
    for path in DEPLOY_TEXT_FILES:
        for name in LENS_VARIABLE.findall(path.read_text()):
            found.setdefault(name, set()).add(path.relative_to(REPO_ROOT).as_posix())
    unknown = {name: sorted(paths) for name, paths in found.items() if name not in WORKER_SETTINGS}
    assert not unknown, f"not settings: {unknown}"
    assert {"LENS_SECRET_KEY", "LENS_DATABASE_URL", "LENS_BROKER_URL", "LENS_STORAGE_URL",
            "LENS_VISIBILITY_TIMEOUT_S"} <= set(found)


def test_the_api_processes_get_only_api_settings(config):
    for name in API_IMAGE_SERVICES:
        lens = {key for key in config["services"][name]["environment"] if key.startswith("LENS_")}
        assert lens <= API_SETTINGS, (name, lens - API_SETTINGS)
    (api,) = containers(by_kind("Deployment")["lens-api"])
    names = {variable["name"] for variable in api["env"]}
    for source in api["envFrom"]:
        names |= set(by_kind("ConfigMap")[source["configMapRef"]["name"]]["data"])
    assert {name for name in names if name.startswith("LENS_")} <= API_SETTINGS


def test_compose_values_are_accepted_by_the_settings(config, monkeypatch):
    # What compose hands each process validates (production: the secret's length, the storage URL).
    for name in application_services(config):
        settings_class = Settings if name in API_IMAGE_SERVICES else WorkerSettings
        for key in [key for key in os.environ if key.startswith("LENS_")]:
            monkeypatch.delenv(key)
        for key, value in config["services"][name]["environment"].items():
            monkeypatch.setenv(key, value)
        settings = settings_class()
        assert settings.env == "production" and settings.resolved_storage_url == "s3://lens-farm/farm", name


def test_every_compose_command_and_healthcheck_is_a_real_entry_point(config):
    resolved = {}
    for name in application_services(config):
        service = config["services"][name]
        files = image_files(REPO_ROOT / service["build"]["dockerfile"])
        resolved[name] = check_command(service["command"], files, where=name)
        if service.get("healthcheck"):
            check_command(healthcheck_argv(service["healthcheck"]["test"]), files, where=f"{name} healthcheck")
    assert resolved == {
        "api": "uvicorn --factory services.api.main:create_app",
        "create-bucket": "python deploy/create_bucket.py",
        "migrate": "lens admin",
        "gpu-worker-0": "lens worker",
        "gpu-worker-1": "lens worker",
        "cpu-worker": "lens worker",
        "trainer": "lens trainer",
    }


def test_a_wrong_entry_point_is_caught():
    with pytest.raises(AssertionError, match="is not a command"):
        check_command(["lens", "wrker", "--queues", "gpu"], where="typo")
    with pytest.raises(AssertionError, match="not all in"):
        check_command(["lens", "worker", "--queues", "gpu,render"], where="queue")
    with pytest.raises(Exception, match="No such option"):
        check_command(["lens", "worker", "--heartbeat", "/tmp/x"], where="option")
    with pytest.raises(Exception, match="create_ap"):
        check_command(["uvicorn", "--factory", "services.api.main:create_ap"], where="factory")
    with pytest.raises(AssertionError, match="does not copy it"):
        check_command(["python", "deploy/create_bucket.py"], set(), where="not in image")


def test_every_image_is_multi_stage_non_root_and_its_commands_resolve():
    for name, dockerfile in DOCKERFILES.items():
        stages = dockerfile_stages(dockerfile)
        assert len(stages) >= 2, f"{name}: not multi-stage"
        final = stages[-1]
        assert any("--from=build" in text for text in final.all("COPY")), name
        user = final.last("USER")
        assert user is not None and user.split(":")[0] not in ("0", "root"), f"{name}: runs as {user}"
        files = image_files(dockerfile)
        check_command(exec_form(final.last("CMD")), files, where=f"{name} CMD")
        healthcheck = final.last("HEALTHCHECK")
        if healthcheck is not None:
            check_command(exec_form(healthcheck.split(" CMD ", 1)[1]), files, where=f"{name} HEALTHCHECK")
        # The build context is an allowlist (everything excluded, then the sources let back in), so .venv, data
        # and a local .env never reach the builder; whatever a COPY takes from the context is let back in.
        ignore = [line.strip() for line in (dockerfile.parent / f"{dockerfile.name}.dockerignore").read_text()
                  .splitlines() if line.strip() and not line.startswith("#")]
        assert ignore[0] == "*", name
        allowed = {pattern[1:] for pattern in ignore if pattern.startswith("!")}
        for stage in stages:
            for text in stage.all("COPY"):
                parts = shlex.split(text)
                if not any(part.startswith("--from") for part in parts):
                    assert set(parts[:-1]) <= allowed, (name, parts[:-1])


def test_every_image_builds_every_package_the_project_installs():
    # pyproject's packages.find names the top-level packages; an image that does not copy one would install a
    # `lens` that fails on import (for example `lens farm`, which lives in services but imports lens_client).
    patterns = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"][
        "include"]
    packages = {pattern.rstrip("*") for pattern in patterns}
    assert all((REPO_ROOT / package / "__init__.py").is_file() for package in packages), packages
    for name, dockerfile in DOCKERFILES.items():
        build = dockerfile_stages(dockerfile)[0]
        copied = {source for text in build.all("COPY") for source in shlex.split(text)[:-1]}
        assert packages | {"pyproject.toml", "README.md"} <= copied, (name, packages - copied)


def test_the_api_image_installs_without_torch_and_the_worker_images_with_it():
    installs = {name: " ".join(dockerfile_stages(path)[0].all("RUN")) for name, path in DOCKERFILES.items()}
    # Each image installs its lock, then the project without dependencies, then checks the result.
    assert "pip install -r requirements/api.txt" in installs["api"] and "pip install --no-deps . " in installs["api"]
    assert "[worker]" not in installs["api"]
    for name in ("worker", "trainer"):
        assert "pip install -r requirements/worker.txt" in installs[name]
        assert "pip install --no-deps '.[worker]'" in installs[name] and "pip check" in installs[name]


def locked(name: str) -> dict[str, str]:
    """{package: version} of requirements/NAME.txt."""
    pins = {}
    for line in (REPO_ROOT / "requirements" / f"{name}.txt").read_text().splitlines():
        requirement = line.split("#", 1)[0].strip()
        if requirement:
            package, version = requirement.split("==")
            pins[package.lower().replace("_", "-")] = version
    return pins


def test_pyproject_keeps_torch_out_of_the_base_install_and_the_locks_pin_it():
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    base = {re.split(r"[\[=<>!~; ]", requirement)[0] for requirement in project["dependencies"]}
    assert not base & {"torch", "torchvision", "onnx", "onnxscript"}
    assert "onnxruntime" in base  # the API runs exported regressors (POST /v1/regressors/{id}/localize)
    # torch, and the ONNX exporter's packages (lens regress export, the trainer's regressor.onnx).
    worker = {re.split(r"[\[=<>!~; ]", requirement)[0] for requirement in project["optional-dependencies"]["worker"]}
    assert worker == {"torch", "torchvision", "onnx", "onnxscript"}
    assert "lens-farm[worker]" in project["optional-dependencies"]["dev"]  # `.[dev]` still installs everything
    # The locks: the API image's has no torch; the worker's and the development one pin the same torch.
    api, worker_lock, dev = locked("api"), locked("worker"), locked("dev")
    assert not set(api) & {"torch", "torchvision", "onnx", "onnxscript"} and "onnxruntime" in api
    assert worker_lock["torch"] == dev["torch"] == "2.14.1" and worker_lock["torchvision"] == "0.29.1"
    assert all(dev[package] == version for package, version in {**api, **worker_lock}.items())


def test_the_api_and_its_admin_commands_import_with_torch_unavailable():
    # torch blocked (an import raises ImportError), as in the API image that does not install it.
    code = "\n".join([
        "import sys",
        "sys.modules['torch'] = sys.modules['torchvision'] = None",
        "from services.api.main import create_app",
        "from services.cli import main",
        "from click.testing import CliRunner",
        "result = CliRunner().invoke(main, ['admin', '--help'])",
        "assert result.exit_code == 0 and 'create-key' in result.output, result.output",
        "import runpy",
        "sys.argv = ['create_bucket.py', '--help']",
        "runpy.run_path('deploy/create_bucket.py', run_name='__main__')",
    ])
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "Create the farm's S3 bucket" in result.stdout
