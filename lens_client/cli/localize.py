"""`lens farm localize`: camera poses of images from a farm job's exported regressor, over HTTP."""

from __future__ import annotations

import csv
import glob
import io
import math
from pathlib import Path

import click

from lens_client import Localization, LocalizedImage
from lens_client.cli.common import api_options, echo_json, farm_client, table

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
CSV_COLUMNS = ("name", "x", "y", "z", "qw", "qx", "qy", "qz", "var_x", "var_y", "var_z", "var_rot_x", "var_rot_y",
               "var_rot_z", "seconds", "warnings")
"""--csv columns: position, quaternion (w first) and the covariance's diagonal (m^2, rad^2)."""


def image_files(sources: tuple[str, ...]) -> list[Path]:
    """The image files named by SOURCES: files as given, folders' images (recursively, sorted), shell globs
    (for patterns the shell did not expand, e.g. quoted)."""
    found: list[Path] = []
    for source in sources:
        path = Path(source)
        if path.is_dir():
            inside = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not inside:
                raise click.BadParameter(f"{source}: the folder holds no {'/'.join(IMAGE_SUFFIXES)} image",
                                         param_hint="IMAGES")
            found += inside
        elif path.is_file():
            found.append(path)
        elif glob.has_magic(source):
            matches = sorted(Path(match) for match in glob.glob(source, recursive=True) if Path(match).is_file())
            if not matches:
                raise click.BadParameter(f"{source}: no file matches", param_hint="IMAGES")
            found += matches
        else:
            raise click.BadParameter(f"{source}: no such file or folder", param_hint="IMAGES")
    return found


def _std(image: LocalizedImage) -> tuple[float, float]:
    """Root-mean-square translation standard deviation (m) and rotation standard deviation (deg)."""
    translation = math.sqrt(sum(image.covariance[i][i] for i in range(3)) / 3)
    rotation = math.degrees(math.sqrt(sum(image.covariance[i][i] for i in range(3, 6)) / 3))
    return translation, rotation


def text_report(result: Localization, names: list[str]) -> str:
    """One row per image, named by `names` (the paths as given: the API knows only the file names)."""
    rows = []
    for name, image in zip(names, result.images, strict=True):
        sigma_t, sigma_r = _std(image)
        rows.append((name, *(f"{v:.4f}" for v in image.position), *(f"{v:.4f}" for v in image.quaternion_wxyz),
                     f"{sigma_t:.3f}", f"{sigma_r:.2f}", f"{1000 * image.seconds:.1f}"))
    header = ("IMAGE", "X", "Y", "Z", "QW", "QX", "QY", "QZ", "SIGMA_T_M", "SIGMA_R_DEG", "MS")
    return table(rows, header)


def csv_report(result: Localization, names: list[str]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for name, image in zip(names, result.images, strict=True):
        writer.writerow([name, *image.position, *image.quaternion_wxyz,
                         *(image.covariance[i][i] for i in range(6)), image.seconds, "; ".join(image.warnings)])
    return out.getvalue()


@click.command()
@click.argument("job_id")
@click.argument("images", nargs=-1, required=True)
@click.option("--csv", "as_csv", is_flag=True, help="Print CSV (position, quaternion, covariance diagonal).")
@click.option("--batch", type=click.IntRange(1, 1024), default=64, show_default=True,
              help="Images per request (the server accepts LENS_LOCALIZE_MAX_IMAGES, 64 by default).")
@api_options
def localize(job_id: str, images: tuple[str, ...], as_csv: bool, batch: int, url: str, api_key: str | None,
             as_json: bool) -> None:
    """Camera poses of IMAGES from the regressor of JOB_ID (a train_regressor or pipeline job), run on the farm.

    IMAGES are files, folders (their PNG / JPEG / WebP / BMP images) or quoted globs ('frames/*.png'). Each
    answer is the camera-to-world pose in the training scene's frame and metres (OpenCV axes): the position,
    the quaternion w-first, and the uncertainty as standard deviations (SIGMA_T_M: RMS over x, y, z;
    SIGMA_R_DEG: RMS over the three rotation axes). --json prints the API's answer (with x-y-z-w quaternions,
    the 4x4 matrix and the 6x6 covariance in the ROS PoseWithCovariance layout); --csv one row per image.
    """
    if as_csv and as_json:
        raise click.UsageError("give --json or --csv, not both")
    files = image_files(images)
    with farm_client(url, api_key) as client:
        result = client.localize(job_id, *files, batch=batch)
    if as_json:
        echo_json(result)
        return
    names = [str(path) for path in files]
    if as_csv:
        click.echo(csv_report(result, names), nl=False)
    else:
        click.echo(text_report(result, names))
    for name, image in zip(names, result.images, strict=True):
        for warning in image.warnings:
            click.echo(f"warning: {name}: {warning}", err=True)
    if not as_csv:
        click.echo(f"{len(result.images)} images localized by {result.model.key} "
                   f"({result.model.input_width}x{result.model.input_height} input) in {result.seconds:.3f} s",
                   err=True)
