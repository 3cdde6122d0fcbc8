"""Readers for the deployment files (Kubernetes manifests, Dockerfiles) and a resolver that checks a container
command names a real entry point of this repository: a `lens` subcommand (its options parsed by click), a
`uvicorn --factory` target that imports, a `python -m` module, `python -c` code that compiles, or a script that
the image copies."""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests"))

K8S_DIR = REPO_ROOT / "deploy" / "k8s"
DOCKERFILES = {name: REPO_ROOT / "deploy" / f"{name}.Dockerfile" for name in ("api", "worker", "trainer")}
YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
"""libyaml's safe loader when PyYAML has it (ten times faster), else the pure-Python one."""
HEARTBEAT_PATH = "/tmp/lens-worker.alive"
"""Where every worker container writes its heartbeat (docker-compose.yml, deploy/k8s, the Dockerfiles)."""


# ---- Kubernetes ------------------------------------------------------------------------------------------------
def k8s_resources() -> list[tuple[Path, dict]]:
    """Every resource in deploy/k8s/*.yaml, with its file (the kustomization itself excluded)."""
    resources = []
    for path in sorted(K8S_DIR.glob("*.yaml")):
        for document in yaml.load_all(path.read_text(), Loader=YAML_LOADER):
            if document and document.get("kind") != "Kustomization":
                resources.append((path, document))
    return resources


def by_kind(kind: str) -> dict[str, dict]:
    """Resources of `kind`, by name."""
    return {res["metadata"]["name"]: res for _, res in k8s_resources() if res["kind"] == kind}


def containers(deployment: dict) -> list[dict]:
    return deployment["spec"]["template"]["spec"]["containers"]


# ---- Dockerfiles -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One `FROM` stage of a Dockerfile: its instructions as (keyword, argument text), continuation lines joined."""

    base: str
    name: str | None
    instructions: list[tuple[str, str]]

    def last(self, keyword: str) -> str | None:
        values = [text for key, text in self.instructions if key == keyword]
        return values[-1] if values else None

    def all(self, keyword: str) -> list[str]:
        return [text for key, text in self.instructions if key == keyword]


def dockerfile_stages(path: Path) -> list[Stage]:
    text = re.sub(r"\\\n", " ", path.read_text())
    stages: list[Stage] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        keyword, _, rest = line.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            parts = rest.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(parts[0], name, []))
        elif stages:
            stages[-1].instructions.append((keyword, rest.strip()))
    return stages


def exec_form(text: str) -> list[str]:
    """A CMD / HEALTHCHECK CMD argument in exec (JSON) form."""
    argv = json.loads(text)
    assert isinstance(argv, list) and all(isinstance(arg, str) for arg in argv), text
    return argv


# ---- entry points ----------------------------------------------------------------------------------------------
def check_command(argv: list[str], image_files: set[str] = frozenset(), where: str = "") -> str:
    """Raise AssertionError unless `argv` resolves to a real entry point; a short description of what it runs.

    `image_files` are the paths (relative to the image's WORKDIR) that the image copies, for `python SCRIPT`."""
    assert argv, f"{where}: empty command"
    program, *args = argv
    if program == "lens":
        return _check_lens(args, where)
    if program == "uvicorn":
        return _check_uvicorn(args, where)
    if program == "python":
        return _check_python(args, image_files, where)
    raise AssertionError(f"{where}: {argv!r} runs {program!r}, not lens, uvicorn or python")


def _check_lens(args: list[str], where: str) -> str:
    import click

    from services.cli import main

    context = click.Context(main)
    assert args, f"{where}: bare `lens`"
    command = main.get_command(context, args[0])
    assert command is not None, f"{where}: `lens {args[0]}` is not a command (have {main.list_commands(context)})"
    parsed = command.make_context(f"lens {args[0]}", list(args[1:]))  # raises click.UsageError on a bad option
    if "queues" in parsed.params:
        from workers.cli import QUEUE_NAMES

        queues = parsed.params["queues"].split(",")
        assert set(queues) <= set(QUEUE_NAMES), f"{where}: queues {queues} not all in {QUEUE_NAMES}"
    return f"lens {args[0]}"


def _check_uvicorn(args: list[str], where: str) -> str:
    from uvicorn.importer import import_from_string
    from uvicorn.main import main as uvicorn_main

    parsed = uvicorn_main.make_context("uvicorn", list(args))  # raises click.UsageError on a bad option
    assert parsed.params["factory"], f"{where}: uvicorn must be given --factory (the API is an app factory)"
    factory = import_from_string(parsed.params["app"])
    assert callable(factory), f"{where}: {parsed.params['app']} is not callable"
    return f"uvicorn --factory {parsed.params['app']}"


def _check_python(args: list[str], image_files: set[str], where: str) -> str:
    assert args, f"{where}: bare `python`"
    if args[0] == "-m":
        module = importlib.import_module(args[1])
        assert callable(getattr(module, "main", None)), f"{where}: python -m {args[1]} has no main()"
        return f"python -m {args[1]}"
    if args[0] == "-c":
        compile(args[1], f"<{where}>", "exec")
        return "python -c"
    script = args[0]
    assert (REPO_ROOT / script).is_file(), f"{where}: python {script}: no such file in the repository"
    assert script in image_files, f"{where}: python {script}: the image does not copy it to its WORKDIR"
    spec = importlib.util.spec_from_file_location("deploy_script", REPO_ROOT / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert callable(getattr(module, "main", None)), f"{where}: {script} has no main()"
    return f"python {script}"


def image_files(dockerfile: Path) -> set[str]:
    """Files the final stage copies from the build context, relative to its WORKDIR."""
    final = dockerfile_stages(dockerfile)[-1]
    workdir = (final.last("WORKDIR") or "/").rstrip("/") + "/"
    copied = set()
    for text in final.all("COPY"):
        parts = shlex.split(text)
        if any(part.startswith("--from") for part in parts):
            continue
        *_, destination = parts
        if destination.startswith(workdir):
            copied.add(destination[len(workdir):])
    return copied


def healthcheck_argv(test: list[str]) -> list[str]:
    """The command of a compose healthcheck `test` in CMD form."""
    assert test[0] == "CMD", f"health check {test!r}: use the exec (CMD) form"
    return test[1:]
