"""`lens regress train|eval|export`: fit the CoordiNet pose regressor on real + synthetic views, measure, export."""

from __future__ import annotations

import json
from pathlib import Path

import click

from lens_core.datasets import Scene, SceneError, load_scene

BACKBONE_CHOICES = ("efficientnet_b0", "efficientnet_b1", "efficientnet_b2", "efficientnet_b3", "efficientnet_lite0",
                    "mobilenet_v2", "mobilenet_v3_small")
"""lens_core.regress.config.BACKBONES, spelt out so the CLI starts without importing torch."""


def _scene(path: Path) -> Scene:
    try:
        return load_scene(path)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None


def _progress_option(function):
    return click.option("--progress/--no-progress", default=None,
                        help="Progress bar [default: only on a terminal].")(function)


@click.group("regress")
def regress() -> None:
    """Train and evaluate the CoordiNet camera pose regressor (LENS sec. 3.5)."""


@regress.command("train")
@click.argument("real_scene", type=click.Path(exists=True, path_type=Path))
@click.option("--synthetic", "synthetic_paths", multiple=True, type=click.Path(exists=True, path_type=Path),
              help="A scene of rendered views in the real scene's frame (e.g. a folder with transforms.json); "
                   "repeatable. All its frames are used for training.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Checkpoint folder (regress.safetensors, regress.json, error_cdf.png).")
@click.option("--preset", type=click.Choice(["paper", "cpu"]), default=None,
              help="Settings to start from [default: paper on CUDA, else cpu].")
@click.option("--backbone", type=click.Choice(BACKBONE_CHOICES), default=None,
              help="Feature extractor [default: the preset's].")
@click.option("--pretrained/--random-init", default=None,
              help="Start the backbone from ImageNet weights (mobilenet_v2, efficientnet_lite0; `make weights` "
                   "fetches them) "
                   "[default: the preset's where the backbone has them].")
@click.option("--backbone-weights", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Local .safetensors or torchvision .pth weights for the backbone (nothing is downloaded).")
@click.option("--image-size", default=None, metavar="HxW", help="Network input size, e.g. 120x160.")
@click.option("--epochs", type=int, default=None, help="Training epochs [default: the preset's].")
@click.option("--batch-size", type=int, default=None, help="Images per mini-batch.")
@click.option("--lr", type=float, default=None, help="Initial learning rate (cosine decay to lr_final).")
@click.option("--real-probability", type=float, default=None,
              help="Chance that a batch element is real [default: real / (real + synthetic)].")
@click.option("--fixed-ratio", is_flag=True, help="Exactly round(p * batch) real images in every batch.")
@click.option("--max-seconds", type=float, default=None,
              help="End after the epoch that brings the training time to this many seconds.")
@click.option("--seed", type=int, default=None, help="Seed of initialisation, mixing and augmentation.")
@click.option("--resume", is_flag=True, help="Continue the checkpoint in --out.")
@click.option("--device", default=None, help="torch device [default: cuda when present, else cpu].")
@_progress_option
def train(real_scene: Path, synthetic_paths: tuple[Path, ...], out_dir: Path, preset: str | None,
          backbone: str | None, pretrained: bool | None, backbone_weights: Path | None, image_size: str | None,
          epochs: int | None, batch_size: int | None, lr: float | None, real_probability: float | None,
          fixed_ratio: bool, max_seconds: float | None, seed: int | None, resume: bool, device: str | None,
          progress: bool | None) -> None:
    """Train CoordiNet on REAL_SCENE's train frames plus the --synthetic scenes; evaluate on its test frames."""
    import torch

    from lens_core.regress import RegressError, parse_image_size, read_checkpoint, regress_preset, train_regressor
    from lens_core.regress.checkpoint import has_checkpoint
    from lens_core.regress.config import backbone_overrides

    model: dict = {}
    if image_size is not None:
        try:
            model["image_height"], model["image_width"] = parse_image_size(image_size)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--image-size") from None
    training = {"epochs": epochs, "batch_size": batch_size, "lr": lr, "real_probability": real_probability,
                "seed": seed, "fixed_ratio": fixed_ratio or None, "max_seconds": max_seconds}
    try:
        if resume and has_checkpoint(out_dir) and preset is None:
            base = read_checkpoint(out_dir).config
        else:
            base = regress_preset(preset or ("paper" if torch.cuda.is_available() else "cpu"))
        if backbone is not None or pretrained is not None:
            model.update(backbone_overrides(base.model, backbone, pretrained))
        config = base.replace(model={k: v for k, v in model.items() if v is not None},
                              train={k: v for k, v in training.items() if v is not None})
        real = _scene(real_scene)
        synthetic = [_scene(path) for path in synthetic_paths]
        result = train_regressor(real, synthetic, config, out_dir, resume=resume, backbone_weights=backbone_weights,
                                 device=device, progress=progress, log=lambda m: click.echo(m, err=True))
    except (RegressError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    last = result.history[-1] if result.history else None
    summary = {
        "checkpoint": str(result.folder),
        "epochs": result.epoch,
        "backbone": result.config.model.backbone,
        "image_size": list(result.config.model.image_size),
        "final_loss": None if last is None else last.loss,
        "images_per_s": None if last is None else last.images_per_s,
        "median_translation_m": None if result.test_errors is None else result.test_errors.median_translation_m,
        "median_rotation_deg": None if result.test_errors is None else result.test_errors.median_rotation_deg,
    }
    click.echo(json.dumps(summary, indent=2))


@regress.command("eval")
@click.argument("checkpoint", type=click.Path(exists=True, path_type=Path))
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("--split", type=click.Choice(["train", "val", "test", "all"]), default="test", show_default=True,
              help="Frames of SCENE to localize.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the translation / rotation error CDF here (PNG).")
@click.option("--batch-size", type=int, default=32, show_default=True, help="Images per forward pass.")
@click.option("--device", default=None, help="torch device [default: cuda when present, else cpu].")
@_progress_option
def evaluate_command(checkpoint: Path, scene_path: Path, split: str, plot_path: Path | None, batch_size: int,
                     device: str | None, progress: bool | None) -> None:
    """Localize SCENE's frames with the CoordiNet CHECKPOINT; print median errors (metres, degrees)."""
    from lens_core.regress import RegressError, evaluate, load_regressor, plot_error_cdf
    from lens_core.regress.model import default_device

    scene = _scene(scene_path)
    try:
        regressor = load_regressor(checkpoint, device or default_device())
        errors = evaluate(regressor, scene, None if split == "all" else split, batch_size, progress)
    except RegressError as exc:
        raise click.ClickException(str(exc)) from None
    unit = "m" if scene.metric_scale is not None else "units"
    if plot_path is not None:
        plot_error_cdf(errors, plot_path, title=f"{scene.name} ({split})", translation_unit=unit)
    click.echo(json.dumps({
        "scene": scene.name,
        "split": split,
        "frames": int(errors.translation_m.size),
        "metric": scene.metric_scale is not None,
        "median_translation_m": errors.median_translation_m,
        "median_rotation_deg": errors.median_rotation_deg,
        "mean_translation_m": float(errors.translation_m.mean()),
        "mean_rotation_deg": float(errors.rotation_deg.mean()),
        "plot": None if plot_path is None else str(plot_path),
    }, indent=2))



@regress.command("export")
@click.argument("checkpoint", type=click.Path(exists=True, path_type=Path))
@click.option("--format", "export_format", type=click.Choice(["onnx", "torchscript"]), default="onnx",
              show_default=True, help="ONNX (for ONNX Runtime, no torch needed) or TorchScript.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="File to write [default: regressor.onnx / regressor.pt in the checkpoint folder].")
@click.option("--scene-id", default=None, help="Training scene recorded in the metadata [default: the checkpoint's].")
def export_command(checkpoint: Path, export_format: str, out_path: Path | None, scene_id: str | None) -> None:
    """Write the CoordiNet CHECKPOINT as a self-describing model: input `image` (N, 3, H, W) RGB in [0, 1];
    outputs `position`, `quaternion` (w first) and `covariance` (6x6, ROS PoseWithCovariance order) in the
    scene's frame and metres; input size, normalisation, scene id and metrics as metadata."""
    import time

    from lens_core.regress import RegressError, read_checkpoint
    from lens_core.regress.export import export_model

    start = time.perf_counter()
    try:
        folder = read_checkpoint(checkpoint).folder
        out = out_path or folder / ("regressor.onnx" if export_format == "onnx" else "regressor.pt")
        written = export_model(folder, out, export_format, scene_id)
    except RegressError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{out_path or folder}: cannot write: {exc.strerror or exc}") from None
    click.echo(json.dumps({"out": str(written), "format": export_format, "bytes": written.stat().st_size,
                           "seconds": round(time.perf_counter() - start, 3)}, indent=2))
