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
@click.option("--nerf-steps", type=click.IntRange(min=1), default=1500, show_default=True,
              help="NeRF-W optimiser steps, the budget (the same on a loaded machine).")
@click.option("--nerf-max-minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Upper bound on NeRF-W training wall time: stop early if reached [default: none].")
@click.option("--lens-preset", type=click.Choice(["outdoor", "indoor"]), default=None,
              help="LENS preset (default: indoor for 7-Scenes, outdoor otherwise).")
@click.option("--ratio", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Virtual views per real training image (default: the preset's, 5 outdoor / 10 indoor).")
@click.option("--resolution", type=click.IntRange(min=2), default=None,
              help="Density-volume resolution r_v (default: the preset's 128).")
@click.option("--render-size", default=None, metavar="HxW",
              help="Size of the rendered LENS views, e.g. 120x160 [default: the regressor's input size].")
@click.option("--regress-epochs", type=click.IntRange(min=1), default=20, show_default=True,
              help="CoordiNet epochs for each of the two regressors.")
@click.option("--regress-steps-per-epoch", type=click.IntRange(min=1), default=30, show_default=True,
              help="Mini-batches per epoch (each regressor trains epochs x this many steps).")
@click.option("--placement", type=click.Choice(["uniform", "active"]), default="uniform", show_default=True,
              help="Virtual cameras on the paper's uniform grid, or in rounds where the regressor is least sure.")
@click.option("--rounds", type=click.IntRange(min=1), default=3, show_default=True,
              help="Active placement: rounds (the first uniform, each later one where CoordiNet is least sure).")
@click.option("--active-score", type=click.Choice(["covariance", "ensemble"]), default="covariance",
              show_default=True, help="Active placement: the regressor's predicted covariance, or the spread of "
                                      "an ensemble of 3.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for every random step.")
@click.option("--downscale", type=click.IntRange(min=1), default=1, show_default=True,
              help="Read the scene's images shrunk by this integer factor (its images_N copy when it has one).")
@click.option("--progress/--no-progress", default=None,
              help="A progress bar per stage with ETA on stderr [default: when stderr is a terminal].")
def pipeline(scene_path: Path, out: Path, nerf_preset: str, nerf_steps: int, nerf_max_minutes: float | None,
             lens_preset: str | None, ratio: float | None, resolution: int | None, render_size: str | None,
             regress_epochs: int, regress_steps_per_epoch: int, placement: str, rounds: int, active_score: str,
             seed: int, downscale: int, progress: bool | None) -> None:
    """Train NeRF-W on SCENE, place and render LENS views, then CoordiNet on real vs real + LENS.

    Budgets are in steps. Prints the plan (views, sizes, steps, a time estimate) first; writes plan.json,
    report.md (a table of every stage) and the error CDF plot under --out, and every event (state, stage,
    progress, artifacts; the farm's event shape) to --out/events.jsonl as it happens.
    """
    from lens_core.lens.active import ActivePlacementConfig
    from lens_core.pipeline import PipelineConfig, run_pipeline  # torch is imported only when this runs
    from lens_core.regress import RegressError, parse_image_size

    keep_buffers_in_heap()  # renders and training reuse their large buffers (lens_core.heap)
    stop_on_sigterm()  # `docker stop` / `kill`: events.jsonl ends with `state cancelled`

    size = None
    if render_size is not None:
        try:
            size = parse_image_size(render_size)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--render-size") from None
    try:
        scene = load_scene(scene_path, downscale=downscale)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    overrides = {k: v for k, v in (("views_per_image", ratio), ("resolution", resolution)) if v is not None}
    config = PipelineConfig(nerf_preset=nerf_preset, nerf_steps=nerf_steps, nerf_max_minutes=nerf_max_minutes,
                            lens_preset=lens_preset, lens_overrides=overrides, render_size=size,
                            regress_epochs=regress_epochs, regress_steps_per_epoch=regress_steps_per_epoch,
                            placement=placement, active=ActivePlacementConfig(rounds=rounds, score=active_score),
                            seed=seed, progress=progress)
    try:
        report = run_pipeline(scene, out, config, say=click.echo)
    except RegressError as exc:  # e.g. the ImageNet weights are missing: the message names the fetch command
        raise click.ClickException(str(exc)) from None
    click.echo(report.to_markdown())
    click.echo(f"report: {out / 'report.md'}")
