"""`lens farm submit`: scenes (an archive, a folder or a store URI) and every kind of job, from a body file or
from flags. The API checks every field; its 422 names the field at fault."""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path
from typing import Any

import click

from lens_client import LensClient, ValidationStatus, WaitTimeout
from lens_client.cli.common import (
    EXIT_FAILED,
    EXIT_TIMEOUT,
    api_options,
    echo_json,
    farm_client,
    show_progress,
)
from lens_client.cli.follow import scene_text, wait_and_report, wait_options

BACKBONES = ("efficientnet_b0", "efficientnet_b3", "mobilenet_v3_small")
NERF_PRESETS = ("paper", "fast")
"""NeRF-W presets, lens_core's names (the API still accepts the earlier `vanilla` and `small`)."""
APPEARANCE_MODES = ("interpolate", "fixed", "mean")
LENS_PRESETS = ("outdoor", "indoor")


@click.group()
def submit() -> None:
    """Upload a scene, or submit a job (from a JSON/YAML body file, or from flags per kind).

    \b
    lens farm submit scene kitchen.zip --wait          # or a folder, or s3://bucket/key.zip
    lens farm submit job body.yaml --wait               # any job body (see /docs for the schema)
    lens farm submit nerf-train --scene SCENE --preset fast --steps 2000
    lens farm submit poses --checkpoint NERF_JOB --preset outdoor --ratio 5
    lens farm submit render --checkpoint NERF_JOB --poses-job POSES_JOB --width 320 --height 240
    lens farm submit train-regressor --scene SCENE --synthetic RENDER_JOB --epochs 30
    lens farm submit pipeline --scene SCENE --lens-preset outdoor --ratio 5 --width 320 --height 240 --epochs 30

    Job commands print the job id (or its JSON with --json); --wait then follows it with progress bars.
    """


# ---- bodies ------------------------------------------------------------------------------------------------------


def parse_value(text: str) -> Any:
    """A flag value as JSON when it parses (numbers, true/false, null, lists, objects), else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def assignments(pairs: tuple[str, ...], option: str) -> list[tuple[list[str], Any]]:
    """`a.b=1` pairs -> ([path], value)."""
    parsed = []
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise click.BadParameter(f"expected NAME=VALUE, got {pair!r}", param_hint=option)
        parsed.append(([part for part in name.strip().split(".")], parse_value(value)))
    return parsed


def apply_sets(body: dict[str, Any], pairs: tuple[str, ...]) -> dict[str, Any]:
    """Set dotted fields of the body (`render.resolution.width=64`), making objects along the way."""
    body = copy.deepcopy(body)
    for path, value in assignments(pairs, "--set"):
        target = body
        for part in path[:-1]:
            if not isinstance(target.get(part), dict):
                target[part] = {}
            target = target[part]
        target[path[-1]] = value
    return body


def read_body(source: str) -> dict[str, Any]:
    """A job body from a .json/.yaml/.yml file, or from stdin for `-` (JSON or YAML)."""
    import yaml

    text = sys.stdin.read() if source == "-" else _read_text(Path(source))
    try:
        body = json.loads(text) if source.endswith(".json") else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise click.BadParameter(f"{source}: not valid JSON or YAML: {exc}", param_hint="BODY") from None
    if not isinstance(body, dict):
        raise click.BadParameter(f"{source}: a job body is an object with a `kind`", param_hint="BODY")
    return body


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise click.BadParameter(f"{path}: {exc.strerror or exc}", param_hint="BODY") from None


def job_ref(value: str) -> dict[str, str]:
    """A checkpoint or dataset reference: a store URI (`s3://`, `file://`) or a farm job id."""
    return {"uri": value} if "://" in value else {"job_id": value}


def pose_selection(preset: str | None, params: tuple[str, ...], n: int | None, ratio: float | None,
                   seed: int) -> dict[str, Any]:
    """The `poses` part of a body: a preset or explicit parameters, and a count or a ratio."""
    selection: dict[str, Any] = {"seed": seed}
    if preset is not None:
        selection["preset"] = preset
    if params:
        selection["parameters"] = {path[-1]: value for path, value in assignments(params, "--param")}
    if n is not None:
        selection["n"] = n
    if ratio is not None:
        selection["ratio"] = ratio
    return selection


def read_poses(path: Path) -> list[Any]:
    """Explicit poses from JSON: a list of poses (4x4 matrices, or {position, quaternion}), an object with
    `poses`, or a LENS pose query (`frames[].c2w`, as `lens poses` writes)."""
    try:
        data = json.loads(_read_text(path))
    except ValueError as exc:
        raise click.BadParameter(f"{path}: not JSON: {exc}", param_hint="--poses-file") from None
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        return [frame.get("c2w") if isinstance(frame, dict) else frame for frame in data["frames"]]
    if isinstance(data, dict) and isinstance(data.get("poses"), list):
        return data["poses"]
    if isinstance(data, list):
        return data
    raise click.BadParameter(f"{path}: expected a list of poses, {{'poses': [...]}} or a pose query",
                             param_hint="--poses-file")


# ---- submitting --------------------------------------------------------------------------------------------------


def job_options(function):
    """Options every job command has: priority, overrides, idempotency, dry run, waiting, API options."""
    options = [
        click.option("--priority", type=click.IntRange(0, 9), default=None, help="0 (lowest) to 9 [default: 5]."),
        click.option("--set", "sets", multiple=True, metavar="FIELD=VALUE",
                     help="Set any body field, dotted (e.g. render.chunk_size=16); values parse as JSON."),
        click.option("--idempotency-key", default=None,
                     help="Resubmitting with the same key returns the same job [default: a fresh one]."),
        click.option("--dry-run", is_flag=True, help="Print the body that would be sent, and stop."),
        click.option("--wait", "wait_for", is_flag=True, help="Wait for the job to finish (see `lens farm wait`)."),
        wait_options,
        api_options,
    ]
    for option in reversed(options):
        function = option(function)
    return function


def send_job(body: dict[str, Any], options: dict[str, Any]) -> None:
    """Apply --priority and --set, then print (dry run) or submit the body, and optionally wait."""
    if options["priority"] is not None:
        body["priority"] = options["priority"]
    body = apply_sets(body, options["sets"])
    if options["dry_run"]:
        click.echo(json.dumps(body, indent=2))
        return
    with farm_client(options["url"], options["api_key"]) as client:
        job = client.create_job(body, options["idempotency_key"])
        if options["as_json"] and not options["wait_for"]:
            echo_json(job)
        elif not options["as_json"]:
            click.echo(job.id)
        click.echo(f"submitted {job.kind.value} job {job.id} ({job.state.value})", err=True)
        if options["wait_for"]:
            wait_and_report(client, job.id, options["timeout"], options["poll"], show_progress(options["progress"]),
                            options["as_json"])


@submit.command("job")
@click.argument("body_file", metavar="BODY")
@job_options
def submit_job(body_file: str, **options: Any) -> None:
    """Submit the job body in BODY, a JSON or YAML file (`-`: stdin), e.g.

    \b
    kind: nerf_train
    scene_id: 3f0c...
    preset: fast
    steps: 2000
    """
    send_job(read_body(body_file), options)


@submit.command("nerf-train")
@click.option("--scene", "scene_id", required=True, help="The scene to train on.")
@click.option("--preset", type=click.Choice(NERF_PRESETS), default=None,
              help="paper: nerf_pl's NeRF-W (8x256, 64+64 samples per ray); fast: a hash grid with a one-layer "
                   "64-wide trunk, marched through an occupancy grid [default: paper].")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Training steps [default: the preset's].")
@job_options
def submit_nerf_train(scene_id: str, preset: str | None, steps: int | None, **options: Any) -> None:
    """Train a NeRF-W on a scene; its checkpoint feeds `poses` and `render` jobs."""
    body: dict[str, Any] = {"kind": "nerf_train", "scene_id": scene_id}
    body.update({k: v for k, v in (("preset", preset), ("steps", steps)) if v is not None})
    send_job(body, options)


def lens_options(function):
    options = [
        click.option("--preset", "--lens-preset", "lens_preset", type=click.Choice(LENS_PRESETS), default=None,
                     help="The paper's outdoor (2D grid) or indoor (3D grid) parameters."),
        click.option("--param", "params", multiple=True, metavar="NAME=VALUE",
                     help="Explicit LENS parameter instead of a preset: grid=2d|3d, r_v, t_sigma, d_max_m, "
                          "d_sigma_m, e_max_m, r_0, sigma_r, theta_deg (repeat for each)."),
        click.option("--n", "count", type=click.IntRange(min=1), default=None, help="Number of virtual cameras."),
        click.option("--ratio", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Virtual cameras per real training image (instead of --n)."),
        click.option("--lens-seed", type=click.IntRange(min=0), default=0, show_default=True,
                     help="Seed of the camera perturbations."),
    ]
    for option in reversed(options):
        function = option(function)
    return function


@submit.command("poses")
@click.option("--checkpoint", required=True, help="A nerf_train or pipeline job id, or a checkpoint URI.")
@lens_options
@job_options
def submit_poses(checkpoint: str, lens_preset: str | None, params: tuple[str, ...], count: int | None,
                 ratio: float | None, lens_seed: int, **options: Any) -> None:
    """Place LENS virtual cameras from a NeRF-W checkpoint's density volume (paper sec. 3.2-3.3).

    Give a --preset or --param values, and --n or --ratio.
    """
    body = {"kind": "poses", "checkpoint": job_ref(checkpoint),
            **pose_selection(lens_preset, params, count, ratio, lens_seed)}
    send_job(body, options)


def render_options(function):
    options = [
        click.option("--width", type=click.IntRange(min=1), required=True, help="Rendered width, pixels."),
        click.option("--height", type=click.IntRange(min=1), required=True, help="Rendered height, pixels."),
        click.option("--appearance", type=click.Choice(APPEARANCE_MODES), default="interpolate", show_default=True,
                     help="interpolate: random mix of two training appearances (LENS sec. 3.4); fixed: one "
                          "training frame's (--embedding); mean: all of them."),
        click.option("--embedding", type=click.IntRange(min=0), default=None,
                     help="Training frame whose appearance `fixed` uses."),
        click.option("--appearance-seed", type=click.IntRange(min=0), default=0, show_default=True),
        click.option("--chunk-size", type=click.IntRange(1, 4096), default=None,
                     help="Views per render task [default: 64]."),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def render_settings(width: int, height: int, appearance: str, embedding: int | None, appearance_seed: int,
                    chunk_size: int | None) -> dict[str, Any]:
    plan: dict[str, Any] = {"mode": appearance, "seed": appearance_seed}
    if embedding is not None:
        plan["embedding"] = embedding
    settings: dict[str, Any] = {"resolution": {"width": width, "height": height}, "appearance": plan}
    if chunk_size is not None:
        settings["chunk_size"] = chunk_size
    return settings


@submit.command("render")
@click.option("--checkpoint", required=True, help="A nerf_train or pipeline job id, or a checkpoint URI.")
@click.option("--poses-job", default=None, help="Render the cameras of this poses (or pipeline) job.")
@click.option("--poses-file", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Render these camera-to-world poses (JSON list, {'poses': [...]}, or a pose query).")
@render_options
@job_options
def submit_render(checkpoint: str, poses_job: str | None, poses_file: Path | None, width: int, height: int,
                  appearance: str, embedding: int | None, appearance_seed: int, chunk_size: int | None,
                  **options: Any) -> None:
    """Render views of a NeRF-W checkpoint on the gpu workers, in chunks, into a synthetic dataset.

    Give --poses-job or --poses-file.
    """
    if (poses_job is None) == (poses_file is None):
        raise click.UsageError("give exactly one of --poses-job or --poses-file")
    body: dict[str, Any] = {"kind": "render", "checkpoint": job_ref(checkpoint),
                            **render_settings(width, height, appearance, embedding, appearance_seed, chunk_size)}
    if poses_job is not None:
        body["poses_job_id"] = poses_job
    else:
        body["poses"] = read_poses(poses_file)
    send_job(body, options)


def regressor_options(function):
    options = [
        click.option("--epochs", type=click.IntRange(1, 10_000), required=True, help="CoordiNet epochs."),
        click.option("--backbone", type=click.Choice(BACKBONES), default=None,
                     help="CoordiNet backbone [default: efficientnet_b3]."),
        click.option("--batch-size", type=click.IntRange(1, 1024), default=None, help="[default: 32]"),
        click.option("--synthetic-fraction", type=click.FloatRange(0, 1), default=None,
                     help="Share of synthetic images in each batch [default: 0.5]."),
        click.option("--regressor-seed", type=click.IntRange(min=0), default=0, show_default=True),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def regressor_params(epochs: int, backbone: str | None, batch_size: int | None, synthetic_fraction: float | None,
                     regressor_seed: int) -> dict[str, Any]:
    params: dict[str, Any] = {"epochs": epochs, "seed": regressor_seed}
    for name, value in (("backbone", backbone), ("batch_size", batch_size),
                        ("synthetic_fraction", synthetic_fraction)):
        if value is not None:
            params[name] = value
    return params


@submit.command("train-regressor")
@click.option("--scene", "scene_id", required=True, help="The real scene (its train split trains, test evaluates).")
@click.option("--synthetic", multiple=True, help="A render or pipeline job id, or a dataset manifest URI (repeat).")
@regressor_options
@job_options
def submit_train_regressor(scene_id: str, synthetic: tuple[str, ...], epochs: int, backbone: str | None,
                           batch_size: int | None, synthetic_fraction: float | None, regressor_seed: int,
                           **options: Any) -> None:
    """Train a CoordiNet pose regressor on the real scene plus synthetic datasets (trainer service)."""
    body = {"kind": "train_regressor", "scene_id": scene_id, "synthetic": [job_ref(s) for s in synthetic],
            **regressor_params(epochs, backbone, batch_size, synthetic_fraction, regressor_seed)}
    send_job(body, options)


@submit.command("pipeline")
@click.option("--scene", "scene_id", required=True, help="The scene.")
@click.option("--nerf-preset", type=click.Choice(NERF_PRESETS), default=None, help="paper or fast [default: paper]")
@click.option("--nerf-steps", type=click.IntRange(min=1), default=None, help="NeRF-W training steps.")
@lens_options
@render_options
@regressor_options
@click.option("--streaming", is_flag=True, help="Train CoordiNet while the farm renders, on each finished chunk "
                                                 "(same steps; the last quarter waits for every view).")
@job_options
def submit_pipeline(scene_id: str, nerf_preset: str | None, nerf_steps: int | None, lens_preset: str | None,
                    params: tuple[str, ...], count: int | None, ratio: float | None, lens_seed: int, width: int,
                    height: int, appearance: str, embedding: int | None, appearance_seed: int,
                    chunk_size: int | None, epochs: int, backbone: str | None, batch_size: int | None,
                    synthetic_fraction: float | None, regressor_seed: int, streaming: bool,
                    **options: Any) -> None:
    """Every step on a scene: NeRF-W, LENS virtual cameras, their renders, CoordiNet on real + synthetic
    (--streaming: the trainer starts while the farm renders and takes each finished render chunk)."""
    nerf = {k: v for k, v in (("preset", nerf_preset), ("steps", nerf_steps)) if v is not None}
    body = {
        "kind": "pipeline",
        "scene_id": scene_id,
        "nerf": nerf,
        "poses": pose_selection(lens_preset, params, count, ratio, lens_seed),
        "render": render_settings(width, height, appearance, embedding, appearance_seed, chunk_size),
        "regressor": {**regressor_params(epochs, backbone, batch_size, synthetic_fraction, regressor_seed),
                      **({"mode": "streaming"} if streaming else {})},
    }
    send_job(body, options)


# ---- scenes ------------------------------------------------------------------------------------------------------


@submit.command("scene")
@click.argument("source")
@click.option("--name", default=None, help="Display name [default: the file or folder name].")
@click.option("--wait", "wait_for", is_flag=True, help="Wait for the validation job; exit 1 if the scene is invalid.")
@click.option("--timeout", type=click.FloatRange(min=0), default=600.0, show_default=True,
              help="Seconds --wait waits (exit 124 after).")
@api_options
def submit_scene(source: str, name: str | None, wait_for: bool, timeout: float, url: str, api_key: str | None,
                 as_json: bool) -> None:
    """Upload a scene: SOURCE is a zip/tar archive, a scene folder (zipped on the way) or an `s3://` /
    `file://` URI of an archive already in the farm's store.

    Any format `lens scene formats` lists; the server detects it and a worker validates it. Prints the scene id.
    """
    uri = source.startswith(("s3://", "file://"))
    if not uri and not Path(source).exists():
        raise click.BadParameter(f"{source}: no such file or folder (or give an s3:// or file:// URI)",
                                 param_hint="SOURCE")
    with farm_client(url, api_key) as client:
        scene = client.create_scene(source, name)
        click.echo(f"uploaded scene {scene.id} ({scene.format}, {scene.archive.bytes} bytes)", err=True)
        if wait_for:
            scene = _wait_scene(client, scene.id, timeout)
    echo_json(scene) if as_json else click.echo(scene.id)
    if wait_for:
        click.echo(scene_text(scene), err=True)
        if scene.validation.status == ValidationStatus.invalid:
            sys.exit(EXIT_FAILED)


def _wait_scene(client: LensClient, scene_id: str, timeout: float):
    try:
        return client.wait_for_scene(scene_id, timeout=timeout, poll=0.25)
    except WaitTimeout:
        click.echo(f"scene {scene_id} still pending after {timeout:g} s", err=True)
        sys.exit(EXIT_TIMEOUT)
