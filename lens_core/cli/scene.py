"""`lens scene`: inspect and convert posed-image scenes."""

from __future__ import annotations

import json
from pathlib import Path

import click

from lens_core.datasets import SceneError, load_scene, supported_formats


@click.group()
def scene() -> None:
    """Inspect and convert scenes (7-Scenes, Cambridge, COLMAP, nerfstudio, LLFF, Blender, npz)."""


@scene.command("info")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--format", "format_", default=None, help="Force a reader instead of detecting the format.")
def info(path: Path, format_: str | None) -> None:
    """Print frame counts, splits, resolutions and camera bounds of the scene at PATH as JSON."""
    try:
        loaded = load_scene(path, format=format_)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(json.dumps(loaded.summary(), indent=2))


@scene.command("formats")
def formats() -> None:
    """List the scene formats that can be read."""
    for name in supported_formats():
        click.echo(name)
