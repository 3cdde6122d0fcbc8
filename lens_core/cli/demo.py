"""`lens demo`: the whole LENS pipeline on a toy world, on embedded defaults."""

from __future__ import annotations

from pathlib import Path

import click

from lens_core.pipeline import DemoConfig, run_demo


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("demo_output"),
              show_default=True, help="Folder for every output (scene, renders, plots, report).")
@click.option("--world", type=click.Choice(["outdoor", "indoor"]), default="outdoor", show_default=True,
              help="Toy-world preset.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for the world and every random step.")
def demo(out: Path, world: str, seed: int) -> None:
    """Run the LENS pipeline on a procedural toy world: local files only, no services.

    Writes the scene, every stage's outputs and report.md under --out.
    """
    report = run_demo(DemoConfig(out=out, world=world, seed=seed))
    click.echo(report.to_markdown())
    click.echo(f"report: {out / 'report.md'}")
