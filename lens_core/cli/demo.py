"""`lens demo`: the whole LENS pipeline on a toy world, on embedded defaults."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click

from lens_core.events import stop_on_sigterm
from lens_core.heap import keep_buffers_in_heap


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("demo_output"),
              show_default=True, help="Folder for every output (scene, renders, plots, report).")
@click.option("--world", type=click.Choice(["indoor", "outdoor"]), default="indoor", show_default=True,
              help="Toy-world preset: a furnished room (3D virtual-camera grid) or an open square (2D grid).")
@click.option("--test-heading", type=click.Choice(["same", "different"]), default="same", show_default=True,
              help="Test walk: looks the way the training walk looks nearby (as in 7-Scenes), or elsewhere "
                   "(harder: LENS copies the nearest training camera's orientation).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for the world and every random step.")
@click.option("--nerf-steps", type=click.IntRange(min=1), default=None,
              help="NeRF-W optimiser steps, the budget (default: the demo's 600).")
@click.option("--nerf-max-minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Upper bound on NeRF-W training wall time: stop early if reached (default: none).")
@click.option("--progress/--no-progress", default=None,
              help="A progress bar per stage with ETA on stderr [default: when stderr is a terminal].")
def demo(out: Path, world: str, test_heading: str, seed: int, nerf_steps: int | None,
         nerf_max_minutes: float | None, progress: bool | None) -> None:
    """Run the LENS pipeline on a procedural toy world: local files only, no services.

    Budgets are in steps, so a loaded machine trains as much (only slower) and, seeded, ends with the
    same figures. Prints the plan first; writes the scene, every stage's outputs and report.md under --out,
    and every event (state, stage, progress, artifacts; the farm's event shape) to --out/events.jsonl as it
    happens: `tail -f` it to follow a run.
    """
    from lens_core.pipeline import DemoConfig, run_demo  # torch is imported only when the demo runs
    from lens_core.regress import RegressError

    keep_buffers_in_heap()  # renders and training reuse their large buffers (lens_core.heap)
    stop_on_sigterm()  # `docker stop` / `kill`: events.jsonl ends with `state cancelled`

    pipeline = DemoConfig().pipeline
    pipeline = dataclasses.replace(pipeline, seed=seed, nerf_steps=nerf_steps or pipeline.nerf_steps,
                                   nerf_max_minutes=nerf_max_minutes, progress=progress)
    try:
        report = run_demo(DemoConfig(out=out, world=world, test_heading=test_heading, pipeline=pipeline),
                          say=click.echo)
    except RegressError as exc:  # e.g. the ImageNet weights are missing: the message names the fetch command
        raise click.ClickException(str(exc)) from None
    click.echo(report.to_markdown())
    click.echo(f"report: {out / 'report.md'}")
