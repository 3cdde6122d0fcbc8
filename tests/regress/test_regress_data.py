"""Pose targets, datasets, the real/synthetic batch mixing and the augmentation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lens_core.cameras import matrix_to_quaternion
from lens_core.datasets.toyworld import make_scene
from lens_core.regress import (
    AugmentConfig,
    MixedBatchSampler,
    PoseDataset,
    RegressError,
    colour_jitter,
    fit_pose_normalization,
    pose_targets,
    random_resized_crop,
)
from lens_core.regress.data import image_to_tensor

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene():
    return make_scene("indoor", n_train=8, n_test=2, width=48, height=32)


def test_targets_are_normalised_and_go_back_to_scene_units(scene):
    train = scene.split_scene("train")
    normalization = fit_pose_normalization(train.poses, radius=1.0, metric_scale=scene.metric_scale)
    translation, quaternion = pose_targets(train.poses, normalization)
    # fit_cameras puts the farthest centre from the box middle at distance `radius` = 1.
    assert translation.norm(dim=-1).max().item() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(normalization.points_from_nerf(translation.double().numpy()),
                               train.camera_centres, atol=1e-5)
    np.testing.assert_allclose(quaternion.numpy(), matrix_to_quaternion(train.poses[:, :3, :3]), atol=1e-6)
    assert (quaternion[:, 0] >= 0).all()
    identity = fit_pose_normalization(train.poses, radius=None, metric_scale=1.0)
    np.testing.assert_allclose(pose_targets(train.poses, identity)[0].numpy(), train.camera_centres, atol=1e-5)


def test_dataset_resizes_and_caches(scene):
    normalization = fit_pose_normalization(scene.poses, 1.0, 1.0)
    cached = PoseDataset(scene, normalization, (16, 24))
    plain = PoseDataset(scene, normalization, (16, 24), cache=False)
    sample = cached[3]
    assert sample.image.shape == (3, 16, 24)
    assert 0 <= sample.image.min() and sample.image.max() <= 1
    assert torch.equal(sample.image, cached[3].image) and torch.equal(sample.image, plain[3].image)
    # 8-bit storage: a resized pixel differs from the float resize by at most half a level.
    exact = image_to_tensor(scene.image(3), (16, 24))
    assert (sample.image - exact).abs().max().item() <= 0.5 / 255 + 1e-6
    with pytest.raises(RegressError, match=r"photo.png: expected an \(H, W, 3\) RGB image, got shape \(4, 4\)"):
        image_to_tensor(np.zeros((4, 4)), (2, 2), "photo.png")


def test_mixing_draws_real_with_the_configured_probability():
    sampler = MixedBatchSampler(real_count=10, synthetic_count=30, batch_size=8, batches=250,
                                real_probability=0.3, seed=1)
    indices = np.concatenate(list(sampler))
    # 2000 Bernoulli(0.3) draws: mean 600 real, sd sqrt(2000 * 0.3 * 0.7) = 20.5; 4 sd = 82.
    real = int(np.sum(indices < 10))
    assert abs(real - 600) < 82
    assert indices.min() >= 0 and indices.max() < 40
    # By default the share is proportional to the set sizes: 10 / 40.
    assert MixedBatchSampler(10, 30, 8).real_probability == pytest.approx(0.25)
    assert len(MixedBatchSampler(10, 30, 8)) == 5  # ceil(40 / 8) batches per epoch


def test_fixed_ratio_puts_the_same_number_of_real_images_in_every_batch():
    sampler = MixedBatchSampler(10, 30, batch_size=8, batches=40, real_probability=0.3, fixed_ratio=True)
    counts = {int(np.sum(np.asarray(batch) < 10)) for batch in sampler}
    assert counts == {2}  # round(0.3 * 8) = round(2.4) = 2


def test_batches_are_seeded_per_epoch_and_cover_each_source():
    def batches(seed, epoch):
        sampler = MixedBatchSampler(10, 30, 8, batches=5, seed=seed)
        sampler.set_epoch(epoch)
        return [list(b) for b in sampler]

    assert batches(0, 3) == batches(0, 3)
    assert batches(0, 3) != batches(0, 4) and batches(0, 3) != batches(1, 3)
    # Real only, 2 batches of 5 over 10 frames: one pass, each frame exactly once.
    real_only = np.concatenate(list(MixedBatchSampler(10, 0, 5, batches=2)))
    assert sorted(real_only.tolist()) == list(range(10))
    with pytest.raises(ValueError, match="needs synthetic frames"):
        MixedBatchSampler(10, 0, 5, real_probability=0.5)


def test_crop_of_a_ramp_has_the_hand_computed_slope():
    # Pixel value = its column. A crop of area 1/4 at aspect 1 is half as wide, so resizing it back
    # to 16 columns samples every 0.5 columns: neighbouring outputs differ by 0.5.
    ramp = torch.arange(16.0).view(1, 1, 1, 16).expand(2, 3, 8, 16).contiguous()
    out = random_resized_crop(ramp, (0.25, 0.25), (1.0, 1.0), torch.Generator().manual_seed(0))
    steps = out[:, :, :, 2:-2].diff(dim=-1)
    torch.testing.assert_close(steps, torch.full_like(steps, 0.5))
    same = random_resized_crop(ramp, (1.0, 1.0), (1.0, 1.0), torch.Generator().manual_seed(0))
    torch.testing.assert_close(same, ramp)


def test_colour_jitter_by_definition():
    generator = torch.Generator().manual_seed(5)
    images = torch.rand(4, 3, 6, 6) * 0.5  # <= 0.5, so brightness up to 1.3 never clips
    assert torch.equal(colour_jitter(images, AugmentConfig(0, 0, 0, 0), generator), images)
    bright = colour_jitter(images, AugmentConfig(brightness=0.3, contrast=0, saturation=0, hue=0), generator)
    ratio = (bright / images).flatten(1)
    torch.testing.assert_close(ratio, ratio[:, :1].expand_as(ratio))  # one factor per image
    assert ((ratio >= 0.7 - 1e-6) & (ratio <= 1.3 + 1e-6)).all()
    # A grey image stays grey: saturation blends with its own grey, hue does not move greys.
    grey = torch.rand(4, 1, 6, 6).expand(4, 3, 6, 6)
    jittered = colour_jitter(grey, AugmentConfig(), generator)
    torch.testing.assert_close(jittered[:, 0], jittered[:, 1], atol=1e-5, rtol=0)
    torch.testing.assert_close(jittered[:, 0], jittered[:, 2], atol=1e-5, rtol=0)


def test_augment_config_errors_name_the_field():
    with pytest.raises(ValueError, match="augment.crop_scale: need 0 < low <= high <= 1"):
        AugmentConfig(crop_scale=(0.5, 1.5))
    with pytest.raises(ValueError, match="augment.hue: must be at most 0.5"):
        AugmentConfig(hue=0.7)
    assert not AugmentConfig().crops and AugmentConfig(crop_scale=(0.8, 1.0)).crops
    assert math.isclose(AugmentConfig(brightness=0.2).brightness, 0.2)
