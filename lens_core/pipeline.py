"""The LENS pipeline, embedded and in one process (`lens demo`, `lens pipeline`).

Stages, in order (paper sec. 3): scene -> NeRF-W -> density volume + virtual cameras ->
renders of the virtual views -> CoordiNet trained on real only and on real + LENS views,
with the same step budget, evaluated on the test split. Each stage writes under `out/`
and returns a StageRecord; the report lists them as markdown and JSON. This is the in-process executor of the
stage graph (lens_core.stage_graph): each stage calls its function in lens_core.stage_functions, the same one the
farm's Celery task of that stage calls.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lens_core.config_checks import require_positive
from lens_core.contact_sheet import contact_sheet
from lens_core.datasets import Scene, load_scene
from lens_core.datasets.nerfstudio import write_transforms_json
from lens_core.datasets.toyworld import make_scene, write_scene
from lens_core.events import EVENTS_FILE, EventLog, ProgressFn, output_items
from lens_core.lens.active import ActivePlacementConfig, round_sizes
from lens_core.lens.plan import LensPlan
from lens_core.lens.presets import lens_preset
from lens_core.lens.virtual_cameras import virtual_camera_count
from lens_core.nerf.config import NerfConfig
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.density_grid import stored_density_grid
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer, default_chunk_rays
from lens_core.regress.config import RegressConfig, backbone_overrides, regress_preset
from lens_core.regress.evaluate import plot_error_cdf
from lens_core.regress.weights import ensure_pretrained_weights
from lens_core.stage_functions import (
    active_poses_stage,
    poses_stage,
    render_views_stage,
    train_nerf_stage,
    train_regressor_stage,
)
from lens_core.stage_graph import PIPELINE, SCENE_STAGE
from lens_pictures.png import save_png
from lens_pictures.ratio_plot import RatioErrors, plot_error_vs_ratio

SYNTHETIC_FOLDER = "lens_views"
PLACEMENTS = ("uniform", "active")
EVENT_STAGES = {stage.step: stage.name for stage in (SCENE_STAGE, *PIPELINE)}
"""Stage names in events.jsonl by embedded step: the pipeline's stages (lens_core.stage_graph), which the farm's
pipeline job walks too, so one reader follows a farm job and an embedded run alike."""


@dataclass(frozen=True)
class PipelineConfig:
    """One pipeline run on any scene. Every budget is in steps, so a run trains as much on a loaded
    machine as on a quiet one and, seeded, ends with the same figures; wall time is only an upper bound."""

    nerf_preset: str = "fast"
    """NeRF-W preset ("fast" for CPUs, "paper" for nerf_pl's defaults)."""
    nerf_steps: int = 1500
    """NeRF-W optimiser steps: the budget (about 10 minutes of the fast preset on 2 quiet CPU cores)."""
    nerf_max_minutes: float | None = None
    """Upper bound on NeRF-W training wall time: stop early when reached (the report then shows fewer
    steps than nerf_steps); None: no bound."""
    nerf_downscale: int = 1
    """Train the NeRF on images shrunk by this factor."""
    lens_preset: str | None = None
    """LENS preset "outdoor" or "indoor"; None picks indoor for 7-Scenes, outdoor otherwise."""
    lens_overrides: dict = field(default_factory=dict)
    """Any LENS parameter by name (e.g. {"resolution": 32, "views_per_image": 2})."""
    render_chunk: int | None = None
    """Rays per rendering chunk (bounds memory); None: `default_chunk_rays(device)` (1024 on the CPU)."""
    render_size: tuple[int, int] | None = None
    """(height, width) of the rendered virtual views; None (and no render_scale): the regressor's input
    size, which is all the regressor reads (a larger render is resized down before training)."""
    render_scale: float | None = None
    """Render at this fraction of the training images' width and height instead (not with render_size)."""
    regress_preset: str = "cpu"
    """CoordiNet preset ("cpu": ImageNet MobileNetV2 at 60x80, "paper": EfficientNet-b3 at 240x320)."""
    regress_backbone: str | None = None
    """Backbone override; None keeps the preset's (cpu: the ImageNet MobileNetV2)."""
    regress_epochs: int = 20
    """CoordiNet epochs, the same for real only and real + LENS."""
    regress_steps_per_epoch: int = 30
    """Mini-batches per epoch (fixed, so both regressors take epochs x this many steps and see as many images)."""
    placement: str = "uniform"
    """Virtual camera placement: "uniform" (the paper's grid, LENS sec. 3.3) or "active" (in rounds, where the
    regressor is least sure: lens_core.lens.active)."""
    active: ActivePlacementConfig = field(default_factory=ActivePlacementConfig)
    """Rounds, pool and score of the "active" placement (its scorers train regress_steps each unless
    active.scorer_steps says otherwise)."""
    seed: int = 0
    """Seed for every random step."""
    progress: bool | None = None
    """Progress bars: None shows them on a terminal only."""
    device: str | None = None
    """Torch device; None picks CUDA when present."""

    def __post_init__(self) -> None:
        require_positive(self, "nerf_steps", "nerf_downscale", "regress_epochs", "regress_steps_per_epoch")
        if self.nerf_max_minutes is not None and not self.nerf_max_minutes > 0:
            raise ValueError(f"nerf_max_minutes: must be positive or None, got {self.nerf_max_minutes}")
        if self.render_size is not None:
            object.__setattr__(self, "render_size", tuple(int(v) for v in self.render_size))
            if len(self.render_size) != 2 or min(self.render_size) <= 0:
                raise ValueError(f"render_size: expected (height, width), both positive, got {self.render_size}")
            if self.render_scale is not None:
                raise ValueError("render_size and render_scale: give one of them, not both")
        if self.render_scale is not None and not self.render_scale > 0:
            raise ValueError(f"render_scale: must be positive or None, got {self.render_scale}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement: must be one of {', '.join(PLACEMENTS)}, got {self.placement!r}")

    @property
    def regress_steps(self) -> int:
        """Optimiser steps of each of the two regressors."""
        return self.regress_epochs * self.regress_steps_per_epoch

    def nerf_config(self) -> NerfConfig:
        """The NeRF-W config of this run: the preset with the step budget, bound, seed and downscale."""
        base: NerfConfig = nerf_preset(self.nerf_preset)
        bound = None if self.nerf_max_minutes is None else 60.0 * self.nerf_max_minutes
        return base.replace(train=dataclasses.replace(base.train, iterations=self.nerf_steps, max_seconds=bound,
                                                      seed=self.seed, downscale=self.nerf_downscale))

    def regress_config(self) -> RegressConfig:
        """The CoordiNet config of both regressors: the preset with the step budget and seed."""
        base = regress_preset(self.regress_preset)
        train = {"epochs": self.regress_epochs, "steps_per_epoch": self.regress_steps_per_epoch, "seed": self.seed,
                 "max_seconds": None}
        return base.replace(model=backbone_overrides(base.model, self.regress_backbone, None), train=train)


@dataclass(frozen=True)
class StageSpeeds:
    """Throughputs the plan's time estimate assumes."""

    nerf_seconds_per_step: float
    """Wall seconds per NeRF-W optimiser step."""
    render_rays_per_second: float
    """Rays rendered per second."""
    regress_images_per_second: float
    """CoordiNet training images per second at the plan's input size."""


REFERENCE_INPUT_PIXELS = 60 * 80
"""Input size at which the regressor speeds below were measured."""


def reference_speeds(nerf_preset_name: str, backbone: str, input_pixels: int) -> StageSpeeds:
    """Speeds measured on the 2-core development machine, quiet, one process: the fast NeRF-W preset trained
    601 steps in 245 s and rendered 4,000 rays/s in `lens demo`; the paper preset 290 train (1,024-ray steps)
    and 820 render rays/s (DESIGN.md); CoordiNet images/s at 60x80 from bench/pretrained.py (mobilenet_v2)
    and the demo (mobilenet_v3_small), EfficientNets from DESIGN.md's 120x160 figures times 4. Regressor
    speed scales with 1 / input pixels."""
    fast = nerf_preset_name in ("fast", "cpu")
    nerf_step = 245.0 / 601 if fast else 1024 / 290
    render = 4000.0 if fast else 820.0
    at_reference = {"mobilenet_v2": 110.0, "mobilenet_v3_small": 186.0, "efficientnet_b0": 148.0,
                    "efficientnet_b1": 100.0, "efficientnet_b2": 90.0, "efficientnet_b3": 76.0}[backbone]
    return StageSpeeds(nerf_step, render, at_reference * REFERENCE_INPUT_PIXELS / input_pixels)


@dataclass(frozen=True)
class PipelinePlan:
    """What a run will do, worked out before it starts: views, sizes, steps and a time estimate."""

    scene: str
    train_frames: int
    test_frames: int
    nerf_preset: str
    nerf_steps: int
    nerf_image_size: tuple[int, int]
    """(height, width) the NeRF trains on (the first training image after downscale)."""
    nerf_max_minutes: float | None
    virtual_views: int
    """Views LENS is asked for (views_per_image x train frames); fewer only if the pruned grid runs out."""
    render_size: tuple[int, int]
    """(height, width) of every rendered view."""
    regress_backbone: str
    regress_pretrained: bool
    regress_input_size: tuple[int, int]
    regress_batch_size: int
    regress_steps: int
    """Steps of each regressor; two are trained (real only, real + LENS)."""
    speeds: StageSpeeds
    """Throughputs the estimate assumes."""
    placement: str = "uniform"
    """"uniform" or "active"."""
    scorer_regressors: int = 0
    """Active placement: scoring regressors trained over its rounds (rounds - 1, times the ensemble size)."""
    scorer_steps: int = 0
    """Steps of each scoring regressor."""
    score_rays: int = 0
    """Active placement: rays of the cheap renders its rounds score (every free candidate, every round)."""

    @property
    def render_rays(self) -> int:
        return self.virtual_views * self.render_size[0] * self.render_size[1]

    @property
    def estimate_seconds(self) -> dict[str, float]:
        """Per stage and in total; the scene writing and the LENS grid (seconds) are left out."""
        stages = {
            "nerf": self.nerf_steps * self.speeds.nerf_seconds_per_step,
            "render": (self.render_rays + self.score_rays) / self.speeds.render_rays_per_second,
            "regress": (2 * self.regress_steps + self.scorer_regressors * self.scorer_steps) * self.regress_batch_size
            / self.speeds.regress_images_per_second,
        }
        if self.nerf_max_minutes is not None:
            stages["nerf"] = min(stages["nerf"], 60.0 * self.nerf_max_minutes)
        return {**stages, "total": sum(stages.values())}

    def to_dict(self) -> dict:
        return {**asdict(self), "render_rays": self.render_rays,
                "estimate_seconds": {k: round(v, 1) for k, v in self.estimate_seconds.items()}}

    def to_text(self) -> str:
        estimate = self.estimate_seconds
        bound = "" if self.nerf_max_minutes is None else f", stopping early after {self.nerf_max_minutes:g} min"
        init = "ImageNet" if self.regress_pretrained else "random"
        lines = [
            f"plan for {self.scene}: {self.train_frames} training and {self.test_frames} test frames",
            f"  NeRF-W   {self.nerf_preset} preset, {self.nerf_steps} steps on {_size(self.nerf_image_size)} "
            f"images{bound}: about {_minutes(estimate['nerf'])}",
            f"  LENS     {self.virtual_views} virtual views rendered at {_size(self.render_size)} "
            f"({self.render_rays:,} rays): about {_minutes(estimate['render'])}",
        ]
        if self.placement == "active":
            lines.append(f"  active   placed in rounds: {self.scorer_regressors} scoring regressor(s) of "
                         f"{self.scorer_steps} steps, {self.score_rays:,} rays of cheap candidate renders "
                         "(in the estimates above)")
        lines += [
            f"  CoordiNet 2 x {self.regress_steps} steps of {self.regress_batch_size} images, {self.regress_backbone} "
            f"({init} weights) at {_size(self.regress_input_size)}: about {_minutes(estimate['regress'])}",
            f"  total    about {_minutes(estimate['total'])} on 2 quiet CPU cores (a loaded machine takes longer "
            "but trains the same steps)",
        ]
        return "\n".join(lines)


def plan_pipeline(scene: Scene, config: PipelineConfig, speeds: StageSpeeds | None = None) -> PipelinePlan:
    """The plan of `run_pipeline(scene, out, config)`; speeds: None uses `reference_speeds`."""
    train = scene.indices("train")
    if len(train) == 0:
        raise ValueError(f"scene {scene.name!r}: no training frames")
    first = scene.intrinsics[int(train[0])]
    nerf_size = (first.height // config.nerf_downscale, first.width // config.nerf_downscale)
    regress = config.regress_config()
    lens = lens_preset(_lens_preset_name(scene, config), **config.lens_overrides)
    views = virtual_camera_count(len(train), lens.cameras.views_per_image)
    if config.render_size is not None:
        render_size = config.render_size
    elif config.render_scale is not None:
        scale = config.render_scale
        render_size = (max(1, round(first.height * scale)), max(1, round(first.width * scale)))
    else:
        render_size = regress.model.image_size
    if speeds is None:
        speeds = reference_speeds(config.nerf_preset, regress.model.backbone,
                                  regress.model.image_height * regress.model.image_width)
    active = {}
    if config.placement == "active":
        sizes = round_sizes(views, config.active)
        pool = max(views, int(np.ceil(config.active.pool_factor * views)))
        score_pixels = (max(1, round(render_size[0] * config.active.score_scale))
                        * max(1, round(render_size[1] * config.active.score_scale)))
        members = config.active.ensemble_size if config.active.score == "ensemble" else 1
        active = {"placement": "active", "scorer_regressors": (len(sizes) - 1) * members,
                  "scorer_steps": config.active.scorer_steps or config.regress_steps,
                  "score_rays": sum(pool - sum(sizes[:r]) for r in range(1, len(sizes))) * score_pixels}
    return PipelinePlan(
        scene=scene.name, train_frames=len(train), test_frames=len(scene.indices("test")),
        nerf_preset=config.nerf_preset, nerf_steps=config.nerf_steps, nerf_image_size=nerf_size,
        nerf_max_minutes=config.nerf_max_minutes, virtual_views=views, render_size=tuple(render_size),
        regress_backbone=regress.model.backbone, regress_pretrained=regress.model.pretrained,
        regress_input_size=regress.model.image_size, regress_batch_size=regress.train.batch_size,
        regress_steps=config.regress_steps, speeds=speeds, **active,
    )


def _size(size: tuple[int, int]) -> str:
    return f"{size[1]}x{size[0]}"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


@dataclass(frozen=True, eq=False)
class RenderedImage:
    """A view rendered before the render stage (only its colour is written)."""

    rgb: np.ndarray
    """(H, W, 3) float32 in [0, 1]."""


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


def nerf_stage(scene: Scene, out: Path, config: PipelineConfig,
               on_progress: ProgressFn | None = None) -> tuple[Trainer, StageRecord]:
    """Train NeRF-W on the training frames for the step budget (or until the wall-time bound); evaluate on
    held-out ones (the stage function `train_nerf_stage`, which the farm's nerf_train runs too)."""

    def run():
        staged = train_nerf_stage(scene, config.nerf_config(), out / "nerf", device=config.device,
                                  progress=config.progress, on_progress=on_progress)
        trainer, result = staged.trainer, staged.result
        numbers = {"steps": result.steps, "train_rays_per_s": round(result.rays_per_second, 1)}
        if result.eval is not None:
            numbers["test_psnr_db"] = round(result.eval.psnr_db, 2)
        return trainer, {"checkpoint": str(result.checkpoint)}, numbers

    return _timed("nerf", run)


@dataclass(frozen=True, eq=False)
class PlacedViews:
    """What the lens stage leaves: the plan, and the views already rendered (active placement) or None."""

    plan: LensPlan
    images: np.ndarray | None = None
    """(n, H, W, 3) at the plan's render size, in the query's order; None: the render stage renders them."""


def lens_stage(scene: Scene, trainer: Trainer, out: Path, config: PipelineConfig,
               render_size: tuple[int, int] | None = None) -> tuple[PlacedViews, StageRecord]:
    """Density volume from the NeRF's own density, then the virtual cameras (LENS sec. 3.2-3.4): the stage
    function `poses_stage`, which the farm's poses task runs too; with placement "active", `active_poses_stage`,
    which renders the views at render_size (height, width) as it chooses them."""

    def run():
        lens_config = lens_preset(_lens_preset_name(scene, config), **config.lens_overrides)
        grid = stored_density_grid(out / "nerf", trainer.step)  # the nerf stage's, as a farm poses task reads it
        images = None
        numbers: dict[str, float] = {}
        if config.placement == "active":
            if render_size is None:
                raise ValueError("placement active: needs one render size for every view (not render_scale)")
            staged = active_poses_stage(scene, trainer.model, trainer.bounds, lens_config, config.active,
                                        config.regress_config(), (render_size[1], render_size[0]), out / "poses",
                                        seed=config.seed, chunk=config.render_chunk, device=config.device,
                                        progress=config.progress, density_grid=grid)
            plan, images, files = staged.active.plan, staged.images, staged.files
            numbers = {"rounds": len(staged.active.placement.rounds), "pool": len(staged.active.placement.pool)}
        else:
            staged = poses_stage(scene, trainer.model, trainer.bounds, lens_config, out / "poses", seed=config.seed,
                                 progress=config.progress, density_grid=grid)
            plan, files = staged.plan, staged.files
        outputs = {"pose_query": str(files.pose_query), "top_down": str(files.top_down_png)}
        numbers = {"virtual_cameras": len(plan.cameras), "dense_points": 0 if plan.volume is None else len(plan.volume),
                   **numbers}
        return PlacedViews(plan, images), outputs, numbers

    return _timed("lens", run)


def render_stage(placed: PlacedViews, trainer: Trainer, out: Path, config: PipelineConfig,
                 on_progress: ProgressFn | None = None,
                 render_size: tuple[int, int] | None = None) -> tuple[Path, StageRecord]:
    """Render every virtual view with the NeRF into a loadable synthetic dataset (transforms.json): the stage
    function `render_views_stage` over all the views (the farm's render_chunk runs it over one chunk's).

    render_size: (height, width) of every view (the plan's); None: config.render_scale of each view's own
    intrinsics, or the intrinsics as they are. Views the lens stage rendered already (active placement) are
    written as they are.
    """
    plan = placed.plan

    def run():
        folder = out / SYNTHETIC_FOLDER
        chunk = config.render_chunk or default_chunk_rays(trainer.device)
        renderer = NerfRenderer(trainer.model, trainer.bounds, chunk=chunk, device=config.device)
        query = plan.query
        if render_size is not None:
            sizes = [(render_size[1], render_size[0])] * len(query)
        elif config.render_scale is not None:
            sizes = [(max(1, round(k.width * config.render_scale)), max(1, round(k.height * config.render_scale)))
                     for k in query.intrinsics]
        else:
            sizes = [(k.width, k.height) for k in query.intrinsics]
        query = dataclasses.replace(query, intrinsics=tuple(k.resized(w, h) for k, (w, h) in
                                                            zip(query.intrinsics, sizes, strict=True)))
        thumbnails = []

        def write_view(index: int, view) -> None:
            save_png(view.rgb, folder / query.names[index])
            if index < 16:
                thumbnails.append(view.rgb)
            if on_progress is not None:
                on_progress(index + 1, len(query))

        every_view = tqdm(range(len(query)), desc="render", unit="view", disable=not config.progress)
        if placed.images is None:
            render_views_stage(renderer, query, every_view, write_view)
        else:
            for index in every_view:
                write_view(index, RenderedImage(placed.images[index]))
        manifest = write_transforms_json(folder / "transforms.json", query.names, query.poses, query.intrinsics,
                                         metric_scale=query.metric_scale)
        sheet = save_png(contact_sheet(thumbnails, columns=4), out / "lens_views_preview.png")
        height, width = query.intrinsics[0].height, query.intrinsics[0].width
        return manifest, {"dataset": str(manifest), "preview": str(sheet)}, {"views": len(query), "width": width,
                                                                             "height": height}

    return _timed("render", run)


def regress_stage(scene: Scene, synthetic_dataset: Path, out: Path, config: PipelineConfig,
                  on_progress: ProgressFn | None = None) -> tuple[dict, StageRecord]:
    """CoordiNet on real only, then on real + LENS views (LENS sec. 3.5), with equal budgets: the stage function
    `train_regressor_stage` twice (the farm's train_regressor runs it once, on real + LENS)."""

    def run():
        regress_config = config.regress_config()
        synthetic = load_scene(synthetic_dataset)
        errors, steps = {}, {}
        runs = (("real", "regress_real", ()), ("real + LENS", "regress_lens", (synthetic,)))
        for run_index, (label, folder, extra) in enumerate(runs):
            # Both regressors as one count: run k's step s of n is k * n + s of len(runs) * n.
            on_step = None if on_progress is None else (
                lambda step, total, k=run_index: on_progress(k * total + step, len(runs) * total))
            trained = train_regressor_stage(scene, extra, regress_config, out / folder, device=config.device,
                                            progress=config.progress, on_step=on_step)
            errors[label] = trained.test_errors
            steps[label] = trained.history[-1].steps
        cdf = out / "error_cdf.png"
        plot_error_cdf(errors, path=cdf, title=f"{scene.name}: CoordiNet test errors")
        ratio = len(synthetic) / len(scene.indices("train"))
        by_ratio = out / "error_vs_ratio.png"
        plot_error_vs_ratio([RatioErrors(0.0, errors["real"], "real"), RatioErrors(ratio, errors["real + LENS"],
                                                                                 "real + LENS")],
                            path=by_ratio, title=f"{scene.name}: CoordiNet test error vs LENS views per real image")
        real, lens = errors["real"], errors["real + LENS"]
        numbers = {
            "real_steps": steps["real"],
            "lens_steps": steps["real + LENS"],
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


def run_pipeline(scene: Scene, out: Path, config: PipelineConfig, events: EventLog | None = None,
                 say: Callable[[str], None] | None = None) -> PipelineReport:
    """NeRF-W, virtual cameras, their renders and CoordiNet for `scene`; returns the written report.

    The plan (`plan_pipeline`) is written to out/plan.json and passed to `say` before anything starts;
    missing or damaged ImageNet weights are a RegressError then, not after NeRF-W has trained. Progress goes
    to `events` (default: `<out>/events.jsonl` and a bar per stage on stderr, see lens_core.events).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_plan = plan_pipeline(scene, config)
    (out / "plan.json").write_text(json.dumps(run_plan.to_dict(), indent=2))
    if say is not None:
        say(run_plan.to_text())
    if run_plan.regress_pretrained:
        ensure_pretrained_weights(run_plan.regress_backbone)
    own = events is None
    log = events or EventLog(out / EVENTS_FILE, tuple(stage.name for stage in PIPELINE), progress=config.progress)
    try:
        with log.running() if own else nullcontext():
            report = _pipeline_stages(scene, out, config, log, run_plan)
    finally:
        if own:
            log.close()
    return report


def _pipeline_stages(scene: Scene, out: Path, config: PipelineConfig, log: EventLog,
                     run_plan: PipelinePlan) -> PipelineReport:
    """Walk the stage graph (lens_core.stage_graph.PIPELINE), each stage between its events; a stage reads the
    results of the stages before it (`done`, by step)."""
    inner = dataclasses.replace(config, progress=False)  # the stage bars replace the steps' own
    # A scale applies per view, except to active placement, which renders every view at the plan's size.
    fixed_size = None if config.render_scale is not None and config.placement != "active" else run_plan.render_size
    runs: dict[str, Callable[[ProgressFn, dict], tuple[object, StageRecord]]] = {
        "nerf": lambda on, done: nerf_stage(scene, out, inner, on),
        "lens": lambda on, done: lens_stage(scene, done["nerf"], out, inner, run_plan.render_size),
        "render": lambda on, done: render_stage(done["lens"], done["nerf"], out, inner, on, fixed_size),
        "regress": lambda on, done: regress_stage(scene, done["render"].parent, out, inner, on),
    }
    totals = {"lens": 1}  # one step: the plan
    done: dict[str, object] = {}
    records = []
    for stage in PIPELINE:
        done[stage.step], record = _logged(log, stage.step, out, lambda on, step=stage.step: runs[step](on, done),
                                           total=totals.get(stage.step, 0))
        records.append(record)
    report = PipelineReport(stages=tuple(records), out=out)
    report.write()
    return report


def _logged(log: EventLog, name: str, out: Path, run: Callable[[ProgressFn], tuple[object, StageRecord]],
            total: int = 0) -> tuple[object, StageRecord]:
    """Run one stage between its `stage` events, its progress to `log`, then announce its outputs."""
    stage = EVENT_STAGES[name]
    with log.stage(stage, total):
        result, record = run(lambda done, count: log.step(stage, done, count))
        if total:
            log.step(stage, total, total)
    items, size = output_items(out, record.outputs)
    log.artifacts(stage, items, views=int(record.numbers.get("views", 0)), size=size)
    return result, record


def _is_indoor(scene: Scene) -> bool:
    return scene.source_format == "7scenes"


def _lens_preset_name(scene: Scene, config: PipelineConfig) -> str:
    return config.lens_preset or ("indoor" if _is_indoor(scene) else "outdoor")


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
            nerf_steps=600, lens_overrides={"resolution": 32, "views_per_image": 5.0}
        )
    )
    """Pipeline settings sized for about 12 minutes on 2 quiet CPU cores (and the same steps on a loaded
    machine): 600 NeRF-W steps (22 dB on the toy room), 5 virtual views per real image (the paper uses
    10 indoors) rendered at the regressor's 80x60 input, and a density grid of r_v = 32: B+ is only
    about a metre tall in the toy room, so the paper's r_v = 128 would query tens of millions of points."""


def run_demo(config: DemoConfig, say: Callable[[str], None] | None = None) -> PipelineReport:
    """Run the pipeline on a freshly generated toy world; `say` gets the plan before the stages start, and the
    events go to `<out>/events.jsonl` (lens_core.events)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    seed = config.pipeline.seed
    stages = tuple(EVENT_STAGES.values())
    with EventLog(out / EVENTS_FILE, stages, progress=config.pipeline.progress) as log, log.running():
        world_scene = make_scene(config.world, n_train=config.n_train, n_test=config.n_test, width=config.width,
                                 height=config.height, seed=seed, test_heading=config.test_heading)
        scene, scene_record = _logged(log, "scene", out, lambda on: scene_stage(world_scene, out, False), total=1)
        pipeline_config = dataclasses.replace(config.pipeline, lens_preset=config.pipeline.lens_preset or config.world)
        pipeline = run_pipeline(scene, out, pipeline_config, events=log, say=say)
        report = PipelineReport(stages=(scene_record, *pipeline.stages), out=out)
        report.write()
    return report
