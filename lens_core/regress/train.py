"""Training CoordiNet on real plus synthetic images (LENS sec. 3.5), with checkpoints and resume.

    result = train_regressor(real_scene, [synthetic_scene], regress_preset("cpu"), "out/regress")
    result.history[-1].loss, result.test_errors.median_translation_m
    estimate = result.regressor.localize(images)     # PoseEstimate: poses and covariances

The real scene's "train" frames and every frame of each synthetic scene are mixed at random
into mini-batches (`MixedBatchSampler`); the pose targets are normalised by the real training
cameras (`fit_pose_normalization`). Every epoch's batches, augmentation and stochastic depth
are seeded by (seed, epoch), and the optimiser state is saved with the weights, so a resumed
run continues exactly as an uninterrupted one. Checkpoints (lens_core.regress.checkpoint) are
written at epoch ends; stopping through `should_stop` drops the unfinished epoch from them.
After the last epoch the real scene's test split is evaluated and its error CDF written to
`error_cdf.png` beside the checkpoint. With a `stream` (lens_core.regress.streaming) the synthetic set grows
between epochs while the schedule stays the batch run's.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from lens_core.datasets import Scene
from lens_core.metrics import PoseErrors
from lens_core.regress.augment import augment_batch
from lens_core.regress.checkpoint import WEIGHTS_FILE as CHECKPOINT_WEIGHTS
from lens_core.regress.checkpoint import (
    RegressCheckpoint,
    has_checkpoint,
    load_model_weights,
    load_optimizer_state,
    read_checkpoint,
    save_checkpoint,
)
from lens_core.regress.config import RegressConfig, TrainConfig, regress_preset
from lens_core.regress.data import MixedBatchSampler, PoseDataset, PoseSample, fit_pose_normalization, mixed_dataset
from lens_core.regress.errors import RegressError
from lens_core.regress.evaluate import PoseEstimate, PoseRegressor, evaluate, plot_error_cdf
from lens_core.regress.loss import PoseLoss, heteroscedastic_loss
from lens_core.regress.model import CoordiNet, default_device, recalibrate_batchnorm
from lens_core.regress.streaming import (
    StreamUpdate,
    SyntheticStream,
    check_stream,
    streaming_real_probability,
    streaming_step_budget,
)

CDF_PLOT_FILE = "error_cdf.png"


@dataclass
class EpochRecord:
    """What one epoch did (kept in the checkpoint's history)."""

    epoch: int
    """Epochs completed, counting this one (1-based)."""
    steps: int
    """Optimiser steps completed in the whole run."""
    loss: float
    """Mean heteroscedastic loss over the epoch's batches."""
    translation_loss: float
    """Mean translation term."""
    rotation_loss: float
    """Mean rotation term."""
    translation_error: float
    """Mean translation error |t - t_hat| on the (augmented) training batches, scene units."""
    rotation_error_deg: float
    """Mean training rotation error, degrees."""
    lr: float
    """Learning rate of the epoch's last step."""
    seconds: float
    """Wall time of the epoch's training steps."""
    images_per_s: float
    """Training throughput."""
    eval_translation_m: float | None = None
    """Median translation error on the evaluation split (metres, or scene units when not metric)."""
    eval_rotation_deg: float | None = None
    """Median rotation error on the evaluation split, degrees."""
    synthetic_frames: int = 0
    """Synthetic frames the epoch drew from (a streaming run's set grows between epochs)."""
    dataset_version: int | None = None
    """The stream's dataset version the epoch trained on (None: not a streaming run)."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpochRecord:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class TrainedRegressor:
    """The result of `train_regressor`."""

    regressor: PoseRegressor
    """The trained network and its pose normalisation (eval mode)."""
    config: RegressConfig
    """The configuration it was trained with."""
    history: list[EpochRecord]
    """One record per completed epoch, including those before a resume."""
    folder: Path
    """The checkpoint folder."""
    epoch: int
    """Epochs completed."""
    test_errors: PoseErrors | None
    """Errors on the real scene's evaluation split after the last epoch (None when it has no frames
    or the run was stopped)."""
    stopped: bool = False
    """True when `should_stop` ended the run early."""

    def localize(self, images: np.ndarray | Sequence[np.ndarray], batch_size: int = 32) -> PoseEstimate:
        """Poses of RGB images (PoseRegressor.localize)."""
        return self.regressor.localize(images, batch_size)


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _learning_rate(config: RegressConfig, step: int, total_steps: int) -> float:
    """Cosine decay from lr to lr_final over the whole run."""
    train = config.train
    progress = min(step / max(total_steps - 1, 1), 1.0)
    return train.lr_final + 0.5 * (train.lr - train.lr_final) * (1 + math.cos(math.pi * progress))


def _check_scenes(real: Scene, synthetic: Sequence[Scene]) -> Scene:
    """The real training frames; the synthetic scenes must share the real scene's units."""
    if len(real.indices("train")) == 0:
        raise RegressError(f"scene {real.name!r}", "has no 'train' frames to learn from")
    for scene in synthetic:
        if scene.metric_scale is not None and real.metric_scale is not None and not math.isclose(
            scene.metric_scale, real.metric_scale, rel_tol=1e-6
        ):
            raise RegressError(
                f"synthetic scene {scene.name!r}",
                f"metric_scale {scene.metric_scale} differs from the real scene's {real.metric_scale}; "
                "synthetic views must be posed in the real scene's frame",
            )
    return real.split_scene("train")


def _cuda_devices(device: torch.device) -> list[int]:
    return [device.index or 0] if device.type == "cuda" else []


def _resolve_config(config: RegressConfig | None, saved: RegressConfig | None, folder: Path) -> RegressConfig:
    if saved is None:
        return config or regress_preset("paper" if torch.cuda.is_available() else "cpu")
    if config is None:
        return saved
    if config.model != saved.model:
        raise RegressError(folder, "resume: the given model config differs from the checkpoint's; "
                                   "resume with the same model settings (training settings may change)")
    return config


def train_regressor(
    real: Scene,
    synthetic: Sequence[Scene] = (),
    config: RegressConfig | None = None,
    out_dir: str | Path = "regress",
    resume: bool = False,
    backbone_weights: str | Path | None = None,
    device: torch.device | str | None = None,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
    on_epoch: Callable[[EpochRecord], None] | None = None,
    on_step: Callable[[int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    stream: SyntheticStream | None = None,
) -> TrainedRegressor:
    """Train CoordiNet on `real`'s train split plus every frame of `synthetic`; checkpoints in `out_dir`.

    config: None means the checkpoint's when resuming, else the "paper" preset on CUDA and the
    "cpu" preset otherwise. resume: continue the checkpoint in `out_dir` (a fresh run when there
    is none); without it an existing checkpoint there is an error. backbone_weights: a local
    .safetensors / .pth file for the backbone of a fresh run. on_step(step, total_steps) after
    every optimiser step; on_epoch(record) after every epoch; should_stop() before every step (and while a
    stream is waited for). stream: synthetic frames that arrive during the run, taken at epoch boundaries
    (lens_core.regress.streaming: same steps as a batch run over the planned set, the last `final_share` of them
    on the complete set); `synthetic` is then what exists at the start.
    """
    say = log or (lambda message: None)
    run = _Run.start(real, synthetic, config, Path(out_dir), resume, backbone_weights, device, say, stream)
    disable = not sys.stderr.isatty() if progress is None else not progress
    stopped = False
    with tqdm(total=run.total_steps, initial=min(run.step, run.total_steps), desc="regress train", unit="step",
              disable=disable) as bar:
        for epoch in range(run.start_epoch, run.config.train.epochs):
            if stream is not None and not run.follow(stream, should_stop, say):
                say(f"stopped before epoch {epoch + 1} while waiting for synthetic views")
                stopped = True
                break
            record = run.train_epoch(epoch, bar, on_step, should_stop)
            if record is None:
                say(f"stopped during epoch {epoch + 1}; the checkpoint keeps epoch {epoch}")
                stopped = True
                break
            out_of_time = run.out_of_time(record.seconds)
            run.end_epoch(record, last=out_of_time or epoch + 1 == run.config.train.epochs)
            if on_epoch is not None:
                on_epoch(record)
            if out_of_time:
                say(f"max_seconds = {run.config.train.max_seconds} reached after epoch {record.epoch}")
                break
    test_errors = None if stopped else run.finish(say)
    run.model.eval()
    return TrainedRegressor(run.regressor, run.config, run.history, run.folder, run.epochs_done, test_errors, stopped)


@dataclass
class _Run:
    """The state of one training run."""

    config: RegressConfig
    folder: Path
    real: Scene
    real_frames: int
    synthetic_frames: int
    regressor: PoseRegressor
    device: torch.device
    sampler: MixedBatchSampler
    loader: DataLoader
    optimizer: torch.optim.Optimizer
    history: list[EpochRecord]
    start_epoch: int
    datasets: list[PoseDataset] = dataclasses.field(default_factory=list)
    """The real dataset, then one per synthetic scene (kept when a stream adds scenes: their image caches too)."""
    stream_version: int | None = None
    """The stream's dataset version taken last (None: not a streaming run)."""
    stream_complete: bool = True
    """Whether the stream has handed out every planned view."""

    @property
    def model(self) -> CoordiNet:
        return self.regressor.model

    @property
    def total_steps(self) -> int:
        return self.config.train.epochs * len(self.sampler)

    @property
    def step(self) -> int:
        return self.history[-1].steps if self.history else 0

    @property
    def epochs_done(self) -> int:
        return self.history[-1].epoch if self.history else 0

    @property
    def eval_scene(self) -> Scene | None:
        return self.real if len(self.real.indices(self.config.train.eval_split)) else None

    @classmethod
    def start(cls, real: Scene, synthetic: Sequence[Scene], config: RegressConfig | None, folder: Path, resume: bool,
              backbone_weights: str | Path | None, device: torch.device | str | None,
              say: Callable[[str], None], stream: SyntheticStream | None = None) -> _Run:
        """Build the model, data and optimiser, fresh or from the checkpoint in `folder` (with a stream: the steps
        per epoch of the planned set, and the real share of what exists now)."""
        real_train = _check_scenes(real, synthetic)
        saved = read_checkpoint(folder) if has_checkpoint(folder) else None
        if saved is not None and not resume:
            raise RegressError(folder, "already holds a checkpoint; resume it or choose another folder")
        config = _resolve_config(config, None if saved is None else saved.config, folder)
        if stream is not None:
            check_stream(stream)
            if config.train.steps_per_epoch is None:  # the batch run's epoch over the complete set
                planned = len(real_train) + stream.planned_frames
                config = config.replace(train={"steps_per_epoch": math.ceil(planned / config.train.batch_size)})
        device = torch.device(device) if device is not None else default_device()
        synthetic_frames = sum(len(s) for s in synthetic)
        with torch.random.fork_rng(devices=_cuda_devices(device)):
            torch.manual_seed(config.train.seed)
            model = CoordiNet(config.model, backbone_weights, initial_weights=saved is None)
        if saved is None:
            normalization = fit_pose_normalization(real_train.poses, config.model.translation_radius, real.metric_scale)
        else:
            _check_resume(saved, len(real_train), None if stream is not None else synthetic_frames)
            load_model_weights(model, folder / CHECKPOINT_WEIGHTS)
            normalization = saved.normalization
            say(f"resuming {folder} at epoch {saved.epoch}")
        regressor = PoseRegressor(model.to(device), normalization)
        size, train = config.model.image_size, config.train
        datasets = [PoseDataset(real_train, normalization, size),
                    *(PoseDataset(scene, normalization, size) for scene in synthetic)]
        real_probability = train.real_probability if synthetic_frames else 1.0
        if stream is not None:
            real_probability = streaming_real_probability(train.real_probability, synthetic_frames,
                                                          stream.planned_frames, len(real_train))
        sampler, loader = _mixed_batches(datasets, train, train.steps_per_epoch, real_probability, device)
        optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
        if train.real_probability is not None and train.real_probability < 1 and not synthetic_frames and not stream:
            say(f"real_probability = {train.real_probability} but no synthetic scenes: every image is real")
        if saved is not None and not load_optimizer_state(optimizer, saved):
            say(f"{folder}: no optimiser state saved; the moments restart from zero")
        say(f"CoordiNet {config.model.backbone} at {size[0]}x{size[1]} on {device}: {len(real_train)} real + "
            f"{synthetic_frames} synthetic frames, real share {sampler.real_probability:.3f}, "
            f"{len(sampler)} batches of {train.batch_size} per epoch")
        history = [] if saved is None else [EpochRecord.from_dict(r) for r in saved.history]
        return cls(config, folder, real, len(real_train), synthetic_frames, regressor, device, sampler, loader,
                   optimizer, history, 0 if saved is None else saved.epoch, datasets,
                   None if stream is None else 0, stream is None)

    def follow(self, stream: SyntheticStream, should_stop: Callable[[], bool] | None,
               say: Callable[[str], None]) -> bool:
        """Before an epoch: take what the stream has; while the set is incomplete and this epoch would end past the
        step budget of the data that exists (lens_core.regress.streaming), wait for more. False when `should_stop`
        ended the wait."""
        self.grow(stream.poll(), stream, say)
        waited = False
        while not self.stream_complete and self.step + len(self.sampler) > streaming_step_budget(
                self.total_steps, stream.final_share, self.real_frames, self.synthetic_frames, stream.planned_frames):
            if should_stop is not None and should_stop():
                return False
            if not waited:
                say(f"step {self.step}: waiting for more synthetic views ({self.synthetic_frames} of "
                    f"{stream.planned_frames} so far)")
                waited = True
            stream.wait()
            self.grow(stream.poll(), stream, say)
        return True

    def grow(self, update: StreamUpdate, stream: SyntheticStream, say: Callable[[str], None]) -> None:
        """Add the update's scenes to the data (same normalisation, same steps per epoch) and re-mix the batches."""
        self.stream_complete = update.complete
        self.stream_version = update.version
        if not update.scenes:
            return
        _check_scenes(self.real, update.scenes)
        size, train = self.config.model.image_size, self.config.train
        normalization = self.regressor.normalization
        self.datasets.extend(PoseDataset(scene, normalization, size) for scene in update.scenes)
        self.synthetic_frames = sum(len(dataset) for dataset in self.datasets[1:])
        real_probability = streaming_real_probability(train.real_probability, self.synthetic_frames,
                                                      stream.planned_frames, self.real_frames)
        self.sampler, self.loader = _mixed_batches(self.datasets, train, len(self.sampler), real_probability,
                                                   self.device)
        say(f"dataset version {update.version}: {self.synthetic_frames} of {stream.planned_frames} synthetic frames"
            f"{' (complete)' if update.complete else ''}, real share {real_probability:.3f}")

    def out_of_time(self, more_seconds: float = 0.0) -> bool:
        """Whether the training time of the recorded epochs plus `more_seconds` reached max_seconds."""
        limit = self.config.train.max_seconds
        return limit is not None and sum(r.seconds for r in self.history) + more_seconds >= limit

    def train_epoch(self, epoch: int, bar: tqdm, on_step: Callable[[int, int], None] | None,
                    should_stop: Callable[[], bool] | None) -> EpochRecord | None:
        """One pass of mini-batches, seeded by (seed, epoch); None when `should_stop` ended it."""
        train = self.config.train
        self.sampler.set_epoch(epoch)
        generator = torch.Generator().manual_seed(_seed(train.seed, epoch, 1))
        step, images, lr = self.step, 0, train.lr
        sums = np.zeros(5)
        started = time.perf_counter()
        self.model.train()
        with torch.random.fork_rng(devices=_cuda_devices(self.device)):
            torch.manual_seed(_seed(train.seed, epoch, 2))  # stochastic depth inside the backbone
            for batch in self.loader:
                if should_stop is not None and should_stop():
                    return None
                lr = _learning_rate(self.config, step, self.total_steps)
                loss = self.train_step(batch, lr, generator)
                step += 1
                images += batch.image.shape[0]
                sums += [loss.total.item(), loss.translation.item(), loss.rotation.item(),
                         loss.translation_error.item() / self.regressor.normalization.scale,
                         math.degrees(loss.rotation_error.item())]
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{loss.total.item():.3f}")
                if on_step is not None:
                    on_step(step, self.total_steps)
        seconds = time.perf_counter() - started
        means = (sums / max(len(self.sampler), 1)).tolist()
        return EpochRecord(epoch + 1, step, *means, lr=lr, seconds=seconds, images_per_s=images / max(seconds, 1e-9),
                           synthetic_frames=self.synthetic_frames, dataset_version=self.stream_version)

    def train_step(self, batch: PoseSample, lr: float, generator: torch.Generator) -> PoseLoss:
        """One optimiser step on an augmented batch."""
        model_config, train = self.config.model, self.config.train
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        images = augment_batch(batch.image.to(self.device, non_blocking=True), train.augment, generator)
        prediction = self.model(images)
        loss = heteroscedastic_loss(prediction, batch.translation.to(self.device), batch.quaternion.to(self.device),
                                    model_config.translation_weight, model_config.rotation_weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        if train.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), train.grad_clip)
        self.optimizer.step()
        return loss

    def end_epoch(self, record: EpochRecord, last: bool) -> None:
        """Keep the record; evaluate and checkpoint at the configured intervals (the last epoch in `finish`)."""
        train = self.config.train
        if self.eval_scene is not None and not last and train.eval_every and record.epoch % train.eval_every == 0:
            self.recalibrate()
            errors = evaluate(self.regressor, self.eval_scene, train.eval_split, progress=False)
            record.eval_translation_m = errors.median_translation_m
            record.eval_rotation_deg = errors.median_rotation_deg
        self.history.append(record)
        if not last and train.checkpoint_every and record.epoch % train.checkpoint_every == 0:
            self.save()

    def finish(self, say: Callable[[str], None]) -> PoseErrors | None:
        """Evaluate the real scene's evaluation split, plot its error CDF, write the final checkpoint."""
        train = self.config.train
        self.recalibrate()
        errors, evaluation = None, None
        if self.eval_scene is not None:
            errors = evaluate(self.regressor, self.eval_scene, train.eval_split, progress=False)
            metric = self.real.metric_scale is not None
            evaluation = {
                "split": train.eval_split, "frames": int(errors.translation_m.size),
                "median_translation_m": errors.median_translation_m,
                "median_rotation_deg": errors.median_rotation_deg, "metric": metric,
            }
            if self.history:
                self.history[-1].eval_translation_m = errors.median_translation_m
                self.history[-1].eval_rotation_deg = errors.median_rotation_deg
            plot_error_cdf(errors, self.folder / CDF_PLOT_FILE, title=f"{self.real.name} ({train.eval_split})",
                           translation_unit="m" if metric else "units")
            say(f"{train.eval_split}: median {errors.median_translation_m:.3f} {'m' if metric else 'units'}, "
                f"{errors.median_rotation_deg:.2f} deg over {evaluation['frames']} frames")
        self.save(evaluation)
        return errors

    def recalibrate(self) -> None:
        """Recompute BatchNorm statistics over up to batchnorm_images training images (seeded, no augmentation)."""
        train = self.config.train
        wanted = min(train.batchnorm_images, self.real_frames + self.synthetic_frames)
        if wanted == 0:
            return
        sampler = MixedBatchSampler(
            self.real_frames, self.synthetic_frames, train.batch_size, math.ceil(wanted / train.batch_size),
            self.sampler.real_probability, train.fixed_ratio, _seed(train.seed, 3),
        )
        dataset = self.loader.dataset
        batches = (torch.stack([dataset[i].image for i in batch]) for batch in sampler)
        recalibrate_batchnorm(self.model, batches)

    def save(self, evaluation: dict[str, Any] | None = None) -> None:
        save_checkpoint(self.folder, self.regressor, self.config, self.epochs_done,
                        [dataclasses.asdict(r) for r in self.history], self.optimizer, self.real.name,
                        self.real_frames, self.synthetic_frames, evaluation)


def _mixed_batches(datasets: Sequence[PoseDataset], train: TrainConfig, steps_per_epoch: int | None,
                   real_probability: float, device: torch.device) -> tuple[MixedBatchSampler, DataLoader]:
    """The batch sampler and loader over the real dataset (first) and the synthetic ones (LENS sec. 3.5)."""
    synthetic_frames = sum(len(dataset) for dataset in datasets[1:])
    sampler = MixedBatchSampler(len(datasets[0]), synthetic_frames, train.batch_size, steps_per_epoch,
                                real_probability, train.fixed_ratio, train.seed)
    loader = DataLoader(mixed_dataset(datasets[0], datasets[1:]), batch_sampler=sampler, num_workers=train.workers,
                        persistent_workers=train.workers > 0, pin_memory=device.type == "cuda")
    return sampler, loader


def _check_resume(saved: RegressCheckpoint, real_frames: int, synthetic_frames: int | None) -> None:
    """The checkpoint was trained on these frames (synthetic None: a streaming run, whose set grows)."""
    if saved.real_frames != real_frames or synthetic_frames not in (None, saved.synthetic_frames):
        raise RegressError(saved.folder, f"resume: the checkpoint was trained on {saved.real_frames} real and "
                                         f"{saved.synthetic_frames} synthetic frames, not {real_frames} and "
                                         f"{synthetic_frames}")
