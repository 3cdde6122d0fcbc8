"""A tiny analytic scene for the NeRF tests: a coloured unit sphere seen from a ring of cameras."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lens_core.cameras import Intrinsics, camera_rays, look_at
from lens_core.datasets import Scene
from lens_core.datasets.images import ImageArray
from lens_core.nerf.config import FieldConfig, NerfConfig, OccupancyConfig, SamplingConfig, TrainConfig

TINY_FIELD = FieldConfig(
    depth=2, width=16, skips=(1,), position_frequencies=4, direction_frequencies=2, colour_width=8,
    transient_depth=1, transient_width=8, appearance_dim=4, transient_dim=3,
)


def make_tiny_config(strategy: str = "hierarchical", iterations: int = 2, encoding: str = "frequency",
                     **train) -> NerfConfig:
    """A tiny NeRF-W; "marching" uses an 8^3 occupancy grid, "hierarchical" 8 + 8 samples without one;
    encoding "hash" swaps the position encoding for a small hash grid."""
    marching = strategy == "marching"
    field = TINY_FIELD
    if encoding == "hash":
        field = dataclasses.replace(TINY_FIELD, position_encoding="hash", hash_levels=4, hash_log2_table=10,
                                    hash_base_resolution=4, hash_max_resolution=32)
    settings = dict(iterations=iterations, batch_rays=64, near=1.0, far=5.0, checkpoint_every=1, eval_views=1,
                    chunk_rays=32, lr=5e-3, lr_final=5e-3)
    settings.update(train)
    return NerfConfig(
        field=field,
        sampling=SamplingConfig(strategy=strategy, coarse_samples=8, fine_samples=8, march_steps=48, march_block=8),
        occupancy=OccupancyConfig(enabled=marching, resolution=8, update_every=4, warmup_updates=2),
        train=TrainConfig(**settings),
    )


def sphere_image(c2w: np.ndarray, camera: Intrinsics) -> np.ndarray:
    """Ray-traced unit sphere at the origin, colour (n + 1) / 2 of the surface normal n, black elsewhere."""
    rays = camera_rays(c2w, camera)
    o, d = rays.origins, rays.directions
    b = np.sum(o * d, axis=-1)  # |o + t d|^2 = 1  ->  t^2 + 2 b t + (|o|^2 - 1) = 0
    disc = b * b - (np.sum(o * o, axis=-1) - 1.0)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    normal = o + t[:, None] * d
    rgb = np.where(hit[:, None], (normal + 1.0) / 2.0, 0.0)
    return rgb.reshape(camera.height, camera.width, 3).astype(np.float32)


def make_sphere_scene(n_views: int = 6, size: int = 8, radius: float = 3.0) -> Scene:
    """n_views cameras on a tilted ring of `radius` looking at the sphere; the last view is test."""
    camera = Intrinsics.from_fov(size, size, 50.0)
    angles = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), 0.8 * np.ones(n_views)], axis=-1)
    poses = np.stack([look_at(eye, np.zeros(3)) for eye in eyes])
    images = np.stack([sphere_image(p, camera) for p in poses])
    return Scene(
        name="sphere",
        poses=poses,
        intrinsics=(camera,) * n_views,
        split=["train"] * (n_views - 1) + ["test"],
        images=ImageArray(images),
        image_names=[f"view_{i}" for i in range(n_views)],
        appearance_ids=np.arange(10, 10 + n_views),
    )


@pytest.fixture(autouse=True)
def one_thread():
    """Tests share 2 cores with other work (DESIGN.md): one torch thread each."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def sphere_scene() -> Scene:
    return make_sphere_scene()


@pytest.fixture
def tiny_config():
    """The `make_tiny_config` factory."""
    return make_tiny_config
