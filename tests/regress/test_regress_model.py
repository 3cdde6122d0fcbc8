"""CoordiNet: shapes, a forward/backward pass, a positive-definite covariance, backbone weights."""

from __future__ import annotations

import math

import pytest
import torch
import torchvision
from safetensors.torch import save_file

from lens_core.regress import CoordiNet, CoordiNetConfig, PosePrediction, RegressError, heteroscedastic_loss
from lens_core.regress.config import BACKBONES
from lens_core.regress.model import BACKBONE_CHANNELS, build_backbone, coordinate_channels, recalibrate_batchnorm

torch.set_num_threads(1)


def tiny(backbone: str = "mobilenet_v3_small", **changes) -> CoordiNetConfig:
    return CoordiNetConfig(backbone=backbone, image_height=32, image_width=48, head_channels=(32, 16), **changes)


def test_coordinate_channels_are_cell_centres_in_minus_one_to_one():
    # Width 3: centres at (j + 0.5) / 3 * 2 - 1 = -2/3, 0, 2/3; height 2: -1/2, 1/2.
    coords = coordinate_channels(torch.zeros(1, 5, 2, 3))
    assert coords.shape == (1, 2, 2, 3)
    torch.testing.assert_close(coords[0, 0], torch.tensor([[-2 / 3, 0.0, 2 / 3]] * 2))
    torch.testing.assert_close(coords[0, 1], torch.tensor([[-0.5] * 3, [0.5] * 3]))


@pytest.mark.parametrize("backbone", ["mobilenet_v3_small", "efficientnet_b0"])
def test_forward_backward_on_a_small_batch(backbone):
    torch.manual_seed(0)
    model = CoordiNet(tiny(backbone)).train()
    images = torch.rand(3, 3, 32, 48)
    prediction = model(images)
    assert prediction.translation.shape == (3, 3)
    assert prediction.quaternion.shape == (3, 4)
    torch.testing.assert_close(prediction.quaternion.norm(dim=-1), torch.ones(3))
    assert (prediction.quaternion[:, 0] >= 0).all()
    target_q = torch.nn.functional.normalize(torch.randn(3, 4), dim=-1)
    loss = heteroscedastic_loss(prediction, torch.randn(3, 3), target_q)
    loss.total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) == sum(1 for p in model.parameters() if p.requires_grad)
    assert all(torch.isfinite(g).all() for g in grads)
    assert model.features[0][0].weight.grad.abs().sum() > 0  # the gradient reaches the first backbone conv
    covariance = prediction.covariance().detach()
    assert covariance.shape == (3, 6, 6)
    torch.testing.assert_close(covariance, covariance.transpose(1, 2))
    assert (torch.linalg.eigvalsh(covariance) > 0).all()


def test_log_variances_start_at_the_configured_values_and_share_one_translation_variance():
    model = CoordiNet(tiny(translation_variances=1, init_translation_log_variance=0.5,
                           init_rotation_log_variance=-1.0)).eval()
    with torch.no_grad():
        prediction = model(torch.rand(2, 3, 32, 48))
    # The heads' weights start at zero, so every image gets the initial values exactly.
    torch.testing.assert_close(prediction.translation_log_variance, torch.full((2, 3), 0.5))
    torch.testing.assert_close(prediction.rotation_log_variance, torch.full((2,), -1.0))


def test_covariance_blocks_by_hand():
    # sigma_t^2 = (1, 2, 4); sigma_R^2 = 0.2 rad -> v = pi * 0.2^2 / 8 = 0.0157080 rad^2 per axis.
    prediction = PosePrediction(
        translation=torch.zeros(1, 3), quaternion=torch.tensor([[1.0, 0, 0, 0]]),
        translation_log_variance=torch.log(torch.tensor([[1.0, 2.0, 4.0]])),
        rotation_log_variance=torch.log(torch.tensor([0.2])),
    )
    expected = torch.diag(torch.tensor([1.0, 2.0, 4.0] + [math.pi * 0.04 / 8] * 3))
    torch.testing.assert_close(prediction.covariance()[0], expected)


def test_log_variance_floor_keeps_the_loss_bounded_below():
    model = CoordiNet(tiny(min_log_variance=-4.0))
    with torch.no_grad():
        model.translation_log_variance.linear.bias.fill_(-50.0)
        prediction = model.eval()(torch.rand(1, 3, 32, 48))
    # -4 + softplus(-46) = -4 + 1e-20: at the floor, not below it.
    assert prediction.translation_log_variance.min().item() >= -4.0


def test_every_backbone_has_the_listed_channels():
    assert set(BACKBONE_CHANNELS) == set(BACKBONES)
    for name in BACKBONES:  # the last layer is a 1x1 Conv2dNormActivation in every one
        features, channels = build_backbone(name)
        assert features[-1][0].out_channels == BACKBONE_CHANNELS[name] == channels, name
    features = torchvision.models.mobilenet_v3_small(weights=None).features
    assert features(torch.zeros(1, 3, 64, 64)).shape == (1, 576, 2, 2)  # stride 32


def test_backbone_weights_from_local_pth_and_safetensors(tmp_path):
    torch.manual_seed(7)
    reference = torchvision.models.mobilenet_v3_small(weights=None)
    torch.save(reference.state_dict(), tmp_path / "mobilenet.pth")  # a torchvision classifier checkpoint
    save_file({k: v.contiguous() for k, v in reference.features.state_dict().items()}, str(tmp_path / "f.safetensors"))
    for path in (tmp_path / "mobilenet.pth", tmp_path / "f.safetensors"):
        torch.manual_seed(8)  # a different random initialisation, overwritten by the file
        model = CoordiNet(tiny(), backbone_weights=path)
        for name, value in reference.features.state_dict().items():
            assert torch.equal(model.features.state_dict()[name], value), (path.name, name)


def test_bad_backbone_weights_name_the_file(tmp_path):
    garbage = tmp_path / "broken.pth"
    garbage.write_text("not a checkpoint")
    with pytest.raises(RegressError, match="broken.pth: not a readable weights file"):
        CoordiNet(tiny(), backbone_weights=garbage)
    other = tmp_path / "b0.safetensors"
    save_file({k: v.contiguous() for k, v in torchvision.models.efficientnet_b0().features.state_dict().items()},
              str(other))
    with pytest.raises(RegressError, match="b0.safetensors: .*do not match"):
        CoordiNet(tiny(), backbone_weights=other)
    with pytest.raises(RegressError, match="missing.bin: backbone weights file not found"):
        CoordiNet(tiny(), backbone_weights=tmp_path / "missing.bin")


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="model.backbone: unknown backbone 'resnet50'"):
        CoordiNetConfig(backbone="resnet50")
    with pytest.raises(ValueError, match="model.translation_variances: must be 1 or 3"):
        CoordiNetConfig(translation_variances=2)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, 3, H, W\)"):
        CoordiNet(tiny())(torch.rand(3, 32, 48))


def test_batchnorm_recalibration_averages_the_batches():
    # Batch A = [2, 2]: mean 2, unbiased variance 0. Batch B = [0, 4]: mean 2, unbiased variance
    # ((0 - 2)^2 + (4 - 2)^2) / (2 - 1) = 8. Plain averages: mean 2, variance 4.
    model = torch.nn.Sequential(torch.nn.BatchNorm2d(1)).eval()
    model[0].running_mean.fill_(-7.0)
    batches = [torch.tensor([2.0, 2.0]).view(1, 1, 1, 2), torch.tensor([0.0, 4.0]).view(1, 1, 1, 2)]
    assert recalibrate_batchnorm(model, iter(batches)) == 2
    assert model[0].running_mean.item() == pytest.approx(2.0)
    assert model[0].running_var.item() == pytest.approx(4.0)
    assert model[0].momentum == 0.1 and not model.training  # settings and mode restored
    assert recalibrate_batchnorm(model, iter([])) == 0 and model[0].running_var.item() == pytest.approx(4.0)
