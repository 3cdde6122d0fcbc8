"""Training: overfitting a few images, checkpoint round trip, exact resume, evaluation and the CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from lens_core.cameras import SceneNormalization
from lens_core.cli import main
from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_scene, write_scene
from lens_core.metrics import PoseErrors
from lens_core.regress import (
    AugmentConfig,
    CoordiNetConfig,
    PosePrediction,
    RegressConfig,
    RegressError,
    TrainConfig,
    estimate_from_prediction,
    evaluate,
    load_regressor,
    plot_error_cdf,
    read_checkpoint,
    train_regressor,
)

torch.set_num_threads(1)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def tiny_config(**train) -> RegressConfig:
    model = CoordiNetConfig(backbone="mobilenet_v3_small", image_height=32, image_width=48, head_channels=(32,))
    return RegressConfig(model=model, train=TrainConfig(**{"epochs": 1, "batch_size": 4, **train}))


@pytest.fixture(scope="module")
def scene():
    return make_scene("indoor", n_train=8, n_test=4, width=48, height=32)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    return train_regressor(scene, [], tiny_config(), tmp_path_factory.mktemp("regress"), progress=False)


def test_training_overfits_eight_images(scene, tmp_path):
    # 25 full-batch steps on the 8 training images, no augmentation. Observed over seeds 0-2 (first
    # epoch -> last): loss 3.0..4.0 -> -4.0, translation error 1.8..2.5 -> 0.08..0.10 (ratio <= 0.052),
    # rotation 132..144 deg -> 1.3..1.5 deg (ratio <= 0.011). Asserted with wide margins.
    config = tiny_config(epochs=25, batch_size=8, lr=3e-3, lr_final=3e-4, augment=AugmentConfig(0, 0, 0, 0))
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, head_channels=(64,)))
    history = train_regressor(scene, [], config, tmp_path, progress=False).history
    first, last = history[0], history[-1]
    assert len(history) == 25 and last.steps == 25
    assert last.loss < first.loss - 4.0
    assert last.translation_error < 0.25 * first.translation_error
    assert last.rotation_error_deg < 0.1 * first.rotation_error_deg


def test_checkpoint_round_trip_gives_identical_predictions(scene, trained):
    folder = trained.folder
    assert {p.name for p in folder.iterdir()} >= {"regress.safetensors", "regress.json",
                                                 "regress_optimizer.safetensors", "error_cdf.png"}
    meta = json.loads((folder / "regress.json").read_text())
    assert meta["format"] == "lens-coordinet-checkpoint" and meta["version"] == 1 and meta["epoch"] == 1
    assert meta["real_frames"] == 8 and meta["evaluation"]["frames"] == 4
    assert set(load_file(str(folder / "regress.safetensors"))) == set(trained.regressor.model.state_dict())
    loaded = load_regressor(folder)
    images = [scene.image(i) for i in range(len(scene))]
    before, after = trained.localize(images), loaded.localize(images)
    for name in ("translation", "quaternion", "covariance"):
        assert np.array_equal(getattr(before, name), getattr(after, name)), name
    assert loaded.normalization == trained.regressor.normalization
    assert read_checkpoint(folder).config == trained.config
    assert (folder / "error_cdf.png").read_bytes().startswith(PNG_MAGIC)


def test_resume_continues_exactly_where_it_stopped(scene, tmp_path):
    # Augmentation (jitter and crops) on: a resumed run must draw the same batches and augmentations.
    config = tiny_config(epochs=2, augment=AugmentConfig(crop_scale=(0.8, 1.0)))
    straight = train_regressor(scene, [], config, tmp_path / "straight", progress=False)
    done: list[int] = []
    first = train_regressor(scene, [], config, tmp_path / "resumed", progress=False,
                            on_epoch=lambda record: done.append(record.epoch), should_stop=lambda: len(done) == 1)
    assert first.stopped and first.epoch == 1 and read_checkpoint(tmp_path / "resumed").epoch == 1
    resumed = train_regressor(scene, [], None, tmp_path / "resumed", resume=True, progress=False)
    assert resumed.epoch == 2 and [r.epoch for r in resumed.history] == [1, 2]
    assert resumed.history[1].steps == 2 * 2  # 8 frames / 4 per batch = 2 steps per epoch
    assert resumed.history[1].loss == straight.history[1].loss
    a, b = straight.regressor.model.state_dict(), resumed.regressor.model.state_dict()
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_time_limit_ends_the_run_after_an_epoch_and_still_evaluates(scene, tmp_path):
    # Any epoch takes longer than a microsecond: the run ends after epoch 1 of 5, evaluated and saved.
    result = train_regressor(scene, [], tiny_config(epochs=5, max_seconds=1e-6), tmp_path, progress=False)
    assert result.epoch == 1 and not result.stopped and result.test_errors is not None
    assert read_checkpoint(tmp_path).epoch == 1


def test_checkpoint_folder_misuse_is_refused(scene, trained):
    with pytest.raises(RegressError, match="already holds a checkpoint"):
        train_regressor(scene, [], tiny_config(), trained.folder, progress=False)
    other_model = dataclasses.replace(tiny_config(), model=CoordiNetConfig(
        backbone="mobilenet_v3_small", image_height=32, image_width=48, head_channels=(16,)))
    with pytest.raises(RegressError, match="model config differs"):
        train_regressor(scene, [], other_model, trained.folder, resume=True, progress=False)
    fewer = scene.select(list(range(6)) + [8, 9])
    with pytest.raises(RegressError, match="trained on 8 real and 0 synthetic frames, not 6 and 0"):
        train_regressor(fewer, [], None, trained.folder, resume=True, progress=False)
    with pytest.raises(RegressError, match="not a CoordiNet checkpoint"):
        load_regressor(trained.folder / "error_cdf.png")


def test_errors_are_reported_in_metres(scene, trained):
    errors = evaluate(trained.regressor, scene, "test")
    assert errors.translation_m.shape == (4,)
    # The same scene at 2 metres per unit: translation errors double, rotations stay.
    doubled = evaluate(trained.regressor, dataclasses.replace(scene, metric_scale=2.0), "test")
    np.testing.assert_allclose(doubled.translation_m, 2 * errors.translation_m, rtol=1e-12)
    np.testing.assert_array_equal(doubled.rotation_deg, errors.rotation_deg)
    assert trained.test_errors.median_translation_m == pytest.approx(errors.median_translation_m)
    with pytest.raises(RegressError, match="split 'val' has no frames"):
        evaluate(trained.regressor, scene, "val")


def test_estimates_go_back_to_scene_units():
    # x_scene = x_n / scale + centre = (2, 0, 0) / 0.5 + (1, 2, 3) = (5, 2, 3); the translation
    # variances grow by 1 / scale^2 = 4, the rotation block is unchanged (pi * 1^2 / 8).
    prediction = PosePrediction(torch.tensor([[2.0, 0.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
                                torch.zeros(1, 3), torch.zeros(1))
    estimate = estimate_from_prediction(prediction, SceneNormalization((1.0, 2.0, 3.0), 0.5, 1.0))
    np.testing.assert_allclose(estimate.translation, [[5.0, 2.0, 3.0]])
    np.testing.assert_allclose(np.diag(estimate.covariance[0]), [4, 4, 4] + [np.pi / 8] * 3, rtol=1e-6)
    np.testing.assert_allclose(estimate.poses[0], [[1, 0, 0, 5], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])


def test_error_cdf_plot_with_two_runs(tmp_path):
    errors = PoseErrors(np.array([0.1, 0.2, 0.4]), np.array([1.0, 2.0, 3.0]))
    png = plot_error_cdf({"real": errors, "real + synthetic": errors}, tmp_path / "cdf.png", title="toy")
    assert png.startswith(PNG_MAGIC) and (tmp_path / "cdf.png").read_bytes() == png


def test_cli_trains_on_real_plus_synthetic_and_evaluates(scene, tmp_path):
    real_dir, synthetic_dir, out = tmp_path / "real", tmp_path / "synthetic", tmp_path / "model"
    write_scene(scene, real_dir, progress=False)
    # Stand-in for rendered virtual views: more frames of the same toy world, all of them used.
    write_scene(make_scene("indoor", n_train=6, n_test=0, width=48, height=32).select(range(6)), synthetic_dir,
                progress=False)
    assert len(load_scene(synthetic_dir)) == 6
    runner = CliRunner()
    result = runner.invoke(main, ["regress", "train", str(real_dir), "--synthetic", str(synthetic_dir), "--out",
                                  str(out), "--backbone", "mobilenet_v3_small", "--image-size", "32x48",
                                  "--epochs", "1", "--batch-size", "4", "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["epochs"] == 1 and summary["image_size"] == [32, 48]
    assert read_checkpoint(out).synthetic_frames == 6
    result = runner.invoke(main, ["regress", "eval", str(out), str(real_dir), "--plot", str(tmp_path / "p.png")])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["frames"] == 4 and report["metric"] is True
    assert report["median_translation_m"] == pytest.approx(summary["median_translation_m"], rel=1e-9)
    assert (tmp_path / "p.png").read_bytes().startswith(PNG_MAGIC)
    bad = runner.invoke(main, ["regress", "train", str(real_dir), "--out", str(tmp_path / "x"), "--image-size", "big"])
    assert bad.exit_code == 2 and "expected HEIGHTxWIDTH" in bad.output
