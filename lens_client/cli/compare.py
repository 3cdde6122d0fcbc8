"""`lens farm compare`: CoordiNet runs side by side, the median test error against the synthetic ratio."""

from __future__ import annotations

import json
from pathlib import Path

import click

from lens_client import NotFound
from lens_client.cli.common import api_options, echo_json, farm_client, table
from lens_client.documents import RegressorMetrics

PLOT_FILE = "error_vs_ratio.png"
TABLE_FILE = "error_vs_ratio.json"


@click.command()
@click.argument("job_ids", nargs=-1, required=True)
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=Path("."), show_default=True,
              help=f"Folder for {PLOT_FILE} and {TABLE_FILE}.")
@click.option("--title", default="", help="Title of the plot.")
@api_options
def compare(job_ids: tuple[str, ...], out: Path, title: str, url: str, api_key: str | None, as_json: bool) -> None:
    """Plot the test error of several train_regressor or pipeline jobs against their synthetic ratio.

    The ratio of a job is its synthetic training frames per real training frame (0: real only), read with
    the per-frame test errors from each job's metrics.json. Run the same scene at several ratios (e.g.
    `submit train-regressor` without --synthetic, and pipelines with --ratio 1, 5, 10), then compare them.
    """
    import numpy as np

    from lens_pictures.ratio_plot import RatioErrors, ReportedErrors, plot_error_vs_ratio, ratio_rows

    points = []
    with farm_client(url, api_key) as client:
        for job_id in job_ids:
            try:
                data = client.read_artifact(f"jobs/{job_id}/metrics.json")
            except NotFound:
                raise click.ClickException(f"job {job_id} has no metrics.json: compare finished train_regressor "
                                           "or pipeline jobs") from None
            try:
                metrics = RegressorMetrics.from_json(data)
            except ValueError as error:  # pydantic.ValidationError names the field
                raise click.ClickException(f"job {job_id}: its metrics.json does not read: {error}") from None
            if not metrics.has_test_errors:
                raise click.ClickException(f"job {job_id}: its metrics hold no test errors")
            errors = ReportedErrors(np.asarray(metrics.translation_m), np.asarray(metrics.rotation_deg))
            points.append(RatioErrors(metrics.synthetic_ratio, errors, job_id))
    out.mkdir(parents=True, exist_ok=True)
    plot_error_vs_ratio(points, path=out / PLOT_FILE, title=title)
    rows = ratio_rows(points)
    (out / TABLE_FILE).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    if as_json:
        echo_json(rows)
    else:
        click.echo(table([(r["label"], f"{r['ratio']:g}", r["frames"], f"{r['median_translation_m']:.3g}",
                           f"{r['median_rotation_deg']:.3g}") for r in rows],
                         ("JOB", "RATIO", "FRAMES", "MEDIAN_M", "MEDIAN_DEG")))
    click.echo(f"wrote {out / PLOT_FILE} and {out / TABLE_FILE}", err=True)
