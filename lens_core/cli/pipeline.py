"""`lens pipeline`: the whole LENS pipeline on any scene, embedded and in one process."""

from __future__ import annotations

from pathlib import Path

import click

from lens_core.datasets import SceneError, load_scene
from lens_core.events import stop_on_sigterm
from lens_core.heap import keep_buffers_in_heap


@click.command()
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for every output (checkpoint, poses, renders, regressors, report).")
@click.option("--nerf-preset", type=click.Choice(["fast", "paper"]), default="fast", show_default=True,
              help="NeRF-W preset.")
@click.option("--nerf-seconds", type=click.FloatRange(min=1), default=600.0, show_default=True,
              help="Wall-time budget for NeRF-W training.")
@click.option("--lens-preset", type=click.Choice(["outdoor", "indoor"]), default=None,
              help="LENS preset (default: indoor for 7-Scenes, outdoor otherwise).")
@click.option("--ratio", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Virtual views per real training image (default: the preset's, 5 outdoor / 10 indoor).")
@click.option("--resolution", type=click.IntRange(min=2), default=None,
              help="Density-volume resolution r_v (default: the preset's 128).")
@click.option("--regress-epochs", type=click.IntRange(min=1), default=20, show_default=True,
              help="CoordiNet epochs for each of the two regressors.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for every random step.")
@click.option("--progress/--no-progress", default=None,
              help="A progress bar per stage with ETA on stderr [default: when stderr is a terminal].")
def pipeline(scene_path: Path, out: Path, nerf_preset: str, nerf_seconds: float, lens_preset: str | None,
             ratio: float | None, resolution: int | None, regress_epochs: int, seed: int,
             progress: bool | None) -> None:
    """Train NeRF-W on SCENE, place and render LENS views, then CoordiNet on real vs real + LENS.

    Writes report.md (a table of every stage) and the error CDF plot under --out, and every event (state, stage,
    progress, artifacts; the farm's event shape) to --out/events.jsonl as it happens.
    """
    from lens_core.pipeline import PipelineConfig, run_pipeline  # torch is imported only when this runs

    keep_buffers_in_heap()  # renders and training reuse their large buffers (lens_core.heap)
    stop_on_sigterm()  # `docker stop` / `kill`: events.jsonl ends with `state cancelled`

    try:
        scene = load_scene(scene_path)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    overrides = {k: v for k, v in (("views_per_image", ratio), ("resolution", resolution)) if v is not None}
    config = PipelineConfig(nerf_preset=nerf_preset, nerf_seconds=nerf_seconds, lens_preset=lens_preset,
                            lens_overrides=overrides, regress_epochs=regress_epochs, seed=seed, progress=progress)
    report = run_pipeline(scene, out, config)
    click.echo(report.to_markdown())
    click.echo(f"report: {out / 'report.md'}")
