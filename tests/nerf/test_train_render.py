"""Training and rendering smoke tests on the analytic sphere scene (tiny networks, 2 iterations)."""

import dataclasses

import numpy as np
import pytest
import torch

from lens_core.cameras import Intrinsics
from lens_core.nerf import train as nerf_train
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.nerf.loss import nerfw_loss
from lens_core.nerf.train import Trainer, wait_for_device
from lens_core.nerf.view_renderer import (
    NerfRenderer,
    interpolated_appearance,
    random_interpolation,
    render_views,
    scene_sigma_fn,
    single_appearance,
)


@pytest.mark.parametrize(("strategy", "encoding"),
                         [("hierarchical", "frequency"), ("marching", "frequency"), ("marching", "hash")])
def test_two_iterations_train_then_render(tmp_path, sphere_scene, tiny_config, strategy, encoding):
    trainer = Trainer(sphere_scene, tiny_config(strategy, encoding=encoding), out=tmp_path / "ckpt", device="cpu",
                      progress=False)
    # The transient path: a training batch carries transient embeddings, so the loss has every NeRF-W term.
    rays, target = trainer.sample_batch()
    assert rays.transient is not None and rays.transient.shape == (64, 3)
    loss = nerfw_loss(trainer.model(rays, perturb=True, generator=trainer.generator), target, 0.01)
    assert loss.log_beta is not None and loss.transient_density is not None
    assert (loss.coarse_colour is not None) == (strategy == "hierarchical")
    assert torch.isfinite(loss.total)

    result = trainer.fit()
    assert result.steps == 2 and result.eval is not None and np.isfinite(result.eval.psnr_db)
    assert (tmp_path / "ckpt" / "model.safetensors").is_file()
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.step == 2 and loaded.model.appearance_ids == (10, 11, 12, 13, 14)

    camera = Intrinsics.from_fov(6, 4, 50.0)
    views = render_views(loaded.model, loaded.bounds, sphere_scene.poses[:2], [camera] * 2,
                         [single_appearance(10), interpolated_appearance(11, 14, 0.25)], chunk=7, device="cpu")
    for view in views:
        assert view.rgb.shape == (4, 6, 3) and view.depth.shape == (4, 6) and view.accumulation.shape == (4, 6)
        assert np.all((view.accumulation >= 0) & (view.accumulation <= 1 + 1e-5))
        assert np.all(np.isfinite(view.depth)) and np.all(view.depth >= 0)


def test_rendering_is_deterministic_and_chunk_independent(sphere_scene, tiny_config):
    trainer = Trainer(sphere_scene, tiny_config("marching"), device="cpu", progress=False)
    trainer.train_step()
    camera = Intrinsics.from_fov(5, 5, 50.0)
    spec = random_interpolation([10, 11, 12], np.random.default_rng(3))
    first = NerfRenderer(trainer.model, trainer.bounds, chunk=25, device="cpu").render_view(sphere_scene.poses[0],
                                                                                          camera, spec)
    again = NerfRenderer(trainer.model, trainer.bounds, chunk=3, device="cpu").render_view(sphere_scene.poses[0],
                                                                                         camera, spec)
    np.testing.assert_allclose(first.rgb, again.rgb, atol=1e-6)
    np.testing.assert_allclose(first.depth, again.depth, atol=1e-5)


def test_random_interpolation_is_lens_style():
    # Two distinct ids with weights (1 - w, w), w ~ U[0, 1]; the same seed gives the same mix.
    a = random_interpolation([3, 5, 9], np.random.default_rng(7))
    b = random_interpolation([3, 5, 9], np.random.default_rng(7))
    assert a == b and len(set(a.ids)) == 2 and set(a.ids) <= {3, 5, 9}
    assert sum(a.weights) == pytest.approx(1.0) and min(a.weights) >= 0


def test_bad_appearance_is_named(sphere_scene, tiny_config):
    trainer = Trainer(sphere_scene, tiny_config(), device="cpu", progress=False)
    renderer = NerfRenderer(trainer.model, trainer.bounds, device="cpu")
    camera = Intrinsics.from_fov(2, 2, 50.0)
    with pytest.raises(ValueError, match=r"view\[1\].appearance: appearance id 99 has no embedding"):
        list(renderer.iter_views(sphere_scene.poses[:2], [camera] * 2, [10, 99]))
    with pytest.raises(ValueError, match="sum to 1"):
        interpolated_appearance(10, 11, 1.5)


def test_scene_sigma_fn_converts_density_to_scene_units(sphere_scene, tiny_config):
    # sigma_scene = sigma_nerf * scale (optical depth is unitless): compare with the raw field at the same points.
    trainer = Trainer(sphere_scene, tiny_config(), device="cpu", progress=False)
    points = np.array([[0.0, 0.0, 0.0], [0.5, -0.2, 0.1]])
    sigma = scene_sigma_fn(trainer.model, trainer.bounds)(points)
    nerf_points = torch.as_tensor(trainer.bounds.normalization.points_to_nerf(points), dtype=torch.float32)
    raw = trainer.model.static_density(nerf_points).detach().numpy()
    np.testing.assert_allclose(sigma, raw * trainer.bounds.normalization.scale, rtol=1e-5)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        scene_sigma_fn(trainer.model, trainer.bounds)(np.zeros(3))


def test_each_timed_step_waits_for_the_device(monkeypatch, sphere_scene, tiny_config):
    # CUDA runs a step's kernels after train_step returns; fit must wait for them inside the step's timing. 3 steps
    # -> 3 waits, each on the trainer's device, each before the clock is read again (the wait sees the step done).
    waits = []
    trainer = Trainer(sphere_scene, tiny_config("hierarchical", iterations=3), device="cpu", progress=False)
    monkeypatch.setattr(nerf_train, "wait_for_device", lambda device: waits.append((device, trainer.step)))
    result = trainer.fit(final_eval=False)
    assert result.steps == 3
    assert waits == [(torch.device("cpu"), 1), (torch.device("cpu"), 2), (torch.device("cpu"), 3)]


def test_wait_for_device_synchronizes_cuda_only(monkeypatch):
    synced = []
    monkeypatch.setattr(torch.cuda, "synchronize", synced.append)
    wait_for_device(torch.device("cpu"))
    assert synced == []
    wait_for_device(torch.device("cuda", 1))
    assert synced == [torch.device("cuda", 1)]


def test_depth_weight_without_depth_maps_is_a_clear_error(sphere_scene, tiny_config):
    config = tiny_config()
    config = config.replace(train=dataclasses.replace(config.train, lambda_depth=0.1))
    with pytest.raises(ValueError, match="train.lambda_depth: scene 'sphere' has no depth maps"):
        Trainer(sphere_scene, config, progress=False)


@pytest.mark.parametrize("deterministic", [True, False])
def test_cpu_training_runs_with_deterministic_algorithms_and_restores_the_setting(sphere_scene, tiny_config,
                                                                                 deterministic):
    # On a CPU, the backward of tensor indexing adds from several threads with atomics unless torch's deterministic
    # algorithms are on (bench/results/nerf_determinism.json: other weights under load). fit() switches them on for
    # its steps when train.deterministic is set, and leaves the caller's (here: off) setting as it found it.
    trainer = Trainer(sphere_scene, tiny_config("marching", encoding="hash", deterministic=deterministic),
                      device="cpu", progress=False)
    seen = []
    trainer.fit(final_eval=False, on_step=lambda *_: seen.append(torch.are_deterministic_algorithms_enabled()))
    assert seen == [deterministic, deterministic]
    assert not torch.are_deterministic_algorithms_enabled()
