"""`lens scene`: inspect and convert posed-image scenes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from lens_core.datasets import Scene, SceneError, load_scene, supported_formats
from lens_core.lens.coverage import nearest_camera_statistics


@click.group()
def scene() -> None:
    """Inspect and convert scenes (7-Scenes, Cambridge, COLMAP, nerfstudio, LLFF, Blender, npz)."""


DOWNSCALE_HELP = ("Shrink every image by this integer factor: the dataset's own images_N copy when it has one "
                  "(LLFF, COLMAP, nerfstudio), else the originals resized as they load.")


@scene.command("info")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--format", "format_", default=None, help="Force a reader instead of detecting the format.")
@click.option("--downscale", type=click.IntRange(min=1), default=1, show_default=True, help=DOWNSCALE_HELP)
@click.option("--check", is_flag=True, help="Decode every image and name each one that is truncated or unreadable "
              "(exit 1 when any is).")
def info(path: Path, format_: str | None, downscale: int, check: bool) -> None:
    """Print frame counts, splits, resolutions, camera bounds and test-to-training coverage of PATH as JSON.

    `test_to_nearest_train`: for each test camera, its nearest training camera: distance (median,
    90th percentile, max; metres when the scene is metric) and the angle between their optical
    axes (median). LENS's virtual cameras stay within d_max of a training camera (0.5 m indoors),
    so this says whether they can reach the test path. `--check` decodes every image (a truncated file is
    otherwise found only when training reaches it).
    """
    try:
        loaded = load_scene(path, format=format_, downscale=downscale)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    summary = scene_info(loaded)
    failures = []
    if check:
        with click.progressbar(length=len(loaded), label="reading images", file=sys.stderr) as bar:
            failures = loaded.check_images(on_image=lambda _: bar.update(1))
        summary["image_check"] = {"images": len(loaded), "unreadable": [str(f) for f in failures]}
    click.echo(json.dumps(summary, indent=2))
    if failures:
        raise click.ClickException(f"{len(failures)} of {len(loaded)} images cannot be read; first: {failures[0]}")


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
