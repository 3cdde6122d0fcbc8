"""Training data for CoordiNet: scenes as torch datasets, pose targets, and real/synthetic mixing.

Pose targets live in a normalised frame: camera centre c -> (c - centre) * scale, with the
centre and scale fitted to the real training cameras (a `SceneNormalization`, stored in the
checkpoint so that predictions go back to scene units and metres); the rotation is the
camera-to-world quaternion, w first, w >= 0. Synthetic scenes (LENS's rendered virtual views,
e.g. a folder with a transforms.json read by `lens_core.datasets.load_scene`) share the real
scene's world frame, so they use the same normalisation.

Mixing (LENS sec. 3.5): `MixedBatchSampler` draws every element of a mini-batch from the real
set with probability p and from the synthetic set otherwise, or puts exactly round(p * B)
real images in each batch; draws are seeded per epoch.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import ConcatDataset, Dataset, Sampler

from lens_core.cameras import SceneNormalization, matrix_to_quaternion
from lens_core.datasets import Scene
from lens_core.regress.errors import RegressError


class PoseSample(NamedTuple):
    """One training or evaluation example (a NamedTuple, so DataLoader batches it field by field)."""

    image: torch.Tensor
    """(3, H, W) float32 in [0, 1], at the network's input size."""
    translation: torch.Tensor
    """(3,) camera centre in the normalised frame."""
    quaternion: torch.Tensor
    """(4,) camera-to-world rotation, w first, w >= 0."""


def fit_pose_normalization(
    train_poses: np.ndarray, radius: float | None, metric_scale: float | None
) -> SceneNormalization:
    """The normalised frame of the targets: training centres fitted into a sphere of `radius`
    (SceneNormalization.fit_cameras), or the identity when `radius` is None."""
    if radius is None:
        return SceneNormalization(metric_scale=metric_scale)
    return SceneNormalization.fit_cameras(np.asarray(train_poses)[:, :3, 3], radius, metric_scale)


def pose_targets(poses: np.ndarray, normalization: SceneNormalization) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 4, 4) camera-to-world -> (N, 3) normalised centres and (N, 4) quaternions, float32."""
    poses = np.asarray(poses, dtype=np.float64)
    translation = normalization.points_to_nerf(poses[:, :3, 3])  # (N, 3)
    quaternion = matrix_to_quaternion(poses[:, :3, :3])  # (N, 4), w >= 0
    return torch.from_numpy(translation).float(), torch.from_numpy(quaternion).float()


def image_to_tensor(image: np.ndarray, size: tuple[int, int], what: str = "image") -> torch.Tensor:
    """(H, W, 3) float in [0, 1] (or uint8) -> (3, height, width) float32, resized with antialiasing."""
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[-1] != 3:
        raise RegressError(what, f"expected an (H, W, 3) RGB image, got shape {array.shape}")
    if array.dtype == np.uint8:
        array = array.astype(np.float32) / 255.0
    tensor = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).permute(2, 0, 1)  # (3, H, W)
    if tuple(tensor.shape[1:]) != tuple(size):
        tensor = F.interpolate(tensor[None], size=size, mode="bilinear", antialias=True, align_corners=False)[0]
    return tensor.clamp(0.0, 1.0)


class PoseDataset(Dataset):
    """The frames of a scene at the network's input size, with their pose targets.

    Resized images are kept as 8-bit (the precision of the PNG / JPEG files they usually come
    from); with `cache` each is loaded and resized once, on first use.
    """

    def __init__(self, scene: Scene, normalization: SceneNormalization, image_size: tuple[int, int],
                 cache: bool = True) -> None:
        self.scene = scene
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.translations, self.quaternions = pose_targets(scene.poses, normalization)  # (N, 3), (N, 4)
        self.cache: list[torch.Tensor | None] | None = [None] * len(scene) if cache else None

    def __len__(self) -> int:
        return len(self.scene)

    def _image_bytes(self, index: int) -> torch.Tensor:  # (3, H, W) uint8
        what = f"scene {self.scene.name!r}: image {self.scene.image_names[index]}"
        image = image_to_tensor(self.scene.image(index), self.image_size, what)
        return torch.round(image * 255).to(torch.uint8)

    def __getitem__(self, index: int) -> PoseSample:
        if self.cache is None:
            stored = self._image_bytes(index)
        else:
            if self.cache[index] is None:
                self.cache[index] = self._image_bytes(index)
            stored = self.cache[index]
        image = stored.float() / 255.0
        return PoseSample(image, self.translations[index], self.quaternions[index])


def mixed_dataset(real: PoseDataset, synthetic: Sequence[PoseDataset]) -> ConcatDataset:
    """One dataset: indices [0, len(real)) are real, the rest the synthetic sets in order."""
    return ConcatDataset([real, *synthetic])


class _Cycle:
    """Indices 0..n-1 in a fresh random order each pass (every frame once per pass)."""

    def __init__(self, count: int, rng: np.random.Generator) -> None:
        self.count, self.rng = count, rng
        self.order = rng.permutation(count)
        self.position = 0

    def take(self, k: int) -> np.ndarray:
        out = []
        while k > 0:
            if self.position == self.count:
                self.order, self.position = self.rng.permutation(self.count), 0
            step = min(k, self.count - self.position)
            out.append(self.order[self.position:self.position + step])
            self.position += step
            k -= step
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


class MixedBatchSampler(Sampler[list[int]]):
    """Mini-batches of indices into `mixed_dataset(real, synthetic)` (LENS sec. 3.5).

    Each element is real with probability `real_probability` (None: real / (real + synthetic),
    a uniform draw over the union), else synthetic; with `fixed_ratio` every batch holds exactly
    round(p * batch_size) real elements, in random positions. Within each source the frames
    come in a random order that is reshuffled once all were used. Batches depend only on
    (seed, epoch): call `set_epoch` before each epoch.
    """

    def __init__(self, real_count: int, synthetic_count: int, batch_size: int, batches: int | None = None,
                 real_probability: float | None = None, fixed_ratio: bool = False, seed: int = 0) -> None:
        if real_count <= 0:
            raise ValueError(f"real_count: need at least one real frame, got {real_count}")
        if synthetic_count < 0 or batch_size <= 0:
            raise ValueError(f"synthetic_count >= 0 and batch_size > 0 needed, got {synthetic_count}, {batch_size}")
        if real_probability is None:
            real_probability = real_count / (real_count + synthetic_count)
        if not 0 <= real_probability <= 1:
            raise ValueError(f"real_probability: must be in [0, 1], got {real_probability}")
        if synthetic_count == 0 and real_probability < 1:
            raise ValueError(f"real_probability = {real_probability} needs synthetic frames, but there are none")
        self.real_count, self.synthetic_count = real_count, synthetic_count
        self.batch_size = batch_size
        self.batches = math.ceil((real_count + synthetic_count) / batch_size) if batches is None else batches
        self.real_probability = float(real_probability)
        self.fixed_ratio = fixed_ratio
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.batches

    def __iter__(self) -> Iterator[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        real = _Cycle(self.real_count, rng)
        synthetic = _Cycle(self.synthetic_count, rng) if self.synthetic_count else None
        for _ in range(self.batches):
            if self.fixed_ratio:
                is_real = np.zeros(self.batch_size, dtype=bool)
                is_real[: round(self.real_probability * self.batch_size)] = True
                rng.shuffle(is_real)
            else:
                is_real = rng.random(self.batch_size) < self.real_probability
            batch = np.empty(self.batch_size, dtype=np.int64)
            batch[is_real] = real.take(int(is_real.sum()))
            if synthetic is not None:
                batch[~is_real] = self.real_count + synthetic.take(int((~is_real).sum()))
            yield batch.tolist()
