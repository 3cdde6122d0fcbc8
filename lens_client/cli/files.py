"""`lens farm artifacts | download`: a job's outputs."""

from __future__ import annotations

import fnmatch
import sys
from pathlib import Path, PurePosixPath

import click
from tqdm import tqdm

from lens_client import Artifact, ArtifactKind
from lens_client.cli.common import (
    api_options,
    echo_json,
    farm_client,
    human_bytes,
    progress_option,
    show_progress,
    table,
)

ARTIFACT_KINDS = [kind.value for kind in ArtifactKind]


def select(artifacts: list[Artifact], patterns: tuple[str, ...], kinds: tuple[str, ...]) -> list[Artifact]:
    """The artifacts whose name matches one of `patterns` (shell globs; all when none) and whose kind is in
    `kinds` (all when none)."""
    return [
        artifact for artifact in artifacts
        if (not patterns or any(fnmatch.fnmatchcase(artifact.name, pattern) for pattern in patterns))
        and (not kinds or artifact.kind.value in kinds)
    ]


@click.command()
@click.argument("job_id")
@click.argument("patterns", nargs=-1)
@click.option("--kind", "kinds", multiple=True, type=click.Choice(ARTIFACT_KINDS),
              help="Only artifacts of this kind (repeatable).")
@api_options
def artifacts(job_id: str, patterns: tuple[str, ...], kinds: tuple[str, ...], url: str, api_key: str | None,
              as_json: bool) -> None:
    """List the outputs of JOB_ID: checkpoints, poses, rendered views, dataset manifest, regressor, metrics, plots.

    PATTERNS are shell globs on the names, e.g. 'plots/*' or 'views/00000?.png'.
    """
    with farm_client(url, api_key) as client:
        chosen = select(list(client.iter_artifacts(job_id)), patterns, kinds)
    if as_json:
        echo_json([artifact.model_dump(mode="json") for artifact in chosen])
        return
    click.echo(table([(a.name, a.kind.value, human_bytes(a.size)) for a in chosen], ("NAME", "KIND", "SIZE")))
    click.echo(f"{len(chosen)} artifacts, {human_bytes(sum(a.size for a in chosen))}", err=True)


def local_path(out: Path, artifact: Artifact) -> Path:
    """Where an artifact goes under `out`: its name, which the server built from checked key segments."""
    parts = PurePosixPath(artifact.name).parts
    if not parts or any(part in ("", ".", "..") for part in parts) or PurePosixPath(artifact.name).is_absolute():
        raise click.ClickException(f"refusing to write artifact {artifact.name!r} outside {out}")
    return out.joinpath(*parts)


@click.command()
@click.argument("job_id")
@click.argument("patterns", nargs=-1)
@click.option("--kind", "kinds", multiple=True, type=click.Choice(ARTIFACT_KINDS),
              help="Only artifacts of this kind (repeatable).")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder to write into [default: ./JOB_ID].")
@click.option("--resume/--no-resume", default=True, show_default=True,
              help="Continue partial downloads (NAME.part) instead of starting them again.")
@click.option("--force", is_flag=True, help="Download again even files that are already complete.")
@progress_option
@api_options
def download(job_id: str, patterns: tuple[str, ...], kinds: tuple[str, ...], out: Path | None, resume: bool,
             force: bool, progress: bool | None, url: str, api_key: str | None, as_json: bool) -> None:
    """Download the outputs of JOB_ID into --out, keeping their folders (views/, plots/, checkpoint/...).

    PATTERNS are shell globs on the names (default: everything). An interrupted download leaves NAME.part,
    which the next run continues with an HTTP Range request (from the API or a presigned S3 URL); files
    already present with the right size are skipped.
    """
    out = out or Path(job_id)
    results = []
    with farm_client(url, api_key) as client:
        chosen = select(list(client.iter_artifacts(job_id)), patterns, kinds)
        if not chosen:
            raise click.ClickException(f"job {job_id} has no artifact matching {' '.join(patterns) or '*'}")
        total = sum(artifact.size for artifact in chosen)
        with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc=f"download {job_id[:8]}",
                  file=sys.stderr, disable=not show_progress(progress), dynamic_ncols=True) as bar:
            for artifact in chosen:
                dest = local_path(out, artifact)
                if not force and dest.is_file() and dest.stat().st_size == artifact.size:
                    bar.update(artifact.size)
                    results.append({"name": artifact.name, "path": str(dest), "size": artifact.size,
                                    "status": "present"})
                    continue
                base = bar.n

                def advance(done: int, _total: int | None, base: int = base) -> None:
                    bar.update(base + done - bar.n)

                resumed_from = dest.with_name(dest.name + ".part")
                offset = resumed_from.stat().st_size if resume and resumed_from.is_file() else 0
                client.download(artifact, dest, resume=resume, on_progress=advance)
                bar.update(base + artifact.size - bar.n)
                results.append({"name": artifact.name, "path": str(dest), "size": artifact.size,
                                "status": "resumed" if offset else "downloaded", "resumed_at": offset})
    if as_json:
        echo_json(results)
        return
    for row in results:
        note = f" (resumed at byte {row['resumed_at']})" if row["status"] == "resumed" else ""
        note = " (already present)" if row["status"] == "present" else note
        click.echo(f"{row['path']}{note}")
