"""The LENS paper's accuracy experiments at CPU scale, over several seeds, with intervals (issue #14).

Parts (`--part`):
    toy      the indoor toy world with its calibrated default test path ("near": a test camera is
             a median 0.20 m from its nearest training camera, as on 7-Scenes redkitchen), both
             test_heading variants ("same": the training walk's view direction, LENS's setting;
             "different": the test walk goes the other way round, looking elsewhere);
    toy-far  the same world with the earlier far test path (0.6 m and more from every training
             camera, beyond the paper's d_max = 0.5 m), test_heading "same";
    seven    ../shared/data/7scenes-redkitchen-subset (real only against real + LENS; 40 test frames,
             all the subset has).
A seed fixes the world (toy parts), the NeRF-W and the regressor. Rows per seed and variant, in the
order they run (the headline first, so a run cut short still answers the main question):
    real only; real + LENS 1000% (NeRF volume); mean training pose; nearest-training-image retrieval
    (pixels: the 60x80 RGB image, each standardised to zero mean and unit variance, nearest in L2;
    no learned features); real + oracle 1000% (the LENS 1000% poses rendered exactly by the toy world,
    paper table 4); real + LENS 1000% without the volume and with the exact toy-world volume (table 3,
    with the share of virtual cameras inside matter or within d_sigma of it); real + LENS 100% and 500%
    (table 2); real + active LENS 1000% (issue #20: the same 600 views placed in 3 rounds, 300 on the
    uniform grid, then 150 and 150 where CoordiNet's predicted translation covariance on cheap 20x15
    renders of a 4x pool is largest; each round's scorer trains the row's 600 steps on real + the views
    so far, the final regressor the same 600 steps as every row) and its "(ensemble)" variant (the spread
    of 3 regressors of different seeds instead). Each active row also records, per round, Spearman's rho
    between the covariance score (and the ensemble's spread) and the scorer's true error on the pool's
    cheap renders. seven: real only, real + LENS 100%, mean pose, retrieval.
Every regressor is `regress_preset("cpu")` (ImageNet MobileNetV2 at 60x80) with the same step budget
(epochs x steps per epoch x batch 16), so a row with synthetic views sees no more images than the
real-only one, only other ones. NeRF-W: the fast preset for a fixed number of steps.

Statistics (lens_core.lens.statistics): each row is the mean and standard deviation over seeds of
the per-seed median errors; each reduction against real only (and LENS against retrieval, LENS
against LENS without the volume) has a paired bootstrap 95% interval, resampling seeds and, inside
each seed, test frames, the same draws for both rows. Coverage per row: distance from each test
camera to its nearest virtual camera (LENS rows) or training camera.

Resumable: every finished (part, variant, seed, row) is written to bench/results/accuracy_rows/ and
skipped when found; accuracy.json and the table are assembled from everything stored, so a long run
can be split over sessions and processes (NeRF-W checkpoints, volumes and renders are cached in
--work). `--assemble` only assembles. `--quick`: tiny sizes, a few minutes, results under --work
(quick_results/), not bench/results.

Cost on the 2-core development machine, one thread per process, measured in the first real run
while other work held the load average at 15-18 (bench/results/accuracy_rows/*.json `seconds`):
a regressor row of 600 steps about 20 min (100 s per 50-step epoch; 1.3 s a step with the load at
8); a toy-world NeRF-W of 600 steps about 25 min (2.8 s a step in the smoke run); the NeRF volume
at r_v = 64 (3.5 M cells, 15.6 k density queries/s) about 4 min, the exact one 20 s; 600 LENS views
at 40x30 several minutes. So a toy seed with both variants (16 regressors) is about 6 h of one core
on a loaded machine, a toy-far seed (8) about 3 h, a 7-Scenes seed (2) about 1 h: all parts with 3
seeds about 30 h of one loaded core (roughly a third of that on a quiet machine). Split it, e.g. one
process per part (`--rows "real only" "real + LENS 1000%"` first gives the headline for every seed):
    nice -n 10 python -u bench/accuracy.py --part toy --seeds 0 1 2 --threads 1
    nice -n 10 python -u bench/accuracy.py --part seven --seeds 0 1 2 --threads 1
    nice -n 10 python -u bench/accuracy.py --part toy-far --seeds 0 1 2 --threads 1
Writes bench/results/accuracy.json (goals with the measured figures) and accuracy_toy_cdf.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from nerf_common import RESULTS, command_line, machine

from lens_core.active_lens import plan_active_views
from lens_core.cameras import make_pose
from lens_core.datasets import Scene, load_scene
from lens_core.datasets.images import ImageArray
from lens_core.datasets.toyworld import ToyWorld, make_world
from lens_core.lens.active import ActivePlacementConfig
from lens_core.lens.coverage import nearest_camera_distances, nearest_camera_statistics
from lens_core.lens.plan import LensPlan, plan_virtual_views
from lens_core.lens.presets import lens_preset
from lens_core.lens.statistics import paired_bootstrap_reduction, seed_spread
from lens_core.lens.virtual_cameras import VirtualCameraError
from lens_core.lens.volume import DensityVolume, DensityVolumeError, build_density_volume, occupancy_agreement
from lens_core.metrics import PoseErrors, pose_errors
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer, iter_pose_query, scene_sigma_fn
from lens_core.regress.config import RegressConfig, regress_preset
from lens_core.regress.evaluate import plot_error_cdf
from lens_core.regress.train import train_regressor

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-subset"
PARTS = ("toy", "toy-far", "seven")
REAL = "real only"
MEAN_POSE = "mean training pose"
RETRIEVAL = "retrieval (pixels)"
GOALS = {
    "toy_lens_cut": "toy world (calibrated near path, test_heading same): real + LENS 1000% cuts the median "
                    "translation error by >= 60% against real only, lower end of the 95% interval >= 40%",
    "lens_beats_retrieval": "toy world: real + LENS 1000% beats nearest-image retrieval (95% interval of the "
                            "reduction against retrieval above 0)",
    "volume_ablation_differs": "toy world: LENS 1000% with the NeRF volume differs from LENS 1000% without it "
                               "(95% interval of the reduction excludes 0)",
    "seven_scenes_cut": "7-Scenes subset: real + LENS cuts the median translation error by >= 40% against real only",
    "active_beats_uniform": "toy world (issue #20): real + active LENS 1000% cuts the median translation error by "
                            ">= 10% against real + (uniform) LENS 1000% at equal views and steps, the 95% interval "
                            "excluding 0",
}


def lens_name(ratio: float, suffix: str = "") -> str:
    return f"real + LENS {ratio * 100:.0f}%{suffix}"


def active_name(ratio: float, score: str = "covariance") -> str:
    """Active LENS rows (issue #20): the shipped score (the regressor's covariance) unmarked, the ensemble's marked."""
    return f"real + active LENS {ratio * 100:.0f}%" + ("" if score == "covariance" else f" ({score})")


def toy_rows(top: float, ratios: list[float]) -> list[str]:
    """Toy-world rows in the order they run."""
    rest = [lens_name(r) for r in ratios if r != top]
    return [REAL, lens_name(top), MEAN_POSE, RETRIEVAL, f"real + oracle {top * 100:.0f}%",
            lens_name(top, " no volume"), lens_name(top, " exact volume"), *rest, active_name(top),
            active_name(top, "ensemble")]


def seven_rows(ratio: float) -> list[str]:
    return [REAL, lens_name(ratio), MEAN_POSE, RETRIEVAL]


# ---- small helpers --------------------------------------------------------------------------------


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_").lower()


def write_json(path: Path, data: dict) -> None:
    """Atomic: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


def resize_images(images: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, H, W, 3) float images -> (N, height, width, 3), antialiased bilinear."""
    tensor = torch.as_tensor(np.ascontiguousarray(images), dtype=torch.float32).permute(0, 3, 1, 2)
    out = torch.nn.functional.interpolate(tensor, size=(height, width), mode="bilinear", antialias=True,
                                          align_corners=False)
    return out.permute(0, 2, 3, 1).numpy()


def scene_images(scene: Scene, frames: np.ndarray, height: int, width: int) -> np.ndarray:
    return np.concatenate([resize_images(scene.image(int(i))[None], height, width) for i in frames])


def mean_pose(poses: np.ndarray) -> np.ndarray:
    """(4, 4): the mean camera centre and the chordal L2 mean rotation (SVD projection of the summed matrices)."""
    u, _, vt = np.linalg.svd(poses[:, :3, :3].sum(axis=0))
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return make_pose(rotation, poses[:, :3, 3].mean(axis=0))


def retrieval_poses(train_images: np.ndarray, test_images: np.ndarray, train_poses: np.ndarray) -> np.ndarray:
    """The pose of the nearest training image (standardised pixels, L2) for every test image."""

    def standardised(images: np.ndarray) -> np.ndarray:
        flat = images.reshape(images.shape[0], -1).astype(np.float64)
        flat = flat - flat.mean(axis=1, keepdims=True)
        return flat / np.maximum(flat.std(axis=1, keepdims=True), 1e-6)

    train, test = standardised(train_images), standardised(test_images)  # (N, D), (T, D)
    distance = (test ** 2).sum(1)[:, None] - 2 * test @ train.T + (train ** 2).sum(1)[None]
    return train_poses[np.argmin(distance, axis=1)]


def rendered_scene(plan_: LensPlan, images: np.ndarray, size: tuple[int, int], name: str) -> Scene:
    intrinsics = tuple(k.resized(*size) for k in plan_.query.intrinsics)
    return Scene(name=name, poses=plan_.query.poses, intrinsics=intrinsics, split=("train",) * len(plan_.query),
                 images=ImageArray(images), image_names=plan_.query.names, source_format="lens",
                 metric_scale=plan_.query.metric_scale)


# ---- one seed of one part -------------------------------------------------------------------------


@dataclass
class Settings:
    """What every seed of a run shares (from the command line)."""

    n_train: int
    n_test: int
    width: int
    height: int
    nerf_steps: int
    seven_nerf_steps: int
    seven_downscale: int
    render_scale: float
    ratios: list[float]
    seven_ratio: float
    volume_resolution: int
    epochs: int
    steps_per_epoch: int
    work: Path
    active: ActivePlacementConfig = ActivePlacementConfig()


class SeedRun:
    """Everything one (part, seed) needs, built lazily and cached in the work folder."""

    def __init__(self, part: str, seed: int, settings: Settings, log=print) -> None:
        self.part, self.seed, self.s, self.log = part, seed, settings, log
        self.folder = settings.work / f"{part}-seed{seed}"
        self.folder.mkdir(parents=True, exist_ok=True)
        self._worlds: dict[str, ToyWorld] = {}
        self._nerf = None

    # -- the scene ---------------------------------------------------------------------------
    def world(self, heading: str) -> ToyWorld:
        if heading not in self._worlds:
            s = self.s
            self._worlds[heading] = make_world(
                "indoor", n_train=s.n_train, n_test=s.n_test, width=s.width, height=s.height, seed=self.seed,
                test_heading=heading, test_path="far" if self.part == "toy-far" else "near")
        return self._worlds[heading]

    def scene(self, heading: str) -> Scene:
        if self.part == "seven":
            return self._seven_scene
        return self.world(heading).scene()

    @functools.cached_property
    def _seven_scene(self) -> Scene:
        if not SEVEN_SCENES.is_dir():
            raise SystemExit(f"{SEVEN_SCENES}: missing; the benchmark expects ../shared/data beside the repository")
        return load_scene(SEVEN_SCENES)

    def train_key(self, scene: Scene) -> str:
        """Changes when the training frames do (the NeRF and volumes are shared by the heading variants)."""
        train = scene.indices("train")
        digest = hashlib.sha256(np.ascontiguousarray(scene.poses[train]).tobytes())
        if self.part != "seven":
            digest.update(np.ascontiguousarray(self.world("same").geometry.boxes.centres).tobytes())
        return digest.hexdigest()[:16]

    # -- NeRF-W and volumes ------------------------------------------------------------------------
    @property
    def has_nerf(self) -> bool:
        """Whether this run has trained or loaded its NeRF-W (so the world record costs little more)."""
        return self._nerf is not None

    def nerf(self, scene: Scene):
        """(model, bounds, info): trained once per (part, seed), then loaded from the work folder."""
        if self._nerf is not None:
            return self._nerf
        folder = self.folder / f"nerf-{self.train_key(scene)}"
        info_path = folder / "bench.json"
        if not info_path.is_file():
            seven = self.part == "seven"
            base = nerf_preset("fast")
            train = dataclasses.replace(base.train, iterations=self.s.seven_nerf_steps if seven else self.s.nerf_steps,
                                        max_seconds=None, seed=self.seed,
                                        downscale=self.s.seven_downscale if seven else 1, checkpoint_every=0)
            trainer = Trainer(scene, base.replace(train=train), out=folder, progress=False, log=self.log)
            result = trainer.fit()
            info = {"steps": result.steps, "seconds": round(result.seconds, 1),
                    "test_psnr_db": None if result.eval is None else result.eval.psnr_db,
                    "downscale": train.downscale}
            self.log(f"  NeRF-W: {result.steps} steps in {result.seconds:.0f} s, held-out PSNR "
                     f"{info['test_psnr_db']}")
            write_json(info_path, info)
        loaded = load_checkpoint(folder)
        self._nerf = (loaded.model.eval(), loaded.bounds, json.loads(info_path.read_text()))
        return self._nerf

    def volume(self, scene: Scene, kind: str) -> DensityVolume:
        """"nerf" (the NeRF-W's static density) or "exact" (the toy world's), cached as .npz."""
        path = self.folder / f"volume-{kind}-r{self.s.volume_resolution}-{self.train_key(scene)}.npz"
        if path.is_file():
            return DensityVolume.load(path)
        if kind == "nerf":
            model, bounds, _ = self.nerf(scene)  # trained first if need be: not part of the volume's time
            sigma_fn, normalization = scene_sigma_fn(model, bounds), bounds.normalization
        else:
            sigma_fn, normalization = self.world("same").sigma_fn, None
        config = lens_preset("indoor", resolution=self.s.volume_resolution).volume
        train = scene.indices("train")
        started = time.perf_counter()
        volume = build_density_volume(sigma_fn, scene.camera_centres[train], config, scene.metric_scale,
                                      progress=False, nerf_normalization=normalization)
        volume.save(path)
        self.log(f"  {kind} volume: grid {volume.grid.shape}, {len(volume)} dense cells, alpha_t "
                 f"{volume.opacity_threshold:.3f} ({time.perf_counter() - started:.0f} s)")
        return volume

    def plan(self, scene: Scene, ratio: float, volume_kind: str | None) -> LensPlan:
        config = lens_preset("indoor", views_per_image=ratio, density_pruning=volume_kind is not None,
                             resolution=self.s.volume_resolution)
        volume = None if volume_kind is None else self.volume(scene, volume_kind)
        return plan_virtual_views(scene, None, config, seed=self.seed, volume=volume)

    def render_size(self) -> tuple[int, int]:
        return (round(self.s.width * self.s.render_scale), round(self.s.height * self.s.render_scale))

    def renders(self, scene: Scene, plan_: LensPlan, key: str, oracle: bool, heading: str) -> np.ndarray:
        """(n, h, w, 3) views of the plan: NeRF-W renders, or exact toy-world renders (the oracle)."""
        path = self.folder / f"renders-{key}-{self.train_key(scene)}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as data:
                if np.array_equal(data["poses"], plan_.query.poses):
                    return data["images"]
        size = self.render_size()
        query = dataclasses.replace(plan_.query, intrinsics=tuple(k.resized(*size) for k in plan_.query.intrinsics))
        started = time.perf_counter()
        if oracle:
            world = self.world(heading)
            images = np.stack([world.render(p, k).rgb for p, k in zip(query.poses, query.intrinsics, strict=True)])
        else:
            model, bounds, _ = self.nerf(scene)
            renderer = NerfRenderer(model, bounds, chunk=8192)
            with torch.no_grad():
                images = np.stack([view.rgb for _, view in iter_pose_query(renderer, query, progress=False)])
        self.log(f"  rendered {len(images)} {'exact' if oracle else 'NeRF'} views at {size[0]}x{size[1]} in "
                 f"{time.perf_counter() - started:.0f} s")
        with path.open("wb") as handle:
            np.savez(handle, images=images.astype(np.float32), poses=plan_.query.poses)
        return images

    def active_views(self, scene: Scene, ratio: float, score: str) -> tuple[LensPlan, np.ndarray, dict]:
        """Active LENS (issue #20): the NeRF volume's candidates, placed in rounds by the regressor's uncertainty,
        rendered by the NeRF-W; the scorers' checkpoints and the views are cached in the work folder."""
        config = lens_preset("indoor", views_per_image=ratio, resolution=self.s.volume_resolution)
        model, bounds, _ = self.nerf(scene)
        renderer = NerfRenderer(model, bounds, chunk=8192)

        def render(query) -> np.ndarray:
            with torch.no_grad():
                return np.stack([view.rgb for _, view in iter_pose_query(renderer, query, progress=False)])

        active = dataclasses.replace(self.s.active, score=score)
        tag = f"active-{ratio * 100:.0f}-r{active.rounds}-{active.score}"
        started = time.perf_counter()
        result = plan_active_views(scene, self.volume(scene, "nerf"), config, active, self.regressor_config(), render,
                                   self.render_size(), self.folder / f"{tag}-{self.train_key(scene)}", seed=self.seed,
                                   log=self.log)
        images = result.images()
        self.log(f"  active LENS: {len(images)} views in {len(result.placement.rounds)} rounds "
                 f"({time.perf_counter() - started:.0f} s)")
        summary = result.summary()
        record = {key: summary[key] for key in ("active_config", "round_sizes", "pool_size", "pool_neighbour_distance",
                                                "score_rounds")}
        return result.plan, images, record

    # -- rows -------------------------------------------------------------------------------------
    def regressor_config(self) -> RegressConfig:
        return regress_preset("cpu").replace(
            train={"epochs": self.s.epochs, "steps_per_epoch": self.s.steps_per_epoch, "seed": self.seed})

    def run_row(self, variant: str, name: str) -> dict:
        """One row: its per-frame test errors and what it was trained on."""
        heading = "same" if self.part == "seven" else variant
        scene = self.scene(heading)
        train, test = scene.indices("train"), scene.indices("test")
        config = self.regressor_config()
        height, width = config.model.image_height, config.model.image_width
        record: dict = {"part": self.part, "variant": variant, "seed": self.seed, "name": name,
                        "scene": scene.name, "real_images": int(len(train)), "test_frames": int(len(test))}
        started = time.perf_counter()
        plan_ = None
        if name == MEAN_POSE:
            estimates = np.repeat(mean_pose(scene.poses[train])[None], len(test), axis=0)
            errors = pose_errors(estimates, scene.poses[test], scene.metric_scale or 1.0)
            record.update(synthetic_images=0, method="mean camera centre, chordal mean rotation")
        elif name == RETRIEVAL:
            estimates = retrieval_poses(scene_images(scene, train, height, width), scene_images(scene, test, height,
                                                                                                 width),
                                        scene.poses[train])
            errors = pose_errors(estimates, scene.poses[test], scene.metric_scale or 1.0)
            record.update(synthetic_images=0, method=f"nearest training image, standardised RGB pixels at "
                                                     f"{height}x{width}, L2")
        else:
            synthetic = ()
            if name.startswith("real + active LENS"):
                score = "ensemble" if name.endswith("(ensemble)") else "covariance"
                plan_, images, active_record = self.active_views(scene, self.row_plan(name)[0], score)
                synthetic = (rendered_scene(plan_, images, self.render_size(), "lens"),)
                record["active"] = active_record
            elif name != REAL:
                ratio, volume_kind, oracle = self.row_plan(name)
                plan_ = self.plan(scene, ratio, volume_kind)
                key = f"{slug(name)}-{variant}" if oracle else slug(name.replace(" oracle", " LENS"))
                images = self.renders(scene, plan_, key, oracle, heading)
                synthetic = (rendered_scene(plan_, images, self.render_size(), "oracle" if oracle else "lens"),)
            steps = config.train.epochs * config.train.steps_per_epoch
            out = self.folder / f"regress-{slug(variant)}-{slug(name)}-{steps}steps"
            trained = train_regressor(scene, synthetic, config, out, resume=True, progress=False)
            errors = trained.test_errors
            record.update(synthetic_images=int(sum(len(s) for s in synthetic)), backbone=config.model.backbone,
                          pretrained=bool(getattr(config.model, "pretrained", False)),
                          resolution=f"{height}x{width}", steps=config.train.epochs * config.train.steps_per_epoch,
                          batch_size=config.train.batch_size)
        record.update(self.coverage(scene, plan_, heading))
        record.update(median_translation_m=errors.median_translation_m, median_rotation_deg=errors.median_rotation_deg,
                      translation_m=[round(float(v), 5) for v in errors.translation_m],
                      rotation_deg=[round(float(v), 4) for v in errors.rotation_deg],
                      seconds=round(time.perf_counter() - started, 1))
        return record

    def row_plan(self, name: str) -> tuple[float, str | None, bool]:
        """(ratio, volume kind or None, oracle?) of a LENS or oracle row name."""
        oracle = "oracle" in name
        ratio = float(name.split("%")[0].split()[-1]) / 100
        volume_kind = None if "no volume" in name else "exact" if "exact volume" in name else "nerf"
        return ratio, volume_kind, oracle

    def coverage(self, scene: Scene, plan_: LensPlan | None, heading: str) -> dict:
        """Distance from each test camera to its nearest virtual (LENS rows) or training camera; matter fractions."""
        train, test = scene.indices("train"), scene.indices("test")
        unit = scene.metric_scale or 1.0
        out = {"test_to_nearest_train": nearest_camera_statistics(scene.poses[test], scene.poses[train],
                                                                  scene.metric_scale).as_dict()}
        if plan_ is None:
            return out
        distance, _ = nearest_camera_distances(scene.camera_centres[test], plan_.cameras.positions)
        out["test_to_nearest_virtual_m"] = {"median": float(np.median(distance) * unit),
                                            "p90": float(np.percentile(distance, 90) * unit)}
        out["virtual_cameras"] = len(plan_.cameras)
        out["dense_points"] = None if plan_.volume is None else len(plan_.volume)
        if self.part != "seven":
            clearance = self.world(heading).signed_distance(plan_.cameras.positions)
            d_sigma = plan_.config.cameras.scene_distances(scene.metric_scale).min_density_distance
            out["virtual_inside_matter"] = float(np.mean(clearance < 0))
            out["virtual_within_d_sigma"] = float(np.mean(clearance < d_sigma))
        return out

    def world_record(self) -> dict:
        """NeRF-W figures and, on the toy world, both volumes against the exact occupancy."""
        scene = self.scene("same")
        _, _, nerf_info = self.nerf(scene)
        record: dict = {"part": self.part, "seed": self.seed, "nerf": nerf_info}
        volume = self.volume(scene, "nerf")
        record["nerf_volume"] = {"grid": list(volume.grid.shape), "spacing": volume.grid.spacing,
                                 "dense_cells": len(volume), "opacity_threshold": volume.opacity_threshold,
                                 "density_threshold_scene": volume.threshold}
        if self.part != "seven":
            world = self.world("same")
            record["nerf_volume"]["vs_exact"] = occupancy_agreement(volume, world.occupied).as_dict()
            exact = self.volume(scene, "exact")
            record["exact_volume"] = {"dense_cells": len(exact),
                                      "vs_exact": occupancy_agreement(exact, world.occupied).as_dict()}
        return record


# ---- the run --------------------------------------------------------------------------------------


def variants(part: str, headings: list[str]) -> list[str]:
    return ["same"] if part in ("seven", "toy-far") else headings


def rows_of(part: str, settings: Settings) -> list[str]:
    if part == "seven":
        return seven_rows(settings.seven_ratio)
    return toy_rows(max(settings.ratios), settings.ratios)


def run_part(part: str, seeds: list[int], headings: list[str], only: list[str] | None, settings: Settings,
             rows_dir: Path, threads: int) -> None:
    for seed in seeds:
        run = SeedRun(part, seed, settings)
        world_path = rows_dir / f"{part}-seed{seed}-world.json"
        for variant in variants(part, headings):
            for name in rows_of(part, settings):
                if only and name not in only:
                    continue
                path = rows_dir / f"{part}-{variant}-seed{seed}-{slug(name)}.json"
                if path.is_file():
                    continue
                print(f"[{part} {variant} seed {seed}] {name}", flush=True)
                try:
                    record = run.run_row(variant, name)
                except (VirtualCameraError, DensityVolumeError) as exc:  # recorded: the row cannot be made
                    record = {"part": part, "variant": variant, "seed": seed, "name": name, "error": str(exc)}
                    print(f"  -> failed: {exc}", flush=True)
                record.update(command=command_line(), machine=machine(threads, None))
                write_json(path, record)
                if "error" not in record:
                    print(f"  -> {record['median_translation_m']:.3f} m, {record['median_rotation_deg']:.2f} deg "
                          f"({record['seconds']:.0f} s)", flush=True)
                if run.has_nerf and not world_path.is_file():
                    write_json(world_path, run.world_record())


# ---- assembling -----------------------------------------------------------------------------------


def load_rows(rows_dir: Path) -> tuple[list[dict], list[dict], list[dict]]:
    """(finished rows, world records, rows that could not be made)."""
    rows, worlds, failed = [], [], []
    for path in sorted(rows_dir.glob("*.json")):
        data = json.loads(path.read_text())
        if path.name.endswith("-world.json"):
            worlds.append(data)
        else:
            (failed if "error" in data else rows).append(data)
    return rows, worlds, failed


def paired(rows: list[dict], part: str, variant: str, baseline: str, candidate: str) -> dict | None:
    """Paired bootstrap of `candidate` against `baseline` over the seeds both have."""
    by_seed = {}
    for r in rows:
        if r["part"] == part and r["variant"] == variant and r["name"] in (baseline, candidate):
            by_seed.setdefault(r["seed"], {})[r["name"]] = r
    seeds = sorted(s for s, pair in by_seed.items() if len(pair) == 2)
    if not seeds:
        return None
    result = paired_bootstrap_reduction([by_seed[s][baseline]["translation_m"] for s in seeds],
                                        [by_seed[s][candidate]["translation_m"] for s in seeds])
    return {**result.as_dict(), "baseline": baseline, "candidate": candidate, "seed_list": seeds}


def aggregate(rows: list[dict]) -> list[dict]:
    """One entry per (part, variant, row): mean / spread of the medians, coverage, reduction vs real only."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["part"], r["variant"], r["name"]), []).append(r)
    out = []
    for (part, variant, name), members in groups.items():
        members.sort(key=lambda r: r["seed"])
        entry = {"part": part, "variant": variant, "name": name, "seeds": [r["seed"] for r in members],
                 "test_frames": members[0]["test_frames"], "real_images": members[0]["real_images"],
                 "synthetic_images": members[0].get("synthetic_images", 0),
                 "median_translation_m": seed_spread([r["translation_m"] for r in members]).as_dict(),
                 "median_rotation_deg": seed_spread([r["rotation_deg"] for r in members]).as_dict(),
                 "seconds_per_seed": round(float(np.mean([r["seconds"] for r in members])), 1)}
        for key in ("backbone", "pretrained", "resolution", "steps", "method"):
            if key in members[0]:
                entry[key] = members[0][key]
        if "test_to_nearest_virtual_m" in members[0]:
            entry["test_to_nearest_virtual_m"] = {
                k: float(np.mean([r["test_to_nearest_virtual_m"][k] for r in members])) for k in ("median", "p90")}
        entry["test_to_nearest_train_m"] = {
            "median": float(np.mean([r["test_to_nearest_train"]["median_distance"] for r in members])),
            "p90": float(np.mean([r["test_to_nearest_train"]["p90_distance"] for r in members]))}
        for key in ("virtual_inside_matter", "virtual_within_d_sigma", "dense_points", "virtual_cameras"):
            values = [r[key] for r in members if r.get(key) is not None]
            if values:
                entry[key] = float(np.mean(values))
        if name != REAL:
            entry["reduction_vs_real_only"] = paired(rows, part, variant, REAL, name)
        out.append(entry)
    order = {p: i for i, p in enumerate(PARTS)}
    return sorted(out, key=lambda e: (order.get(e["part"], 9), e["variant"] != "same", e["variant"],
                                      e["name"] != REAL, e["name"]))


def goal(key: str, interval: dict | None, met) -> dict:
    if interval is None:
        return {"goal": GOALS[key], "status": "not run", "met": None}
    ok = bool(met(interval))
    status = "met" if ok else "missed"
    if len(interval["seed_list"]) < 3:
        status += f" (provisional: {len(interval['seed_list'])} seed(s) of 3)"
    return {"goal": GOALS[key], "status": status, "met": ok, "measured": round(interval["reduction"], 4),
            "interval_95": [round(interval["low"], 4), round(interval["high"], 4)], "seeds": interval["seed_list"],
            "baseline": interval["baseline"], "candidate": interval["candidate"]}


def summary(rows: list[dict], worlds: list[dict], top: float, seven_ratio: float) -> dict:
    top_name = lens_name(top)
    lens_cut = paired(rows, "toy", "same", REAL, top_name)
    seven_cut = paired(rows, "seven", "same", REAL, lens_name(seven_ratio))
    goals = {
        "toy_lens_cut": goal("toy_lens_cut", lens_cut, lambda i: i["reduction"] >= 0.60 and i["low"] >= 0.40),
        "lens_beats_retrieval": goal("lens_beats_retrieval", paired(rows, "toy", "same", RETRIEVAL, top_name),
                                     lambda i: i["low"] > 0),
        "volume_ablation_differs": goal("volume_ablation_differs",
                                        paired(rows, "toy", "same", lens_name(top, " no volume"), top_name),
                                        lambda i: i["low"] > 0 or i["high"] < 0),
        "seven_scenes_cut": goal("seven_scenes_cut", seven_cut, lambda i: i["reduction"] >= 0.40),
        "active_beats_uniform": goal("active_beats_uniform", paired(rows, "toy", "same", top_name, active_name(top)),
                                     lambda i: i["reduction"] >= 0.10 and i["low"] > 0),
    }
    other_heading = paired(rows, "toy", "different", REAL, top_name)
    far = paired(rows, "toy-far", "same", REAL, top_name)
    return {
        "machine": rows[0]["machine"] if rows else None,
        "command": sorted({r["command"] for r in rows}),
        "statistics": "per row: mean and standard deviation over seeds of the per-seed median errors; reductions: "
                      "1 - mean median(row) / mean median(baseline), paired bootstrap 95% interval over seeds and "
                      "test frames (lens_core.lens.statistics, 2000 replicates)",
        "goals": goals,
        "goals_missed": [k for k, g in goals.items() if g["met"] is False],
        "top_ratio_name": top_name,
        "translation_error_reduction": None if lens_cut is None else round(lens_cut["reduction"], 4),
        "translation_error_reduction_interval_95": None if lens_cut is None else [round(lens_cut["low"], 4),
                                                                                   round(lens_cut["high"], 4)],
        "translation_error_reduction_test_heading_different": None if other_heading is None else round(
            other_heading["reduction"], 4),
        "translation_error_reduction_far_test_path": None if far is None else round(far["reduction"], 4),
        "seven_scenes_translation_error_reduction": None if seven_cut is None else round(seven_cut["reduction"], 4),
        "worlds": worlds,
        "rows": aggregate(rows),
    }


def print_table(entries: list[dict]) -> None:
    print(f"\n{'part':<8}{'variant':<10}{'row':<32}{'seeds':>6}{'t (m) mean':>11}{'sd':>7}{'R (deg)':>9}"
          f"{'cut vs real [95%]':>24}{'cover':>7}{'in matter':>10}")
    for e in entries:
        red = e.get("reduction_vs_real_only")
        cut = "" if not red else f"{100 * red['reduction']:.0f}% [{100 * red['low']:.0f}, {100 * red['high']:.0f}]"
        cover = e.get("test_to_nearest_virtual_m", e["test_to_nearest_train_m"])["median"]
        matter = e.get("virtual_within_d_sigma")
        print(f"{e['part']:<8}{e['variant']:<10}{e['name']:<32}{len(e['seeds']):>6}"
              f"{e['median_translation_m']['mean']:>11.3f}{e['median_translation_m']['std']:>7.3f}"
              f"{e['median_rotation_deg']['mean']:>9.2f}{cut:>24}{cover:>7.2f}"
              f"{'' if matter is None else f'{100 * matter:.0f}%':>10}")


def write_plots(rows: list[dict], top: float, path: Path) -> None:
    """CDF of the toy world's errors (seeds pooled), test_heading same."""
    curves = {}
    for name in (REAL, RETRIEVAL, lens_name(top), f"real + oracle {top * 100:.0f}%"):
        members = [r for r in rows if r["part"] == "toy" and r["variant"] == "same" and r["name"] == name]
        if members:
            curves[name] = PoseErrors(np.concatenate([r["translation_m"] for r in members]),
                                      np.concatenate([r["rotation_deg"] for r in members]))
    if curves:
        plot_error_cdf(curves, path=path, title="toy world (indoor, near test path), seeds pooled")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=(*PARTS, "all"), default="all")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--headings", nargs="+", choices=("same", "different"), default=["same", "different"],
                        help="toy part: test_heading variants")
    parser.add_argument("--rows", nargs="+", default=None, help="only these rows (names as in the table)")
    parser.add_argument("--n-train", type=int, default=60)
    parser.add_argument("--n-test", type=int, default=100)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--height", type=int, default=60)
    parser.add_argument("--nerf-steps", type=int, default=600)
    parser.add_argument("--seven-nerf-steps", type=int, default=600)
    parser.add_argument("--seven-downscale", type=int, default=4)
    parser.add_argument("--render-scale", type=float, default=0.5,
                        help="render LENS views at this fraction of the world's image size (a CPU NeRF pays per ray)")
    parser.add_argument("--ratios", type=float, nargs="+", default=[1.0, 5.0, 10.0])
    parser.add_argument("--seven-ratio", type=float, default=1.0)
    parser.add_argument("--volume-resolution", type=int, default=64,
                        help="r_v (paper 128; 64 here: 3.5 M density queries instead of 28 M, cells of 19 mm "
                             "against d_sigma = 0.2 m; the opacity threshold follows the cell size)")
    parser.add_argument("--epochs", type=int, default=12, help="regressor epochs of --steps-per-epoch steps "
                                                                "(12 x 50 = 600 steps of 16 images)")
    parser.add_argument("--steps-per-epoch", type=int, default=50)
    parser.add_argument("--active-rounds", type=int, default=3, help="active LENS rows: rounds (issue #20)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, own result files: checks the script")
    parser.add_argument("--assemble", action="store_true", help="only assemble accuracy.json from stored rows")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "lens_accuracy",
                        help="cache of NeRF-W checkpoints, volumes, renders and regressor checkpoints (large)")
    args = parser.parse_args()
    name = "accuracy"
    if args.quick:
        name = "accuracy_quick"
        args.n_train, args.n_test, args.nerf_steps, args.seven_nerf_steps = 12, 8, 20, 20
        args.ratios, args.epochs, args.steps_per_epoch = [1.0, 2.0], 1, 2
        args.seven_ratio, args.seven_downscale, args.volume_resolution = 0.2, 8, 24
        args.seeds = args.seeds[:2]
    torch.set_num_threads(args.threads)
    results = args.work / "quick_results" if args.quick else RESULTS  # a smoke run leaves bench/results alone
    rows_dir = results / f"{name}_rows"
    settings = Settings(n_train=args.n_train, n_test=args.n_test, width=args.width, height=args.height,
                        nerf_steps=args.nerf_steps, seven_nerf_steps=args.seven_nerf_steps,
                        seven_downscale=args.seven_downscale, render_scale=args.render_scale, ratios=args.ratios,
                        seven_ratio=args.seven_ratio, volume_resolution=args.volume_resolution, epochs=args.epochs,
                        steps_per_epoch=args.steps_per_epoch, work=args.work / name,
                        active=ActivePlacementConfig(rounds=args.active_rounds))
    if not args.assemble:
        for part in PARTS if args.part == "all" else (args.part,):
            run_part(part, args.seeds, args.headings, args.rows, settings, rows_dir, args.threads)
    rows, worlds, failed = load_rows(rows_dir)
    result = summary(rows, worlds, max(args.ratios), args.seven_ratio)
    result["failed_rows"] = failed
    write_json(results / f"{name}.json", result)
    write_plots(rows, max(args.ratios), results / f"{name}_toy_cdf.png")
    print_table(result["rows"])
    for key, g in result["goals"].items():
        figure = "" if g["met"] is None else f": {100 * g['measured']:.1f}% [{100 * g['interval_95'][0]:.1f}, " \
                                             f"{100 * g['interval_95'][1]:.1f}]"
        print(f"goal {key}: {g['status']}{figure}")
    print(f"wrote {results / f'{name}.json'}")


if __name__ == "__main__":
    main()
