"""`lens farm status | wait | cancel | scenes`: follow jobs and scenes."""

from __future__ import annotations

import sys
import time

import click
from tqdm import tqdm

from lens_client import Job, JobState, LensClient, Scene, WaitTimeout
from lens_client.cli.common import (
    EXIT_FAILED,
    EXIT_TIMEOUT,
    api_options,
    echo_json,
    farm_client,
    human_seconds,
    human_time,
    progress_option,
    show_progress,
    table,
)
from lens_client.models import JobSummary

JOB_STATES = [state.value for state in JobState]
JOB_KINDS = ["validate_scene", "nerf_train", "poses", "render", "train_regressor", "pipeline"]


def percent(job: JobSummary) -> str:
    """The current stage's progress as a percentage; 100% once succeeded."""
    if job.state == JobState.succeeded:
        return "100%"
    fraction = job.progress.fraction
    return "-" if fraction is None else f"{100 * fraction:.0f}%"


def job_text(job: Job) -> str:
    """A job as a few lines and a table of its stages."""
    lines = [
        f"job       {job.id}",
        f"kind      {job.kind.value}",
        f"state     {job.state.value}" + (f" (stage {job.stage})" if job.stage else ""),
        f"progress  {job.progress.done}/{job.progress.total} ({percent(job)})",
        f"scene     {job.scene_id or '-'}",
        f"created   {human_time(job.timings.created_at)}",
        f"queued    {human_seconds(job.timings.queued_s)}",
        f"running   {human_seconds(job.timings.running_s)}",
        f"attempts  {job.attempts}",
    ]
    if job.error is not None:
        lines.append(f"error     {job.error.reason}: {job.error.message}")
    if job.depends_on:
        lines.append(f"needs     {', '.join(job.depends_on)}")
    rows = []
    for stage in job.stages:
        seconds = (stage.finished_at - stage.started_at).total_seconds() if stage.started_at and stage.finished_at \
            else None
        rows.append((stage.name, stage.state.value, f"{stage.progress.done}/{stage.progress.total}",
                     human_time(stage.started_at), human_seconds(seconds), stage.error or ""))
    lines += ["", table(rows, ("STAGE", "STATE", "PROGRESS", "STARTED", "TOOK", "ERROR"))]
    return "\n".join(lines)


@click.command()
@click.argument("job_id", required=False)
@click.option("--state", type=click.Choice(JOB_STATES), default=None, help="List only jobs in this state.")
@click.option("--kind", type=click.Choice(JOB_KINDS), default=None, help="List only jobs of this kind.")
@click.option("--scene", "scene_id", default=None, help="List only jobs on this scene.")
@click.option("--limit", type=click.IntRange(1, 200), default=20, show_default=True, help="Jobs listed.")
@api_options
def status(job_id: str | None, state: str | None, kind: str | None, scene_id: str | None, limit: int, url: str,
           api_key: str | None, as_json: bool) -> None:
    """Show one job (state, progress, stages, timings, error), or list the newest jobs.

    \b
    lens farm status                      # the 20 newest jobs
    lens farm status --state running
    lens farm status JOB_ID --json
    """
    with farm_client(url, api_key) as client:
        if job_id is not None:
            job = client.get_job(job_id)
            echo_json(job) if as_json else click.echo(job_text(job))
            return
        listing = client.list_jobs(state=state, kind=kind, scene_id=scene_id, limit=limit)
    if as_json:
        echo_json(listing)
        return
    rows = [(job.id, job.kind.value, job.state.value, job.stage, percent(job), human_time(job.timings.created_at))
            for job in listing.items]
    click.echo(table(rows, ("ID", "KIND", "STATE", "STAGE", "PROGRESS", "CREATED")))
    click.echo(f"{len(listing.items)} of {listing.total} jobs", err=True)


class JobProgress:
    """tqdm bars that follow a job as its events come (or as it is polled): one bar per stage ("[2/4] poses")."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: tqdm | None = None
        self.stage: str | None = None

    def update(self, job: Job) -> None:
        if not self.enabled:
            return
        stage = job.stage or job.kind.value
        if stage != self.stage:
            self.close()
            names = [item.name for item in job.stages]
            position = f"[{names.index(stage) + 1}/{len(names)}] " if len(names) > 1 and stage in names else ""
            self.bar = tqdm(total=job.progress.total or None, desc=f"{position}{stage}", unit="step",
                            file=sys.stderr, dynamic_ncols=True, leave=True)
            self.stage = stage
        bar = self.bar
        total = job.progress.total or None
        if bar.total != total:
            bar.total = total
        done = job.progress.total if job.state == JobState.succeeded and job.progress.total else job.progress.done
        bar.update(done - bar.n)
        bar.set_postfix_str(job.state.value, refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def wait_and_report(client: LensClient, job_id: str, timeout: float | None, poll: float, progress: bool,
                    as_json: bool) -> None:
    """Wait for the job with a progress bar, then print it and exit 0 (succeeded), 1 (failed, cancelled) or
    124 (timed out)."""
    bars = JobProgress(progress)
    started = time.monotonic()
    try:
        job = client.wait_for_job(job_id, timeout=timeout, poll=poll, on_update=bars.update)
    except WaitTimeout as exc:
        bars.close()
        last = exc.last
        click.echo(f"job {job_id} still {last.state.value} after {timeout:g} s (stage {last.stage}, "
                   f"{last.progress.done}/{last.progress.total})", err=True)
        if as_json:
            echo_json(last)
        sys.exit(EXIT_TIMEOUT)
    bars.close()
    if as_json:
        echo_json(job)
    message = f"job {job.id} {job.state.value} after {human_seconds(time.monotonic() - started)} of waiting"
    if job.error is not None:
        message += f": {job.error.reason}: {job.error.message}"
    click.echo(message, err=True)
    if job.state != JobState.succeeded:
        sys.exit(EXIT_FAILED)


def wait_options(function):
    options = [
        click.option("--timeout", type=click.FloatRange(min=0), default=None,
                     help="Give up after this many seconds (exit 124) [default: wait as long as it takes]."),
        click.option("--poll", type=click.FloatRange(min=0.05), default=1.0, show_default=True,
                     help="Seconds between polls where the server has no event stream (the job's events are "
                          "followed otherwise)."),
        progress_option,
    ]
    for option in reversed(options):
        function = option(function)
    return function


@click.command()
@click.argument("job_id")
@wait_options
@api_options
def wait(job_id: str, timeout: float | None, poll: float, progress: bool | None, url: str, api_key: str | None,
         as_json: bool) -> None:
    """Wait for JOB_ID to finish, with a progress bar per stage.

    Follows the job's server-sent events (GET /v1/jobs/{id}/events), resuming a dropped connection where it
    broke; polls every --poll seconds where the stream is unavailable (an older server, a proxy that strips it).

    Exit status: 0 when the job succeeded, 1 when it failed or was cancelled, 124 when --timeout ran out.
    """
    with farm_client(url, api_key) as client:
        wait_and_report(client, job_id, timeout, poll, show_progress(progress), as_json)


@click.command()
@click.argument("job_id")
@api_options
def cancel(job_id: str, url: str, api_key: str | None, as_json: bool) -> None:
    """Cancel a queued or running job. Running work stops at its next check; views already rendered are kept.

    A job that has already finished cannot be cancelled (409 job_finished).
    """
    with farm_client(url, api_key) as client:
        job = client.cancel_job(job_id)
    echo_json(job) if as_json else click.echo(f"job {job.id} {job.state.value}")


def scene_text(scene: Scene) -> str:
    validation = scene.validation
    lines = [
        f"scene       {scene.id}",
        f"name        {scene.name}",
        f"format      {scene.format} (root {scene.root or '.'})",
        f"archive     {scene.archive.kind}, {scene.archive.bytes} bytes, {scene.archive.members} members",
        f"validation  {validation.status.value}" + (f": {validation.error}" if validation.error else ""),
        f"frames      {scene.frames if scene.frames is not None else '-'}",
        f"splits      {', '.join(f'{k} {v}' for k, v in (scene.split_sizes or {}).items()) or '-'}",
        f"created     {human_time(scene.created_at)}",
    ]
    if scene.bounds is not None:
        lines.append(f"bounds      {list(scene.bounds.min)} .. {list(scene.bounds.max)}")
    if scene.metric_scale is not None:
        lines.append(f"metres/unit {scene.metric_scale:g}")
    return "\n".join(lines)


@click.command()
@click.argument("scene_id", required=False)
@click.option("--limit", type=click.IntRange(1, 200), default=20, show_default=True, help="Scenes listed.")
@api_options
def scenes(scene_id: str | None, limit: int, url: str, api_key: str | None, as_json: bool) -> None:
    """Show one scene (format, frames, splits, bounds, validation), or list the newest scenes."""
    with farm_client(url, api_key) as client:
        if scene_id is not None:
            scene = client.get_scene(scene_id)
            echo_json(scene) if as_json else click.echo(scene_text(scene))
            return
        listing = client.list_scenes(limit=limit)
    if as_json:
        echo_json(listing)
        return
    rows = [(scene.id, scene.name, scene.format, scene.validation.status.value, scene.frames,
             human_time(scene.created_at)) for scene in listing.items]
    click.echo(table(rows, ("ID", "NAME", "FORMAT", "VALIDATION", "FRAMES", "CREATED")))
    click.echo(f"{len(listing.items)} of {listing.total} scenes", err=True)
