"""`lens localize CHECKPOINT IMAGE...`: camera poses, with their covariance, of image files.

CHECKPOINT is a CoordiNet checkpoint folder (`lens regress train`, run by torch) or an exported `.onnx`
model (`lens regress export`, run by ONNX Runtime without torch). IMAGE arguments are files, folders
(their image files, not recursive) or glob patterns. Poses are in the training scene's frame and metres
(lens_core.localizer); `--scene SCENE` adds each image's errors against the frame of SCENE's split with
the same file.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from lens_core.localizer import Localization, LocalizerError, localize_one, read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
GLOB_CHARACTERS = "*?["


@dataclass(frozen=True)
class FrameError:
    """An estimate's error against the ground-truth frame with the same image."""

    frame: str
    """The frame's image name in the scene."""
    translation_m: float
    """Distance between the camera centres, metres (scene units for a non-metric scene)."""
    rotation_deg: float
    """Angle of the relative rotation, degrees."""


def image_paths(arguments: tuple[str, ...]) -> list[Path]:
    """Files, folders (their image files, sorted) and glob patterns -> image paths, in order, without repeats."""
    paths: list[Path] = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise click.ClickException(f"{path}: folder holds no image files ({', '.join(IMAGE_SUFFIXES)})")
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        elif any(c in argument for c in GLOB_CHARACTERS):
            found = sorted(Path(p) for p in glob.glob(argument, recursive=True) if Path(p).is_file())
            if not found:
                raise click.ClickException(f"{argument}: no file matches this pattern")
            paths.extend(found)
        else:
            raise click.ClickException(f"{path}: no such file or folder")
    return list(dict.fromkeys(paths))


def load_runner(checkpoint: Path, threads: int):
    """OnnxLocalizer for a .onnx file, else TorchLocalizer for a checkpoint folder; ClickException if unreadable."""
    try:
        if checkpoint.suffix.lower() == ".onnx":
            from lens_core.localizer import OnnxLocalizer

            return OnnxLocalizer(checkpoint, threads=threads)
        try:
            import torch

            from lens_core.regress import RegressError
            from lens_core.regress.export import TorchLocalizer
        except ImportError as exc:
            raise click.ClickException(f"{checkpoint}: running a torch checkpoint needs the worker extra "
                                       f"(pip install 'lens-farm[worker]'), or export it to .onnx ({exc})") from None
        torch.set_num_threads(threads)
        try:
            return TorchLocalizer.from_checkpoint(checkpoint)
        except RegressError as exc:
            raise click.ClickException(str(exc)) from None
    except LocalizerError as exc:
        raise click.ClickException(str(exc)) from None


class FrameMatcher:
    """Finds the frame of a scene whose image is a given file: the same resolved path; for a file outside the
    scene's folder, the frame whose name shares the longest trailing run of path components with it (e.g.
    seq-02/frame-000000.color.png), if that names one frame only."""

    def __init__(self, scene) -> None:
        self.scene = scene
        root = scene.root if scene.root is not None and scene.root.is_dir() else None
        self.root = None if root is None else root.resolve()
        self.by_path = {} if root is None else {(root / name).resolve(): i for i, name in enumerate(scene.image_names)}
        self.parts = [Path(name).parts for name in scene.image_names]

    def find(self, path: Path) -> int | None:
        resolved = path.resolve()
        if self.by_path:
            if resolved in self.by_path:
                return self.by_path[resolved]
            if any(parent == self.root for parent in resolved.parents):
                return None  # a file inside the scene's folder that is no frame's image
        parts = resolved.parts
        best, best_length, tied = None, 0, False
        for i, name_parts in enumerate(self.parts):
            length = _common_suffix(parts, name_parts)
            if length > best_length:
                best, best_length, tied = i, length, False
            elif length == best_length and length > 0:
                tied = True
        return None if tied or best_length == 0 else best


def _common_suffix(a: tuple[str, ...], b: tuple[str, ...]) -> int:
    length = 0
    while length < min(len(a), len(b)) and a[-1 - length] == b[-1 - length]:
        length += 1
    return length


def frame_error(result: Localization, scene, index: int) -> FrameError:
    """Errors as `lens regress eval` computes them (lens_core.metrics.pose_errors), with the ground truth in
    metres like the estimate (scene units times metric_scale)."""
    from lens_core.metrics import pose_errors

    metres = 1.0 if scene.metric_scale is None else scene.metric_scale
    truth = np.array(scene.poses[index], dtype=np.float64)
    truth[:3, 3] *= metres
    errors = pose_errors(result.camera_to_world[None], truth[None])
    return FrameError(scene.image_names[index], float(errors.translation_m[0]), float(errors.rotation_deg[0]))


def load_truth(scene_path: Path, split: str):
    """The --scene scene (all its frames: images are matched against every frame, then the split checked)."""
    from lens_core.datasets import SceneError, load_scene

    try:
        scene = load_scene(scene_path)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    if split != "all" and len(scene.indices(split)) == 0:
        raise click.ClickException(f"scene {scene.name!r}: split {split!r} has no frames")
    return scene


def truth_for(matcher: FrameMatcher, path: Path, split: str) -> tuple[int | None, str | None]:
    """(frame index, None) for an image of a `split` frame, else (None, the warning saying why there is no error)."""
    scene = matcher.scene
    index = matcher.find(path)
    if index is None:
        return None, f"not an image of a frame of scene {scene.name!r}; no error reported"
    if split != "all" and scene.split[index] != split:
        return None, (f"is frame {scene.image_names[index]} of scene {scene.name!r}, in its {scene.split[index]} "
                      f"split, not {split}; no error reported")
    return index, None


def result_record(result: Localization, error: FrameError | None) -> dict[str, Any]:
    record = result.to_dict()
    record["error"] = None if error is None else {
        "frame": error.frame, "translation_m": error.translation_m, "rotation_deg": error.rotation_deg}
    return record


def summary(results: list[Localization], errors: list[FrameError | None]) -> dict[str, Any]:
    matched = [e for e in errors if e is not None]
    return {
        "images": len(results),
        "median_seconds": statistics.median(r.seconds for r in results),
        "frames_matched": len(matched),
        "median_translation_m": statistics.median(e.translation_m for e in matched) if matched else None,
        "median_rotation_deg": statistics.median(e.rotation_deg for e in matched) if matched else None,
    }


def csv_text(results: list[Localization], errors: list[FrameError | None]) -> str:
    """One row per image: pose, quaternion both ways, the 36 covariance entries row-major (ROS's float64[36])."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["name", "x", "y", "z", "qw", "qx", "qy", "qz", "qx_ros", "qy_ros", "qz_ros", "qw_ros",
                     *(f"covariance_{i}" for i in range(36)), "seconds", "frame", "translation_error_m",
                     "rotation_error_deg", "warnings"])
    for result, error in zip(results, errors, strict=True):
        writer.writerow([
            result.name, *(f"{v:.9g}" for v in result.position), *(f"{v:.9g}" for v in result.quaternion_wxyz),
            *(f"{v:.9g}" for v in result.quaternion_xyzw), *(f"{v:.9g}" for v in np.ravel(result.covariance)),
            f"{result.seconds:.6f}", "" if error is None else error.frame,
            "" if error is None else f"{error.translation_m:.9g}", "" if error is None else f"{error.rotation_deg:.9g}",
            " | ".join(result.warnings),
        ])
    return out.getvalue()


def text_block(result: Localization, error: FrameError | None, unit: str) -> str:
    std = np.sqrt(np.diag(result.covariance))  # (6,)
    pose = result.camera_to_world
    lines = [
        f"{result.name}  ({result.seconds * 1e3:.1f} ms)",
        "  position       " + "  ".join(f"{a}={v:+.4f}" for a, v in zip("xyz", result.position, strict=True))
        + f" {unit}",
        "  quaternion     w x y z = " + " ".join(f"{v:+.5f}" for v in result.quaternion_wxyz)
        + "   (x y z w = " + " ".join(f"{v:+.5f}" for v in result.quaternion_xyzw) + ")",
        "  std dev        " + "  ".join(f"{a}={v:.4f}" for a, v in zip("xyz", std[:3], strict=True)) + f" {unit}   "
        + "  ".join(f"rot {a}={np.degrees(v):.2f}" for a, v in zip("xyz", std[3:], strict=True)) + " deg",
        "  camera_to_world",
        *("    [" + " ".join(f"{v:+.5f}" for v in row) + "]" for row in pose),
    ]
    if error is not None:
        lines.append(f"  error          {error.translation_m:.4f} {unit}, {error.rotation_deg:.2f} deg "
                     f"(frame {error.frame})")
    lines.extend(f"  warning: {warning}" for warning in result.warnings)
    return "\n".join(lines)


@click.command("localize")
@click.argument("checkpoint", type=click.Path(exists=True, path_type=Path))
@click.argument("images", nargs=-1, required=True)
@click.option("--scene", "scene_path", type=click.Path(exists=True, path_type=Path), default=None,
              help="Also report each image's errors against the frame of this scene with the same image file.")
@click.option("--split", type=click.Choice(["train", "val", "test", "all"]), default="test", show_default=True,
              help="Frames of --scene to match images against.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document.")
@click.option("--csv", "as_csv", is_flag=True, help="Print CSV, one row per image (covariance as 36 columns).")
@click.option("--threads", type=click.IntRange(1, 256), default=1, show_default=True,
              help="CPU threads for the network.")
def localize(checkpoint: Path, images: tuple[str, ...], scene_path: Path | None, split: str, as_json: bool,
             as_csv: bool, threads: int) -> None:
    """Estimate the camera pose (with its 6x6 covariance) of each IMAGE (files, folders or globs) with the
    CoordiNet CHECKPOINT (a `lens regress train` folder, or a `.onnx` from `lens regress export`)."""
    if as_json and as_csv:
        raise click.UsageError("--json and --csv exclude each other")
    paths = image_paths(images)
    scene = None if scene_path is None else load_truth(scene_path, split)
    runner = load_runner(checkpoint, threads)
    matcher = None if scene is None else FrameMatcher(scene)
    results, errors = [], []
    for path in paths:
        try:
            result = localize_one(runner, read_image(path), str(path))
        except LocalizerError as exc:
            raise click.ClickException(str(exc)) from None
        index, warning = (None, None) if matcher is None else truth_for(matcher, path, split)
        if warning is not None:
            result = Localization(result.name, result.position, result.quaternion_wxyz, result.covariance,
                                  result.seconds, (*result.warnings, warning))
        results.append(result)
        errors.append(None if index is None else frame_error(result, scene, index))
    unit = runner.metadata.position_unit
    if as_csv:
        click.echo(csv_text(results, errors), nl=False)
    elif as_json:
        click.echo(json.dumps({
            "model": {"path": str(checkpoint), "runtime": type(runner).__name__,
                      "scene_id": runner.metadata.scene_id, "input_size": list(runner.input_size),
                      "position_unit": unit},
            "results": [result_record(r, e) for r, e in zip(results, errors, strict=True)],
            "summary": summary(results, errors),
        }, indent=2))
    else:
        for result, error in zip(results, errors, strict=True):
            click.echo(text_block(result, error, unit))
        stats = summary(results, errors)
        line = f"{stats['images']} image(s), median {stats['median_seconds'] * 1e3:.1f} ms per image"
        if scene is not None:
            line += (f"; {stats['frames_matched']} matched {split} frame(s)" if stats["frames_matched"] else
                     f"; no image matched a {split} frame")
            if stats["frames_matched"]:
                line += f", median error {stats['median_translation_m']:.4f} {unit}, " \
                        f"{stats['median_rotation_deg']:.2f} deg"
        click.echo(line)
    if as_json or as_csv:  # the text blocks show them already
        for result in results:
            for warning in result.warnings:
                click.echo(f"warning: {result.name}: {warning}", err=True)
