"""The LENS pipeline, embedded and in one process (`lens demo`, `lens pipeline`).

Stages, in order (paper sec. 3): scene -> NeRF-W -> density volume + virtual cameras ->
renders of the virtual views -> CoordiNet trained on real only and on real + LENS views,
with the same step budget, evaluated on the test split. Each stage writes under `out/`
and returns a StageRecord; the report lists them as markdown and JSON.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from lens_core.contact_sheet import contact_sheet, save_png
from lens_core.datasets import Scene, load_scene
from lens_core.datasets.nerfstudio import write_transforms_json
from lens_core.datasets.toyworld import make_scene, write_scene
from lens_core.lens.plan import LensPlan, plan_virtual_views, save_plan
from lens_core.lens.presets import lens_preset
from lens_core.nerf.config import NerfConfig
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.renderer import NerfRenderer, default_chunk_rays, iter_pose_query, scene_sigma_fn
from lens_core.nerf.train import Trainer
from lens_core.plots import RatioErrors, plot_error_vs_ratio
from lens_core.regress.config import backbone_overrides, regress_preset
from lens_core.regress.evaluate import plot_error_cdf
from lens_core.regress.train import train_regressor

SYNTHETIC_FOLDER = "lens_views"


@dataclass(frozen=True)
class PipelineConfig:
    """One pipeline run on any scene."""

    nerf_preset: str = "fast"
    """NeRF-W preset ("fast" for CPUs, "paper" for nerf_pl's defaults)."""
    nerf_seconds: float = 240.0
    """Wall-time budget of NeRF-W training."""
    nerf_downscale: int = 1
    """Train the NeRF on images shrunk by this factor."""
    lens_preset: str | None = None
    """LENS preset "outdoor" or "indoor"; None picks indoor for 7-Scenes, outdoor otherwise."""
    lens_overrides: dict = field(default_factory=dict)
    """Any LENS parameter by name (e.g. {"resolution": 32, "views_per_image": 2})."""
    render_chunk: int | None = None
    """Rays per rendering chunk (bounds memory); None: `default_chunk_rays(device)` (1024 on the CPU)."""
    render_scale: float = 1.0
    """Render the virtual views at this fraction of the training images' width and height."""
    regress_preset: str = "cpu"
    """CoordiNet preset ("cpu": 60x80 input, "paper": EfficientNet-b3 at 240x320)."""
    regress_backbone: str | None = None
    """Backbone override; None keeps the preset's (cpu: the ImageNet MobileNetV2)."""
    regress_epochs: int = 20
    """CoordiNet epochs, the same for real only and real + LENS."""
    regress_steps_per_epoch: int = 30
    """Mini-batches per epoch (fixed, so both regressors see as many images)."""
    seed: int = 0
    """Seed for every random step."""
    progress: bool | None = None
    """Progress bars: None shows them on a terminal only."""
    device: str | None = None
    """Torch device; None picks CUDA when present."""


@dataclass(frozen=True)
class StageRecord:
    """What one stage did."""

    name: str
    seconds: float
    outputs: dict[str, str] = field(default_factory=dict)
    numbers: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineReport:
    """All stages of one run."""

    stages: tuple[StageRecord, ...]
    out: Path

    def to_markdown(self) -> str:
        lines = ["# LENS pipeline report", "", "| stage | seconds | figures | outputs |", "|---|---|---|---|"]
        for s in self.stages:
            figures = ", ".join(f"{k} = {v:g}" for k, v in s.numbers.items())
            outputs = ", ".join(f"`{v}`" for v in s.outputs.values())
            lines.append(f"| {s.name} | {s.seconds:.1f} | {figures} | {outputs} |")
        return "\n".join(lines) + "\n"

    def write(self) -> Path:
        (self.out / "report.json").write_text(json.dumps([asdict(s) for s in self.stages], indent=2))
        path = self.out / "report.md"
        path.write_text(self.to_markdown())
        return path


def _timed(name: str, run: Callable[[], tuple[object, dict[str, str], dict[str, float]]]) -> tuple[object, StageRecord]:
    start = time.perf_counter()
    result, outputs, numbers = run()
    return result, StageRecord(name, time.perf_counter() - start, outputs, numbers)


def scene_stage(scene: Scene, out: Path, progress: bool | None) -> tuple[Scene, StageRecord]:
    """Write the scene to disk as nerfstudio json + PNGs, read it back, and draw a preview."""

    def run():
        folder = out / "scene"
        write_scene(scene, folder, progress=progress)
        loaded = load_scene(folder)
        train, test = loaded.indices("train"), loaded.indices("test")
        preview = [loaded.image(int(i)) for i in train[:: max(1, len(train) // 8)][:8]]
        preview += [loaded.image(int(i)) for i in test[:4]]
        sheet = save_png(contact_sheet(preview, columns=4), out / "scene_preview.png")
        outputs = {"scene": str(folder / "transforms.json"), "preview": str(sheet)}
        return loaded, outputs, {"train_frames": len(train), "test_frames": len(test)}

    return _timed("scene", run)


def nerf_stage(scene: Scene, out: Path, config: PipelineConfig) -> tuple[Trainer, StageRecord]:
    """Train NeRF-W on the training frames within the time budget; evaluate on held-out ones."""

    def run():
        base: NerfConfig = nerf_preset(config.nerf_preset)
        nerf_config = base.replace(
            train=dataclasses.replace(
                base.train, max_seconds=config.nerf_seconds, seed=config.seed, downscale=config.nerf_downscale
            )
        )
        trainer = Trainer(scene, nerf_config, out=out / "nerf", device=config.device, progress=config.progress)
        result = trainer.fit()
        numbers = {"steps": result.steps, "train_rays_per_s": round(result.rays_per_second, 1)}
        if result.eval is not None:
            numbers["test_psnr_db"] = round(result.eval.psnr_db, 2)
        return trainer, {"checkpoint": str(result.checkpoint)}, numbers

    return _timed("nerf", run)


def lens_stage(scene: Scene, trainer: Trainer, out: Path, config: PipelineConfig) -> tuple[LensPlan, StageRecord]:
    """Density volume from the NeRF's own density, then the virtual cameras (LENS sec. 3.2-3.4)."""

    def run():
        name = config.lens_preset or ("indoor" if _is_indoor(scene) else "outdoor")
        sigma_fn = scene_sigma_fn(trainer.model.eval(), trainer.bounds)
        plan = plan_virtual_views(scene, sigma_fn, lens_preset(name, **config.lens_overrides), seed=config.seed,
                                  progress=config.progress)
        files = save_plan(plan, out / "poses")
        outputs = {"pose_query": str(files.pose_query), "top_down": str(files.top_down_png)}
        numbers = {"virtual_cameras": len(plan.cameras), "dense_points": 0 if plan.volume is None else len(plan.volume)}
        return plan, outputs, numbers

    return _timed("lens", run)


def render_stage(plan: LensPlan, trainer: Trainer, out: Path, config: PipelineConfig) -> tuple[Path, StageRecord]:
    """Render every virtual view with the NeRF into a loadable synthetic dataset (transforms.json)."""

    def run():
        folder = out / SYNTHETIC_FOLDER
        chunk = config.render_chunk or default_chunk_rays(trainer.device)
        renderer = NerfRenderer(trainer.model, trainer.bounds, chunk=chunk, device=config.device)
        query = plan.query
        if config.render_scale != 1.0:
            sizes = [(max(1, round(k.width * config.render_scale)), max(1, round(k.height * config.render_scale)))
                     for k in query.intrinsics]
            query = dataclasses.replace(query, intrinsics=tuple(k.resized(w, h) for k, (w, h) in
                                                                zip(query.intrinsics, sizes, strict=True)))
        thumbnails = []
        with torch.no_grad():
            for k, (name, view) in enumerate(iter_pose_query(renderer, query, progress=bool(config.progress))):
                save_png(view.rgb, folder / name)
                if k < 16:
                    thumbnails.append(view.rgb)
        manifest = write_transforms_json(folder / "transforms.json", query.names, query.poses, query.intrinsics,
                                         metric_scale=query.metric_scale)
        sheet = save_png(contact_sheet(thumbnails, columns=4), out / "lens_views_preview.png")
        return manifest, {"dataset": str(manifest), "preview": str(sheet)}, {"views": len(query)}

    return _timed("render", run)


def regress_stage(scene: Scene, synthetic_dataset: Path, out: Path, config: PipelineConfig) -> tuple[dict, StageRecord]:
    """CoordiNet on real only, then on real + LENS views (LENS sec. 3.5), with equal budgets."""

    def run():
        base = regress_preset(config.regress_preset)
        model = backbone_overrides(base.model, config.regress_backbone, None)
        train = {"epochs": config.regress_epochs, "steps_per_epoch": config.regress_steps_per_epoch,
                 "seed": config.seed}
        regress_config = base.replace(model=model, train=train)
        synthetic = load_scene(synthetic_dataset)
        errors = {}
        for label, folder, extra in (("real", "regress_real", ()), ("real + LENS", "regress_lens", (synthetic,))):
            trained = train_regressor(scene, extra, regress_config, out / folder, device=config.device,
                                      progress=config.progress)
            errors[label] = trained.test_errors
        cdf = out / "error_cdf.png"
        plot_error_cdf(errors, path=cdf, title=f"{scene.name}: CoordiNet test errors")
        ratio = len(synthetic) / len(scene.indices("train"))
        by_ratio = out / "error_vs_ratio.png"
        plot_error_vs_ratio([RatioErrors(0.0, errors["real"], "real"), RatioErrors(ratio, errors["real + LENS"],
                                                                                 "real + LENS")],
                            path=by_ratio, title=f"{scene.name}: CoordiNet test error vs LENS views per real image")
        real, lens = errors["real"], errors["real + LENS"]
        numbers = {
            "real_median_m": round(real.median_translation_m, 3),
            "real_median_deg": round(real.median_rotation_deg, 2),
            "lens_median_m": round(lens.median_translation_m, 3),
            "lens_median_deg": round(lens.median_rotation_deg, 2),
            "translation_error_reduction": round(1 - lens.median_translation_m / real.median_translation_m, 3),
        }
        outputs = {"real": str(out / "regress_real"), "lens": str(out / "regress_lens"), "error_cdf": str(cdf),
                   "error_vs_ratio": str(by_ratio)}
        return errors, outputs, numbers

    return _timed("regress", run)


def run_pipeline(scene: Scene, out: Path, config: PipelineConfig) -> PipelineReport:
    """NeRF-W, virtual cameras, their renders and CoordiNet for `scene`; returns the written report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trainer, nerf_record = nerf_stage(scene, out, config)
    plan, lens_record = lens_stage(scene, trainer, out, config)
    dataset, render_record = render_stage(plan, trainer, out, config)
    _, regress_record = regress_stage(scene, dataset.parent, out, config)
    report = PipelineReport(stages=(nerf_record, lens_record, render_record, regress_record), out=out)
    report.write()
    return report


def _is_indoor(scene: Scene) -> bool:
    return scene.source_format == "7scenes"


@dataclass(frozen=True)
class DemoConfig:
    """The demo: a toy world run through every pipeline stage on CPU-sized presets."""

    out: Path = Path("demo_output")
    """Folder for every output."""
    world: str = "indoor"
    """Toy-world preset: "indoor" (3D room) or "outdoor" (2D plane)."""
    test_heading: str = "same"
    """Toy-world test loop: "same" (a second walk that looks the way the training walk looks nearby, as in
    7-Scenes) or "different" (other view directions: a harder test that LENS's copied orientations
    cannot cover)."""
    n_train: int = 40
    """Training frames (the biased video trajectory)."""
    n_test: int = 20
    """Test frames (a different path)."""
    width: int = 80
    """Image width in pixels."""
    height: int = 60
    """Image height in pixels."""
    pipeline: PipelineConfig = field(
        default_factory=lambda: PipelineConfig(
            nerf_seconds=240.0, lens_overrides={"resolution": 32, "views_per_image": 5.0}, render_scale=0.5
        )
    )
    """Pipeline settings sized for 15 minutes on 2 CPU cores: 5 virtual views per real image
    (the paper uses 10 indoors) rendered at half size (a CPU NeRF pays per ray), and a density
    grid of r_v = 32: B+ is only 1.1 m tall in the toy room, so the paper's r_v = 128 would
    query 28 M points."""


def run_demo(config: DemoConfig) -> PipelineReport:
    """Run the pipeline on a freshly generated toy world."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    seed = config.pipeline.seed
    world_scene = make_scene(config.world, n_train=config.n_train, n_test=config.n_test, width=config.width,
                             height=config.height, seed=seed, test_heading=config.test_heading)
    scene, scene_record = scene_stage(world_scene, out, config.pipeline.progress)
    pipeline_config = dataclasses.replace(config.pipeline, lens_preset=config.pipeline.lens_preset or config.world)
    pipeline = run_pipeline(scene, out, pipeline_config)
    report = PipelineReport(stages=(scene_record, *pipeline.stages), out=out)
    report.write()
    return report
