"""`lens scene`: inspect and convert posed-image scenes."""

from __future__ import annotations

import json
from pathlib import Path

import click

from lens_core.datasets import Scene, SceneError, load_scene, supported_formats
from lens_core.lens.coverage import nearest_camera_statistics


@click.group()
def scene() -> None:
    """Inspect and convert scenes (7-Scenes, Cambridge, COLMAP, nerfstudio, LLFF, Blender, npz)."""


@scene.command("info")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--format", "format_", default=None, help="Force a reader instead of detecting the format.")
def info(path: Path, format_: str | None) -> None:
    """Print frame counts, splits, resolutions, camera bounds and test-to-training coverage of PATH as JSON.

    `test_to_nearest_train`: for each test camera, its nearest training camera: distance (median,
    90th percentile, max; metres when the scene is metric) and the angle between their optical
    axes (median). LENS's virtual cameras stay within d_max of a training camera (0.5 m indoors),
    so this says whether they can reach the test path.
    """
    try:
        loaded = load_scene(path, format=format_)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(json.dumps(scene_info(loaded), indent=2))


def scene_info(loaded: Scene) -> dict:
    """`Scene.summary()` plus the test-to-training coverage (None when a split is empty)."""
    train, test = loaded.indices("train"), loaded.indices("test")
    coverage = None
    if len(train) and len(test):
        coverage = nearest_camera_statistics(loaded.poses[test], loaded.poses[train], loaded.metric_scale).as_dict()
    return {**loaded.summary(), "test_to_nearest_train": coverage}


@scene.command("formats")
def formats() -> None:
    """List the scene formats that can be read."""
    for name in supported_formats():
        click.echo(name)
