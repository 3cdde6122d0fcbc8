"""`lens poses`: place LENS virtual cameras for a scene and write the pose query for the render jobs.

The density comes from a NeRF-W checkpoint (`lens nerf train` output; the training poses
from `--scene` or `--toyworld`), or, for a toy world, from its exact density. A plain scene
has no density field: use `--no-volume` (the paper's ablation) or give a checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from lens_core.datasets import Scene, SceneError, load_scene
from lens_core.lens import (
    PRESET_NAMES,
    DensityVolumeError,
    LensConfigError,
    LensPlan,
    PoseQueryError,
    SigmaFn,
    VirtualCameraError,
    lens_preset,
    occupancy_agreement,
    parse_override,
    plan_virtual_views,
    save_plan,
)
from lens_core.lens.volume import planned_grid

CHECKPOINT_MARKERS = ("checkpoint.json", "model.safetensors")
"""Files that make a path a NeRF-W checkpoint (lens_core.nerf.checkpoint)."""


def is_checkpoint(path: Path) -> bool:
    """A checkpoint folder, its checkpoint.json / model.safetensors, or any .safetensors file."""
    if path.is_dir():
        return (path / CHECKPOINT_MARKERS[0]).is_file()
    return path.name in CHECKPOINT_MARKERS or path.suffix == ".safetensors"


def checkpoint_sigma_fn(path: Path) -> SigmaFn:
    """The static density of a NeRF-W checkpoint, in scene coordinates (lens_core.nerf)."""
    try:
        from lens_core.nerf.checkpoint import NerfCheckpointError, load_checkpoint
        from lens_core.nerf.view_renderer import default_device, scene_sigma_fn
    except ImportError as exc:
        raise click.ClickException(f"{path}: NeRF checkpoint support not installed ({exc})") from None
    try:
        loaded = load_checkpoint(path, device=default_device())
    except NerfCheckpointError as exc:
        raise click.ClickException(str(exc)) from None
    return scene_sigma_fn(loaded.model, loaded.bounds)


def toy_world(preset: str, seed: int):
    """A toy world with its exact density (lens_core.datasets.toyworld)."""
    from lens_core.datasets.toyworld import make_world

    return make_world(preset, seed=seed)


def default_preset(scene: Scene, toyworld: str | None) -> str:
    """Indoor for 7-Scenes and indoor toy worlds, otherwise outdoor."""
    if toyworld is not None:
        return toyworld
    return "indoor" if scene.source_format == "7scenes" else "outdoor"


def resolve_inputs(
    source: Path | None, scene_path: Path | None, toyworld: str | None, world_seed: int, no_volume: bool
) -> tuple[Scene, SigmaFn | None, str, object | None]:
    """The scene, its density callback (None for the ablation), a description of both, and the toy world or None."""
    checkpoint = source if source is not None and is_checkpoint(source) else None
    if source is not None and checkpoint is None:
        if scene_path is not None or toyworld is not None:
            raise click.UsageError("give the scene either as SOURCE or with --scene/--toyworld, not both")
        scene_path = source
    if scene_path is not None and toyworld is not None:
        raise click.UsageError("--scene and --toyworld both give the scene; choose one")
    world = toy_world(toyworld, world_seed) if toyworld is not None else None
    if world is not None:
        scene = world.scene()
    elif scene_path is not None:
        try:
            scene = load_scene(scene_path)
        except SceneError as exc:
            raise click.ClickException(str(exc)) from None
    else:
        raise click.UsageError("no scene: give a scene path, a NeRF checkpoint with --scene, or --toyworld")
    if no_volume:
        return scene, None, "none (--no-volume)", world
    if checkpoint is not None:
        return scene, checkpoint_sigma_fn(checkpoint), f"NeRF-W checkpoint {checkpoint}", world
    if world is not None:
        return scene, world.sigma_fn, f"exact toy-world density ({toyworld})", world
    raise click.UsageError(
        f"{scene_path}: a scene has no density field; give a NeRF-W checkpoint as SOURCE with --scene "
        f"{scene_path}, or --no-volume to skip the density pruning"
    )


def exact_world_report(plan: LensPlan, world) -> dict:
    """With a toy world (exact geometry known): the volume's precision / recall against the exact occupancy
    and the share of virtual cameras inside matter or closer than d_sigma to it."""
    if world is None:
        return {}
    d_sigma = plan.config.cameras.scene_distances(plan.metric_scale).min_density_distance
    clearance = world.signed_distance(plan.cameras.positions)  # (n,) metres; the toy world is metric
    report = {
        "virtual_cameras_inside_matter": float(np.mean(clearance < 0)),
        "virtual_cameras_within_d_sigma": float(np.mean(clearance < d_sigma)),
    }
    if plan.volume is not None:
        report["volume_vs_exact_occupancy"] = occupancy_agreement(plan.volume, world.occupied).as_dict()
    return report


@click.command("poses")
@click.argument("source", required=False, type=click.Path(exists=True, path_type=Path))
@click.option("--scene", "scene_path", type=click.Path(exists=True, path_type=Path),
              help="The scene whose training cameras the checkpoint SOURCE was trained on.")
@click.option("--toyworld", type=click.Choice(["outdoor", "indoor"]), default=None,
              help="Use a toy world as the scene (and its exact density unless a checkpoint is given).")
@click.option("--world-seed", type=int, default=0, show_default=True, help="Seed of the toy world.")
@click.option("--preset", type=click.Choice(PRESET_NAMES), default=None,
              help="Paper parameters [default: indoor for 7-Scenes and indoor toy worlds, else outdoor].")
@click.option("--ratio", type=float, default=None,
              help="Virtual cameras per real training image [default: the preset's, 5 outdoor, 10 indoor].")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the camera selection, rotations and appearances.")
@click.option("--no-volume", is_flag=True, help="Skip the density volume pruning (the paper's ablation).")
@click.option("--set", "overrides", multiple=True, metavar="NAME=VALUE",
              help="Override any parameter, e.g. --set min_density_distance=0.5 (repeatable).")
@click.option("--appearance-id", type=int, default=None,
              help="Render every view with this training appearance instead of random interpolations.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for pose_query.json, virtual_poses.txt, density_volume.npz, PNGs and summary.json.")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: only on a terminal].")
def poses(
    source: Path | None, scene_path: Path | None, toyworld: str | None, world_seed: int, preset: str | None,
    ratio: float | None, seed: int, no_volume: bool, overrides: tuple[str, ...], appearance_id: int | None,
    out_dir: Path, progress: bool | None,
) -> None:
    """Place virtual cameras for the scene or NeRF-W checkpoint SOURCE (LENS sec. 3.2-3.4)."""
    try:
        values = dict(parse_override(text) for text in overrides)
    except LensConfigError as exc:
        raise click.BadParameter(str(exc), param_hint="--set") from None
    if ratio is not None:
        values["views_per_image"] = ratio
    if no_volume:
        values["density_pruning"] = False
    scene, sigma_fn, density_source, world = resolve_inputs(source, scene_path, toyworld, world_seed, no_volume)
    preset = preset or default_preset(scene, toyworld)
    try:
        config = lens_preset(preset, **values)
        click.echo(f"scene {scene.name}: {len(scene.indices('train'))} training frames; preset {preset}; "
                   f"density: {density_source}", err=True)
        if scene.metric_scale is None:
            click.echo("the scene has no metric scale: distances and t_sigma are taken in scene units", err=True)
        if sigma_fn is not None:
            grid = planned_grid(scene.camera_centres[scene.indices("train")], config.volume, scene.metric_scale)
            click.echo(f"density grid {grid.shape} = {grid.size} cells, spacing {grid.spacing:.4g}", err=True)
        plan = plan_virtual_views(scene, sigma_fn, config, seed=seed, appearance_id=appearance_id, progress=progress)
        extra = exact_world_report(plan, world)
        files = save_plan(plan, out_dir, extra)
    except (LensConfigError, DensityVolumeError, VirtualCameraError, PoseQueryError) as exc:
        raise click.ClickException(str(exc)) from None
    summary = {**plan.summary(), **extra}
    summary["files"] = {name: None if path is None else str(path) for name, path in vars(files).items()}
    click.echo(json.dumps(summary, indent=2))
