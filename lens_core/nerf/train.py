"""Training NeRF-W on a Scene: ray batches, the NeRF-W loss, checkpoints, resume, evaluation.

Rays come from every pixel of the scene's train split (optionally downscaled); each ray
carries its frame's appearance id, whose embedding rows (appearance and transient) are
trained with the fields. Evaluation renders held-out test (else val) views of the static
scene. Their appearance: the frame's own embedding when its appearance id was also a
training id, otherwise that of the nearest training camera (test images have no learnt
embedding; NeRF-W's paper instead fits one on half of each test image).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from lens_core.cameras import Intrinsics, camera_rays
from lens_core.datasets import Scene
from lens_core.datasets.depth import shrink_depth
from lens_core.nerf.bounds import SceneBounds, fit_scene_bounds
from lens_core.nerf.checkpoint import (
    NerfCheckpointError,
    TrainState,
    load_checkpoint,
    load_train_state,
    save_checkpoint,
)
from lens_core.nerf.config import NerfConfig
from lens_core.nerf.loss import NerfWLoss, nerfw_loss, psnr
from lens_core.nerf.model import NerfW
from lens_core.nerf.rays import RayBatch
from lens_core.nerf.view_renderer import NerfRenderer, default_device
from lens_core.stopping import StopFn, Stopped


@dataclass
class TrainingRays:
    """Every training pixel as a ray, in NeRF coordinates."""

    directions: torch.Tensor
    """(P, 3) unit directions."""
    frame: torch.Tensor
    """(P,) index into `origins` / `rows` of the pixel's frame."""
    rgb: torch.Tensor
    """(P, 3) target colour."""
    origins: torch.Tensor
    """(F, 3) camera centre of each training frame."""
    rows: torch.Tensor
    """(F,) embedding row of each training frame."""
    depth: torch.Tensor | None = None
    """(P,) distance along each ray to the surface from the scene's depth maps, NeRF units (NaN where the map has
    no value); None when not loaded."""

    def __len__(self) -> int:
        return self.directions.shape[0]

    def to(self, device: torch.device | str) -> TrainingRays:
        return TrainingRays(
            directions=self.directions.to(device), frame=self.frame.to(device), rgb=self.rgb.to(device),
            origins=self.origins.to(device), rows=self.rows.to(device),
            depth=None if self.depth is None else self.depth.to(device),
        )


@dataclass
class EvalResult:
    """Held-out PSNR."""

    psnr_db: float
    """PSNR of the pooled squared error over all evaluated views."""
    view_psnr_db: list[float]
    """PSNR per view."""
    frames: list[int]
    """Scene frame indices evaluated."""


@dataclass
class TrainResult:
    """Summary of a finished (or stopped) run."""

    steps: int
    """Optimiser steps done in total (including resumed ones)."""
    seconds: float
    """Training wall time in total, evaluation excluded."""
    rays_per_second: float
    """Training rays per second over this session."""
    samples_per_ray: float
    """Mean field evaluations per training ray over this session (coarse + fine)."""
    eval: EvalResult | None
    """Final held-out evaluation (None when the scene has no test or val frames)."""
    checkpoint: Path | None
    """Where the final checkpoint was written."""
    stopped: bool = False
    """True when `should_stop` ended the run early (no final evaluation; the checkpoint holds the steps done)."""


def wait_for_device(device: torch.device) -> None:
    """Block until the work queued on `device` has run. CUDA queues kernels and returns at once, so without
    this a step's wall time is only its kernel launches (the backward pass and Adam of the hierarchical path,
    which never reads a value back, would run outside it); the CPU has nothing queued."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def load_training_rays(scene: Scene, model: NerfW, bounds: SceneBounds, downscale: int,
                       with_depth: bool = False) -> TrainingRays:
    """All pixels of the train split as rays (images shrunk by `downscale` with box averaging); with_depth also
    reads each ray's distance to the surface from the scene's depth maps (ValueError when the scene has none)."""
    if with_depth and scene.depths is None:
        raise ValueError(f"train.lambda_depth: scene {scene.name!r} has no depth maps (only 7-Scenes' reader "
                         f"provides them); set lambda_depth to 0")
    frames = scene.indices("train")
    directions, frame_of, colours, origins, depths = [], [], [], [], []
    for k, i in enumerate(frames):
        image, camera = _downscaled(scene.image(int(i)), scene.intrinsics[int(i)], downscale)
        rays = camera_rays(bounds.normalization.poses_to_nerf(scene.poses[int(i)]), camera)
        directions.append(torch.as_tensor(rays.directions, dtype=torch.float32))
        colours.append(torch.as_tensor(image.reshape(-1, 3), dtype=torch.float32))
        frame_of.append(torch.full((len(rays),), k, dtype=torch.int32))
        origins.append(rays.origins[0])
        if with_depth:
            depths.append(torch.as_tensor(ray_distances(scene, int(i), downscale, rays.depth_scale, bounds),
                                          dtype=torch.float32))
    return TrainingRays(
        directions=torch.cat(directions),
        frame=torch.cat(frame_of),
        rgb=torch.cat(colours),
        origins=torch.as_tensor(np.stack(origins), dtype=torch.float32),
        rows=model.rows_of(scene.appearance_ids[frames]).cpu(),
        depth=torch.cat(depths) if with_depth else None,
    )


def ray_distances(scene: Scene, frame: int, downscale: int, depth_scale: np.ndarray, bounds: SceneBounds) -> np.ndarray:
    """(P,) distance along each pixel's unit ray to the surface, NeRF units, NaN where the depth map has none.

    A depth map holds z along the optical axis; a unit ray whose camera-frame z component is `depth_scale`
    reaches depth z after z / depth_scale.
    """
    depth = scene.depth(frame)
    assert depth is not None
    shrunk = shrink_depth(depth, downscale).reshape(-1)  # (P,) scene units
    if shrunk.shape[0] != depth_scale.shape[0]:
        raise ValueError(f"frame {frame}: depth map is {depth.shape[1]}x{depth.shape[0]}, which does not match its "
                         f"image at downscale {downscale}")
    return shrunk / depth_scale * bounds.normalization.scale


def _downscaled(image: np.ndarray, camera: Intrinsics, factor: int) -> tuple[np.ndarray, Intrinsics]:
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"image is {image.shape[1]}x{image.shape[0]} but its intrinsics say {camera.width}x{camera.height}"
        )
    if factor == 1:
        return image, camera
    h, w = camera.height // factor * factor, camera.width // factor * factor
    pooled = F.avg_pool2d(torch.as_tensor(image[:h, :w]).permute(2, 0, 1)[None], factor)[0].permute(1, 2, 0)
    cropped = dataclasses.replace(camera, width=w, height=h)
    return pooled.numpy(), cropped.resized(w // factor, h // factor)


@contextmanager
def deterministic_algorithms(enabled: bool) -> Iterator[None]:
    """torch's deterministic algorithms while the block runs, then the caller's setting again.

    On a CPU the backward of indexing a tensor with tensors (the hash tables' `table[index]`, the samples' packed
    `[rows, cols]`) and `index_put_(accumulate=True)` add from several threads with atomics, so their sums round
    in whatever order the threads ran: a loaded machine trains a different NeRF from the same seed (measured on
    the demo's world: 80 steps at 2 threads beside 2 busy processes gave other weights than on the quiet machine,
    and the same with deterministic algorithms, at the same speed; bench/results/nerf_determinism.json).
    """
    before = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    if enabled and not before:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only)


class Trainer:
    """Trains a NerfW on a scene; `fit()` runs until iterations or max_seconds are used up."""

    def __init__(
        self, scene: Scene, config: NerfConfig, out: str | Path | None = None, device: torch.device | str | None = None,
        progress: bool | None = None, log: Callable[[str], None] | None = None,
    ) -> None:
        self.scene = scene
        self.config = config
        self.out = None if out is None else Path(out)
        self.device = torch.device(device) if device is not None else default_device()
        self.progress = sys.stderr.isatty() if progress is None else progress
        self.log = log or (lambda message: None)
        tc = config.train
        torch.manual_seed(tc.seed)
        self.bounds = fit_scene_bounds(scene, tc.near, tc.far)
        train_ids = sorted({int(a) for a in scene.appearance_ids[scene.indices("train")]})
        self.model = NerfW(config, train_ids, aabb=self.bounds.aabb).to(self.device)
        self.rays = load_training_rays(scene, self.model, self.bounds, tc.downscale,
                                       with_depth=tc.lambda_depth > 0).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=tc.lr, eps=tc.adam_eps)
        self.generator = torch.Generator(device=self.device).manual_seed(tc.seed)
        self.step = 0
        self.elapsed = 0.0
        self.samples_evaluated = 0
        self.rays_trained = 0
        self.batch_rays = tc.batch_rays
        self.history: list[dict[str, float]] = []

    @classmethod
    def resume(
        cls, checkpoint: str | Path, scene: Scene, config: NerfConfig | None = None, out: str | Path | None = None,
        device: torch.device | str | None = None, progress: bool | None = None,
        log: Callable[[str], None] | None = None,
    ) -> Trainer:
        """Continue a run from its checkpoint; `config` may change only the train section."""
        loaded = load_checkpoint(checkpoint)
        saved = loaded.model.config
        if config is not None and config.replace(train=saved.train) != saved:
            raise NerfCheckpointError(checkpoint, "resume: only the train section of the config may change")
        trainer = cls(scene, saved if config is None else config, out or checkpoint, device, progress, log)
        if trainer.bounds != loaded.bounds or trainer.model.appearance_ids != loaded.model.appearance_ids:
            raise NerfCheckpointError(checkpoint, f"resume: the checkpoint was trained on another scene "
                                                  f"({loaded.scene_name!r}) or other bounds")
        trainer.model.load_state_dict(loaded.model.state_dict())
        state = load_train_state(checkpoint)
        if state is not None:
            trainer._restore(state)
        return trainer

    # ---- one step -----------------------------------------------------------------------
    def sample_batch(self) -> tuple[RayBatch, torch.Tensor]:
        """A random batch of training rays with their embeddings (gradients reach the embeddings) and colours."""
        rays, rgb, _ = self._draw_batch()
        return rays, rgb

    def _draw_batch(self) -> tuple[RayBatch, torch.Tensor, torch.Tensor | None]:
        """`sample_batch` plus the batch's (R,) measured distances (None when no depth was loaded)."""
        pick = torch.randint(0, len(self.rays), (self.batch_rays,), generator=self.generator, device=self.device)
        frame = self.rays.frame[pick].long()
        rows = self.rays.rows[frame]
        n = pick.shape[0]
        model = self.model
        rays = RayBatch(
            origins=self.rays.origins[frame],
            directions=self.rays.directions[pick],
            near=torch.full((n,), self.bounds.near, device=self.device),
            far=torch.full((n,), self.bounds.far, device=self.device),
            appearance=None if model.embedding_appearance is None else model.embedding_appearance(rows),
            transient=None if model.embedding_transient is None else model.embedding_transient(rows),
        )
        return rays, self.rays.rgb[pick], None if self.rays.depth is None else self.rays.depth[pick]

    def train_step(self) -> NerfWLoss:
        """Update the occupancy grid when due, then one optimiser step on one batch."""
        tc, oc = self.config.train, self.config.occupancy
        if self.model.occupancy is not None and self.step % oc.update_every == 0:
            self.model.update_occupancy(self.generator)
        self._set_learning_rate()
        rays, target, depth = self._draw_batch()
        output = self.model(rays, perturb=self.config.sampling.perturb, generator=self.generator)
        loss = nerfw_loss(output, target, tc.lambda_u, tc.lambda_distortion, self.bounds.far,
                          tc.lambda_depth, depth)
        self.optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        self.optimizer.step()
        self.step += 1
        self.samples_evaluated += output.samples_evaluated
        self.rays_trained += target.shape[0]
        self._resize_batch(output.samples_evaluated)
        return loss

    def _resize_batch(self, samples_evaluated: int) -> None:
        """nerfacc's dynamic batch: rescale the ray count towards target_samples per step."""
        tc = self.config.train
        if tc.target_samples is None:
            return
        wanted = self.batch_rays * tc.target_samples / max(samples_evaluated, 1)
        self.batch_rays = int(min(max(round(wanted), tc.min_batch_rays), tc.max_batch_rays))

    def _set_learning_rate(self) -> None:
        """Cosine decay from lr to lr_final over the iterations. Steps only, never wall time, so a run
        is the same on a loaded machine as on a quiet one; max_seconds only stops it early."""
        tc = self.config.train
        progress = min(self.step / max(tc.iterations - 1, 1), 1.0)
        lr = tc.lr_final + 0.5 * (tc.lr - tc.lr_final) * (1 + math.cos(math.pi * progress))
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    # ---- the loop -----------------------------------------------------------------------
    def fit(self, final_eval: bool = True, on_step: Callable[[int, float], None] | None = None,
            should_stop: StopFn | None = None,
            on_checkpoint: Callable[[int, Path], None] | None = None) -> TrainResult:
        """Train, checkpoint and evaluate as configured; returns a summary.

        final_eval=False skips the held-out evaluation at the end (result.eval is then None). on_step(step,
        elapsed_s) after every step (progress reports). should_stop() before every step and every evaluated
        view: True ends the run there (result.stopped; no final evaluation, the checkpoint is still written, so
        a resume continues from the steps done). on_checkpoint(step, folder) after every periodic checkpoint
        (every `train.checkpoint_every` steps; not the final one), e.g. to copy it where a resume finds it.
        """
        with deterministic_algorithms(self.config.train.deterministic and self.device.type == "cpu"):
            return self._fit(final_eval, on_step, should_stop, on_checkpoint)

    def _fit(self, final_eval: bool, on_step: Callable[[int, float], None] | None, should_stop: StopFn | None,
             on_checkpoint: Callable[[int, Path], None] | None) -> TrainResult:
        tc = self.config.train
        start_rays, session_time, stopped = self.rays_trained, 0.0, False
        bar = tqdm(total=tc.iterations, initial=self.step, desc="nerf train", unit="it", disable=not self.progress)
        while self.step < tc.iterations and (tc.max_seconds is None or self.elapsed < tc.max_seconds):
            if should_stop is not None and should_stop():
                stopped = True
                self.log(f"stopped at step {self.step} of {tc.iterations}")
                break
            began = time.perf_counter()
            loss = self.train_step()
            wait_for_device(self.device)
            spent = time.perf_counter() - began
            self.elapsed += spent
            session_time += spent
            bar.update(1)
            if on_step is not None:
                on_step(self.step, self.elapsed)
            bar.set_postfix(loss=f"{float(loss.total.detach()):.4f}", psnr=f"{psnr(float(loss.mse)):.2f}")
            if tc.eval_every and self.step % tc.eval_every == 0 and self.step < tc.iterations:
                try:
                    self._record(self.evaluate(should_stop))
                except Stopped:
                    stopped = True
                    break
            if self.out is not None and tc.checkpoint_every and self.step % tc.checkpoint_every == 0 \
                    and self.step < tc.iterations:
                folder = self.save()
                if on_checkpoint is not None:
                    on_checkpoint(self.step, folder)
        bar.close()
        result = None
        if final_eval and not stopped:
            try:
                result = self.evaluate(should_stop)
            except Stopped:
                stopped = True
        self._record(result)
        path = self.save() if self.out is not None else None
        rays = self.rays_trained - start_rays
        return TrainResult(
            steps=self.step, seconds=self.elapsed, rays_per_second=rays / session_time if session_time else 0.0,
            samples_per_ray=self.samples_evaluated / rays if rays else 0.0, eval=result, checkpoint=path,
            stopped=stopped,
        )

    def _record(self, result: EvalResult | None) -> None:
        if result is None:
            return
        grid = self.model.occupancy
        entry = {"step": self.step, "seconds": self.elapsed, "psnr_db": result.psnr_db}
        if grid is not None:
            entry["occupied_fraction"] = grid.occupied_fraction
        self.history.append(entry)
        occupied = f", grid {100 * grid.occupied_fraction:.1f}% occupied" if grid is not None else ""
        self.log(f"step {self.step}: held-out PSNR {result.psnr_db:.2f} dB after {self.elapsed:.0f} s{occupied}")

    # ---- evaluation -----------------------------------------------------------------------
    def evaluation_frames(self) -> np.ndarray:
        """Up to eval_views test frames (val when there is no test split), evenly spread."""
        frames = self.scene.indices("test")
        if len(frames) == 0:
            frames = self.scene.indices("val")
        count = min(self.config.train.eval_views, len(frames))
        if count == 0:
            return frames[:0]
        return frames[np.linspace(0, len(frames) - 1, count).round().astype(int)]

    def evaluation_appearance(self, frame: int) -> int:
        """The frame's appearance id when it was trained, else the nearest training camera's."""
        own = int(self.scene.appearance_ids[frame])
        if own in set(self.model.appearance_ids):
            return own
        train = self.scene.indices("train")
        distance = np.linalg.norm(self.scene.camera_centres[train] - self.scene.camera_centres[frame], axis=-1)
        return int(self.scene.appearance_ids[train[int(np.argmin(distance))]])

    def evaluate(self, should_stop: StopFn | None = None) -> EvalResult | None:
        """PSNR of static renders of the held-out frames against their images; Stopped when should_stop() answers
        True before a view."""
        frames = self.evaluation_frames()
        if len(frames) == 0:
            return None
        renderer = NerfRenderer(self.model, self.bounds, chunk=self.config.train.chunk_rays, device=self.device)
        errors, view_psnr = [], []
        for i in frames:
            if should_stop is not None and should_stop():
                self.model.train()
                raise Stopped("stopped during the held-out evaluation")
            image, camera = _downscaled(self.scene.image(int(i)), self.scene.intrinsics[int(i)],
                                        self.config.train.downscale)
            view = renderer.render_view(self.scene.poses[i], camera, self.evaluation_appearance(int(i)))
            mse = float(np.mean((view.rgb - image) ** 2))
            errors.append(mse)
            view_psnr.append(psnr(mse))
        self.model.train()
        return EvalResult(psnr(float(np.mean(errors))), view_psnr, [int(i) for i in frames])

    # ---- checkpoints ---------------------------------------------------------------------
    def save(self, out: str | Path | None = None) -> Path:
        """Write the model and the training state (for resume)."""
        target = Path(out) if out is not None else self.out
        if target is None:
            raise ValueError("save: no output folder given")
        state = TrainState(self.step, self.elapsed, self._state_tensors(), list(self.history))
        return save_checkpoint(target, self.model, self.bounds, self.scene.name, state)

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {"generator": self.generator.get_state(), "batch_rays": torch.tensor(self.batch_rays),
                   "rays_trained": torch.tensor(self.rays_trained)}
        names = {id(p): n for n, p in self.model.named_parameters()}
        for group in self.optimizer.param_groups:
            for param in group["params"]:
                for key, value in self.optimizer.state.get(param, {}).items():
                    tensors[f"adam.{names[id(param)]}.{key}"] = torch.as_tensor(value)
        return tensors

    def _restore(self, state: TrainState) -> None:
        self.step, self.elapsed, self.history = state.step, state.elapsed_s, list(state.history)
        if "generator" in state.tensors:
            saved = state.tensors["generator"]
            if saved.numel() == self.generator.get_state().numel():
                self.generator.set_state(saved)
            else:  # another device kind's generator (CUDA's Philox state is 16 bytes, the CPU's Mersenne Twister 5056)
                seed = int(np.random.SeedSequence([self.config.train.seed, self.step]).generate_state(1)[0])
                self.generator.manual_seed(seed)
                self.log(f"resume: the random generator was saved on another kind of device; batches and jitter "
                         f"from step {self.step} on are drawn from seed {seed}, not the saved stream")
        if "batch_rays" in state.tensors:
            self.batch_rays = int(state.tensors["batch_rays"])
            self.rays_trained = int(state.tensors["rays_trained"])
        for name, param in self.model.named_parameters():
            moments = {key: state.tensors[f"adam.{name}.{key}"] for key in ("step", "exp_avg", "exp_avg_sq")
                       if f"adam.{name}.{key}" in state.tensors}
            if moments:
                self.optimizer.state[param] = {k: v.to(param.device) if k != "step" else v for k, v in moments.items()}


def train_nerf(
    scene: Scene, config: NerfConfig, out: str | Path | None = None, device: torch.device | str | None = None,
    progress: bool | None = None, resume: bool = False, log: Callable[[str], None] | None = None,
    should_stop: StopFn | None = None,
) -> TrainResult:
    """Train (or, with resume and an existing checkpoint at `out`, continue) and return the summary;
    `should_stop` as in `Trainer.fit` (result.stopped)."""
    if resume and out is not None and (Path(out) / "checkpoint.json").is_file():
        trainer = Trainer.resume(out, scene, config, out, device, progress, log)
    else:
        trainer = Trainer(scene, config, out, device, progress, log)
    return trainer.fit(should_stop=should_stop)
